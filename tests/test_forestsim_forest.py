"""forestsim.sim.forest: the paper's forest constraints, checked over all trees of a world.

Counts per cell, radii, bark-to-bark gap across *all* pairs (including pairs that
straddle a cell border), the clear zone around the start, trees inside the cell they are
bucketed in (the 3×3 neighbourhood search relies on it), padding, determinism by seed —
and the compiled sampler against the numpy reference, bit for bit, over many seeds and
configs (including the rare one where cells of the same pass interact).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.distance import pdist

from forestsim.sim import forest as forest_mod
from forestsim.sim.config import WorldConfig
from forestsim.sim.forest import (
    HAVE_COMPILED_FOREST,
    PAD_XY,
    Forest,
    GridSpec,
    generate_forest,
    generate_forest_reference,
)
from forestsim.sim.world import BatchWorld

CFG = WorldConfig()


def min_bark_gap(xy: np.ndarray, r: np.ndarray) -> float:
    """Smallest bark-to-bark distance over all pairs (brute force, condensed order)."""
    i, j = np.triu_indices(len(r), k=1)
    return float((pdist(xy) - (r[i] + r[j])).min())


def forest_params(max_count: int, max_gap: float) -> dict:
    """Hypothesis strategies for a forest section: a seed, sorted (min, max) tree counts per
    cell and radii, the bark-to-bark gap and the clear zone."""
    return dict(
        seed=st.integers(0, 2**32 - 1),
        counts=st.tuples(st.integers(0, max_count), st.integers(0, max_count)).map(sorted),
        radii=st.tuples(st.floats(0.05, 1.0), st.floats(0.05, 1.0)).map(sorted),
        gap=st.floats(0.0, max_gap),
        clear=st.floats(0.0, 10.0),
    )


def forest_cfg(counts, radii, gap: float, clear: float, **forest) -> WorldConfig:
    """:data:`CFG` with the forest section drawn by :func:`forest_params` (+ ``forest``)."""
    return CFG.with_(forest={"trees_per_cell": tuple(counts), "tree_radius_m": tuple(radii),
                             "tree_min_gap_m": gap, "clear_zone_m": clear, **forest})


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
@given(**forest_params(max_count=120, max_gap=2.0))
def test_constraints_hold_for_any_config(seed, counts, radii, gap, clear):
    check_constraints(forest_cfg(counts, radii, gap, clear), seed)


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
    # cells in four passes of non-adjacent cells, as forestsim.sim.forest documents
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


# ---------------------------------------------------------------- compiled vs reference
def assert_same_forest(a: Forest, b: Forest) -> None:
    """Bitwise: same count drawn, same trees in the same slots, same padding."""
    assert a.trees_per_cell == b.trees_per_cell
    assert a.grid == b.grid
    for x, y in ((a.xy, b.xy), (a.r, b.r), (a.count, b.count)):
        assert x.shape == y.shape and x.dtype == y.dtype
        assert x.tobytes() == y.tobytes()


def assert_same_as_reference(cfg: WorldConfig, seeds) -> None:
    for seed in seeds:
        rng = np.random.default_rng(seed)
        fast = generate_forest(cfg, rng)
        after_fast = rng.random()  # ... and it left the rng where the reference does
        rng = np.random.default_rng(seed)
        ref = generate_forest_reference(cfg, rng)
        assert after_fast == rng.random(), f"seed {seed}: rng stream differs"
        assert_same_forest(fast, ref)


needs_numba = pytest.mark.skipif(not HAVE_COMPILED_FOREST, reason="numba not installed")


@needs_numba
def test_compiled_equals_reference_default_config_300_seeds():
    assert_same_as_reference(CFG, range(300))


def test_world_seed_sequences_give_the_reference_forest():
    """The simulator seeds forests with spawned SeedSequences, not ints."""
    for s in range(10):
        forest_ss, _ = np.random.SeedSequence(s).spawn(2)
        a = generate_forest(CFG, np.random.default_rng(forest_ss))
        forest_ss, _ = np.random.SeedSequence(s).spawn(2)
        assert_same_forest(a, generate_forest_reference(CFG, np.random.default_rng(forest_ss)))


OTHER_CONFIGS = {
    "count_1": {"forest": {"trees_per_cell": (1, 1)}},
    "count_60": {"forest": {"trees_per_cell": (60, 60)}},
    "count_0_5": {"forest": {"trees_per_cell": (0, 5)}},
    "dense_gap_2": {"forest": {"trees_per_cell": (60, 60), "tree_min_gap_m": 2.0}},
    "gap_0": {"forest": {"tree_min_gap_m": 0.0}},
    "gap_negative": {"forest": {"tree_min_gap_m": -0.5}},  # trees may overlap a little
    "thin_trees": {"forest": {"tree_radius_m": (0.05, 0.1)}},
    "thick_trees": {"forest": {"tree_radius_m": (0.5, 1.0), "trees_per_cell": (60, 90)}},
    "one_radius": {"forest": {"tree_radius_m": (0.3, 0.3)}},  # r_i + r_j + gap == reach
    # an inverted range: radii exceed the k-d tree's query radius, which then decides
    "inverted_radii": {"forest": {"tree_radius_m": (0.55, 0.15)}},
    "clear_0": {"forest": {"clear_zone_m": 0.0}},
    "clear_6": {"forest": {"clear_zone_m": 6.0}},
    "tries_5": {"forest": {"max_tries": 5}},  # cells stay under-filled
    "tries_40_gap_2": {"forest": {"max_tries": 40, "tree_min_gap_m": 2.0}},
    "wide_task": {"task": {"goal_x_m": 48.0, "corridor_half_width_m": 24.0}},
    "cell_10": {"forest": {"cell_size_m": 10.0, "trees_per_cell": (10, 30)}},
}


@needs_numba
@pytest.mark.parametrize("name", sorted(OTHER_CONFIGS))
def test_compiled_equals_reference_other_configs(name):
    assert_same_as_reference(CFG.with_(**OTHER_CONFIGS[name]), range(40))


# Cells of the same pass are one cell apart; when |reach| = 2·r_max + gap is not below
# the cell size they can conflict, and the reference's surplus first-fit trees (beyond a
# cell's count) still block candidates of other cells. The compiled loop must then not
# stop at the count.
INTERACTING = {
    "small_cells": {"forest": {"cell_size_m": 1.0, "trees_per_cell": (1, 1), "max_tries": 20,
                               "clear_zone_m": 0.0}},
    "huge_gap": {"forest": {"tree_min_gap_m": 15.0, "trees_per_cell": (1, 3),
                            "max_tries": 30, "clear_zone_m": 0.0}},
}


def place_compiled(cfg: WorldConfig, seed: int, stop_early: bool) -> np.ndarray:
    """The compiled placement with the early stop forced on or off (its ``r`` array)."""
    fc = cfg.forest
    grid, target, u = forest_mod._draw(cfg, np.random.default_rng(seed))
    T = fc.trees_per_cell[1]
    xy = np.full((grid.n_cells, T, 2), PAD_XY)
    r = np.zeros((grid.n_cells, T))
    count = np.zeros(grid.n_cells, dtype=np.int64)
    r0, r1 = fc.tree_radius_m
    forest_mod._place(u, grid.nx, grid.ny, grid.x0, grid.y0, float(grid.cell), float(r0),
                      float(r1 - r0), float(fc.tree_min_gap_m), float(fc.clear_zone_m),
                      abs(2 * r1 + fc.tree_min_gap_m), target, stop_early, xy, r, count)
    return r


@needs_numba
@pytest.mark.parametrize("name", sorted(INTERACTING))
def test_compiled_equals_reference_when_same_pass_cells_interact(name):
    assert_same_as_reference(CFG.with_(**INTERACTING[name]), range(15))


@needs_numba
def test_same_pass_interaction_is_real_in_small_cells():
    """Guard for the test above: with 1 m cells and |reach| = 1.6 m, stopping every cell
    at its count gives other forests than the reference (the surplus trees matter)."""
    cfg = CFG.with_(**INTERACTING["small_cells"])
    differs = [not np.array_equal(place_compiled(cfg, s, True),
                                  generate_forest_reference(cfg, np.random.default_rng(s)).r)
               for s in range(10)]
    assert sum(differs) >= 3


@needs_numba
def test_early_stop_changes_nothing_in_the_normal_regime():
    """The other side of the same reasoning: with |reach| below the cell size, running
    every candidate (surplus retired at pass end) and stopping at the count agree."""
    for seed in range(20):
        np.testing.assert_array_equal(place_compiled(CFG, seed, True),
                                      place_compiled(CFG, seed, False))


@needs_numba
@settings(max_examples=30, deadline=None)
@given(**forest_params(max_count=80, max_gap=3.0),
       tries=st.integers(1, 300), cell=st.sampled_from([4.0, 8.0, 16.0]))
def test_compiled_equals_reference_for_any_config(seed, counts, radii, gap, clear, tries,
                                                  cell):
    cfg = forest_cfg(counts, radii, gap, clear, max_tries=tries, cell_size_m=cell)
    assert_same_as_reference(cfg, [seed])


def test_without_numba_generate_forest_is_the_reference(monkeypatch):
    monkeypatch.setattr(forest_mod, "_place", None)
    for seed in range(3):
        assert_same_forest(generate_forest(CFG, np.random.default_rng(seed)),
                           generate_forest_reference(CFG, np.random.default_rng(seed)))


def exact_sequential(cfg: WorldConfig, seed: int) -> Forest:
    """The rejection sampler as a plain loop, in the reference's exact arithmetic, into
    the same slots: cell by cell in pass order, candidates in draw order, a candidate
    kept when ``hypot(x, y) − r >= clear`` and, for every tree kept so far anywhere,
    not (``d <= reach`` and ``d < (r_a + r_b) + gap``); a cell stops at its count.
    Checks, independently of numba, that the reference's truncated first-fit sets are
    this loop (stopping at the count drops nothing that would have mattered)."""
    fc = cfg.forest
    rng = np.random.default_rng(seed)
    g, target, u = forest_mod._draw(cfg, rng)
    r0, r1 = fc.tree_radius_m
    reach = abs(2 * r1 + fc.tree_min_gap_m)
    T = fc.trees_per_cell[1]
    xy = np.full((g.n_cells, T, 2), PAD_XY)
    r = np.zeros((g.n_cells, T))
    count = np.zeros(g.n_cells, dtype=np.int64)
    kx: list[float] = []
    ky: list[float] = []
    kr: list[float] = []
    order = sorted(range(g.n_cells), key=lambda c: ((c // g.ny) % 2 * 2 + (c % g.ny) % 2, c))
    for c in order:
        ix, iy = divmod(c, g.ny)
        cx = g.x0 + (ix + u[c, :, 0]) * g.cell
        cy = g.y0 + (iy + u[c, :, 1]) * g.cell
        cr = r0 + u[c, :, 2] * (r1 - r0)
        clear = np.hypot(cx, cy) - cr >= fc.clear_zone_m
        k = 0
        for j in range(u.shape[1]):
            if k == target:
                break
            if not clear[j]:
                continue
            if kx:
                d = np.hypot(np.asarray(kx) - cx[j], np.asarray(ky) - cy[j])
                if ((d <= reach) & (d < (np.asarray(kr) + cr[j]) + fc.tree_min_gap_m)).any():
                    continue
            kx.append(cx[j])
            ky.append(cy[j])
            kr.append(cr[j])
            xy[c, k] = cx[j], cy[j]
            r[c, k] = cr[j]
            k += 1
        count[c] = k
    return Forest(grid=g, xy=xy, r=r, count=count, trees_per_cell=target)


@pytest.mark.parametrize("name,seeds", [("default", range(4)), ("tries_5", range(4)),
                                        ("dense_gap_2", range(2)), ("clear_6", range(2))])
def test_reference_is_the_sequential_loop_that_stops_at_the_count(name, seeds):
    cfg = CFG if name == "default" else CFG.with_(**OTHER_CONFIGS[name])
    for seed in seeds:
        assert_same_forest(exact_sequential(cfg, seed),
                           generate_forest_reference(cfg, np.random.default_rng(seed)))
