"""forestsim.forest: the paper's forest constraints, checked over all trees of a world.

Counts per cell, radii, bark-to-bark gap across *all* pairs (including pairs that
straddle a cell border), the clear zone around the start, trees inside the cell they are
bucketed in (the 3×3 neighbourhood search relies on it), padding, determinism by seed.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.distance import pdist

from forestsim.config import WorldConfig
from forestsim.forest import PAD_XY, GridSpec, generate_forest
from forestsim.world import BatchWorld

CFG = WorldConfig()


def min_bark_gap(xy: np.ndarray, r: np.ndarray) -> float:
    """Smallest bark-to-bark distance over all pairs (brute force, condensed order)."""
    i, j = np.triu_indices(len(r), k=1)
    return float((pdist(xy) - (r[i] + r[j])).min())


def check_constraints(cfg: WorldConfig, seed: int) -> None:
    fc = cfg.forest
    f = generate_forest(cfg, np.random.default_rng(seed))
    g = f.grid
    lo, hi = fc.trees_per_cell
    assert lo <= f.trees_per_cell <= hi
    assert f.xy.shape == (g.n_cells, hi, 2) and f.r.shape == (g.n_cells, hi)
    # counts: never above the drawn count, and matching the non-padding slots
    real = f.r > 0
    np.testing.assert_array_equal(real.sum(axis=1), f.count)
    assert (f.count <= f.trees_per_cell).all()
    # real trees fill the first slots, padding is far away with radius 0
    np.testing.assert_array_equal(real, np.arange(hi)[None, :] < f.count[:, None])
    assert (f.xy[~real] == PAD_XY).all()
    xy, r = f.flat()
    assert len(r) == f.count.sum()
    # radii
    assert (r >= fc.tree_radius_m[0]).all() and (r <= fc.tree_radius_m[1]).all()
    # bark-to-bark gap over every pair of trees in the world
    if len(r) > 1:
        assert min_bark_gap(xy, r) >= fc.tree_min_gap_m - 1e-12
    # clear zone around the start (bark distance)
    if len(r):
        assert (np.hypot(xy[:, 0], xy[:, 1]) - r).min() >= fc.clear_zone_m - 1e-12
    # every tree's centre lies in the cell it is stored under
    cells, slots = np.nonzero(real)
    ix, iy = g.cell_of(f.xy[cells, slots, 0], f.xy[cells, slots, 1])
    np.testing.assert_array_equal(ix * g.ny + iy, cells)
    x = f.xy[cells, slots, 0]
    y = f.xy[cells, slots, 1]
    assert (x >= g.x0).all() and (x < g.x0 + g.nx * g.cell).all()
    assert (y >= g.y0).all() and (y < g.y0 + g.ny * g.cell).all()


@pytest.mark.parametrize("seed", range(12))
def test_default_forest_constraints(seed):
    check_constraints(CFG, seed)


def test_default_forest_reaches_the_drawn_count_in_every_cell():
    """At the paper's densities rejection sampling always finds room, also in the cells
    that contain the clear zone — all cells of an episode get the drawn count."""
    drawn = set()
    for seed in range(20):
        f = generate_forest(CFG, np.random.default_rng(seed))
        np.testing.assert_array_equal(f.count, f.trees_per_cell)
        drawn.add(f.trees_per_cell)
    assert len(drawn) > 5  # the count really is drawn per episode
    assert min(drawn) >= 30 and max(drawn) <= 60


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    counts=st.tuples(st.integers(0, 120), st.integers(0, 120)).map(sorted),
    radii=st.tuples(st.floats(0.05, 1.0), st.floats(0.05, 1.0)).map(sorted),
    gap=st.floats(0.0, 2.0),
    clear=st.floats(0.0, 10.0),
)
def test_constraints_hold_for_any_config(seed, counts, radii, gap, clear):
    cfg = CFG.with_(forest={"trees_per_cell": tuple(counts), "tree_radius_m": tuple(radii),
                            "tree_min_gap_m": gap, "clear_zone_m": clear})
    check_constraints(cfg, seed)


def test_dense_request_is_not_padded_with_duplicates():
    """When the cell is too full to reach the count, the cell holds fewer trees (the
    original padded with copies of its first tree)."""
    cfg = CFG.with_(forest={"trees_per_cell": (400, 400), "tree_min_gap_m": 1.0})
    f = generate_forest(cfg, np.random.default_rng(3))
    assert (f.count < 400).all()
    xy, _ = f.flat()
    assert len(np.unique(xy, axis=0)) == len(xy)
    check_constraints(cfg, 3)


def test_grid_covers_corridor_with_one_cell_margin():
    g = GridSpec.for_config(CFG)
    t = CFG.task
    s = CFG.forest.cell_size_m
    assert g.x0 <= t.x_min_m - s
    assert g.x0 + g.nx * g.cell >= t.goal_x_m + s
    assert g.y0 <= -t.corridor_half_width_m - s
    assert g.y0 + g.ny * g.cell >= t.corridor_half_width_m + s


def test_same_seed_same_forest_different_seed_different_forest():
    a = generate_forest(CFG, np.random.default_rng(42))
    b = generate_forest(CFG, np.random.default_rng(42))
    c = generate_forest(CFG, np.random.default_rng(43))
    np.testing.assert_array_equal(a.xy, b.xy)
    np.testing.assert_array_equal(a.r, b.r)
    assert a.xy.shape != c.xy.shape or not np.array_equal(a.xy, c.xy)


def test_reset_env_forest_depends_only_on_seed_not_on_slot_or_history():
    w = BatchWorld(CFG, 3)
    w.reset_env(2, 9)
    first = w.forest_of(2)
    w.reset_env(0, 9)
    w.reset_env(2, 10)
    w.reset_env(1, 9)
    for i in (0, 1):
        xy, r = w.forest_of(i)
        np.testing.assert_array_equal(xy, first[0])
        np.testing.assert_array_equal(r, first[1])
    assert not np.array_equal(w.forest_of(2)[1], first[1])


def sequential_reference(cfg: WorldConfig, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The rejection sampling the forest.py docstring describes, as a plain loop over the
    same candidate draws: cell by cell, each candidate in draw order is kept when it is
    outside the clear zone and its bark is ≥ gap from every tree kept so far; a cell
    stops when it has its count."""
    fc = cfg.forest
    rng = np.random.default_rng(seed)
    g = GridSpec.for_config(cfg)
    lo, hi = fc.trees_per_cell
    target = int(rng.integers(lo, hi + 1))
    n_cand = int(min(fc.max_tries, max(4 * target, 60)))
    u = rng.random((g.n_cells, n_cand, 3))
    kept: list[tuple[float, float, float]] = []
    # cells in four passes of non-adjacent cells, as forestsim.forest documents
    order = sorted(range(g.n_cells), key=lambda c: ((c // g.ny) % 2 * 2 + (c % g.ny) % 2, c))
    for c in order:
        ix, iy = divmod(c, g.ny)
        k = 0
        for j in range(n_cand):
            if k == target:
                break
            x = g.x0 + (ix + u[c, j, 0]) * g.cell
            y = g.y0 + (iy + u[c, j, 1]) * g.cell
            r = fc.tree_radius_m[0] + u[c, j, 2] * (fc.tree_radius_m[1] - fc.tree_radius_m[0])
            if np.hypot(x, y) - r < fc.clear_zone_m:
                continue
            if kept:
                a = np.asarray(kept)
                if (np.hypot(a[:, 0] - x, a[:, 1] - y) - a[:, 2] - r < fc.tree_min_gap_m).any():
                    continue
            kept.append((x, y, r))
            k += 1
    a = np.asarray(kept)
    return a[:, :2], a[:, 2]


def test_matches_sequential_rejection_sampling():
    for seed in range(3):
        xy, r = sequential_reference(CFG, seed)
        f = generate_forest(CFG, np.random.default_rng(seed))
        fxy, fr = f.flat()
        order_a = np.lexsort((xy[:, 1], xy[:, 0]))
        order_b = np.lexsort((fxy[:, 1], fxy[:, 0]))
        assert len(fr) == len(r)
        np.testing.assert_allclose(fxy[order_b], xy[order_a])
        np.testing.assert_allclose(fr[order_b], r[order_a])


def test_sequential_reference_satisfies_the_constraints():
    """Guard: the reference above is itself a valid forest (so the xfail is about the
    distribution, not about a broken reference)."""
    fc = CFG.forest
    xy, r = sequential_reference(CFG, 0)
    assert min_bark_gap(xy, r) >= fc.tree_min_gap_m
    assert (np.hypot(xy[:, 0], xy[:, 1]) - r).min() >= fc.clear_zone_m
