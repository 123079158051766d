"""Obstacle shapes (forest.trunk_irregularity, trunk_lean_deg, cluster_prob, branch_*,
shrubs_*): every obstacle a set of circles, seen by the ray cast and the swept-disc collision
unchanged.

Expected ranges are computed here by hand from the shapes' formulas (forestsim.sim.forest's
``trunk_circles``), cast by the real revolution of a world holding those circles; collisions
are checked against a brute-force swept-disc test over every circle of the forest."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
from testlib import place_trees

from forestsim.runs import world_from_dict
from forestsim.sim.config import WorldConfig, realistic_sensor
from forestsim.sim.forest import (
    BRANCH,
    DRAW_WIDTH,
    SHRUB,
    TRUNK,
    generate_forest,
    trunk_circles,
)
from forestsim.sim.kernel import K_NEAR
from forestsim.sim.world import COLLISION, RUNNING, BatchWorld

AHEAD, LEFT = 0, 270  # samples of the default sensor (1° apart, clockwise from forward)
FIELD = {"trunk_irregularity": 0.15, "trunk_lean_deg": 5.0, "cluster_prob": 0.1,
         "branch_prob": 0.2, "shrubs_per_cell": (0, 3)}
# the default world's forests, revolutions, rewards and poses for a few seeds, as hashed by
# ``_default_hash`` from the code before the shapes existed
DEFAULT_HASH = "5ba392655a5e9d9d16f3b25115397ec603f024c47b2a3440b09574d847f615f1"


def _default_hash(make_cfg=WorldConfig) -> str:
    h = hashlib.sha256()
    for cfg in (make_cfg(), make_cfg().with_(sensor=vars(realistic_sensor()), action_repeat=5)):
        w = BatchWorld(cfg, 3)
        w.reset_envs(range(3), [0, 1, 2024])
        for a in (w.tree_xy, w.tree_r, w._rev_dist):
            h.update(a.tobytes())
        rng = np.random.default_rng(0)
        for _ in range(30):
            obs, r, *_ = w.step(rng.uniform(-1, 1, (3, 2)) + np.array([0.7, 0.0]))
            for a in (obs, r, w.pos, w.near_r):
                h.update(a.tobytes())
    return h.hexdigest()


def test_all_switches_off_is_the_world_of_before_bit_for_bit():
    assert not WorldConfig().forest.shaped
    assert _default_hash() == DEFAULT_HASH


def test_switched_off_explicitly_is_the_default_world():
    def zeroed():
        return WorldConfig().with_(forest={"trunk_irregularity": 0.0, "trunk_lean_deg": 0.0,
                                           "cluster_prob": 0.0, "branch_prob": 0.0,
                                           "shrubs_per_cell": (0, 0),
                                           "branch_length_m": (0.5, 2.0)})
    assert _default_hash(zeroed) == DEFAULT_HASH


def _one(fc_kw, r=0.3, at=(6.0, 0.0), **draws):
    """The circles of one trunk at ``at`` with the switches ``fc_kw`` and hand-set draws."""
    fc = WorldConfig().with_(forest=fc_kw).forest
    full = {k: np.array([draws.get(k, [0.0] * w)], dtype=float) for k, w in DRAW_WIDTH.items()}
    xy, rr, kind, centre = trunk_circles(fc, 2.0, np.array([at]), np.array([r]), full)
    return xy, rr, kind, centre[0]


def _ranges(circles, pos=(0.0, 0.0)):
    w = BatchWorld(WorldConfig(), 1)
    w.reset_env(0, 3)
    place_trees(w, 0, [(x, y, r) for (x, y), r in zip(*circles[:2])], pos=pos)
    return w.last_rev.distance_m[0].copy()


def test_lean_10_deg_at_2_m_moves_the_section_2_tan_10_deg_towards_the_beam():
    # lean = max × u0 = 10°, direction 2π·0.5 = towards −x, i.e. the drone at the origin
    xy, r, _, centre = _one({"trunk_lean_deg": 10.0}, lean=[1.0, 0.5])
    off = 2.0 * math.tan(math.radians(10.0))
    assert off == pytest.approx(0.3527, abs=1e-4)
    assert centre == pytest.approx([6.0 - off, 0.0], abs=1e-12)
    assert _ranges((xy, r))[AHEAD] == pytest.approx(6.0 - off - 0.3, abs=1e-9)
    # a section that would lean into the start's clear zone leans the other way
    _, _, _, c = _one({"trunk_lean_deg": 45.0}, at=(3.0, 0.0), lean=[1.0, 0.5])
    assert c == pytest.approx([5.0, 0.0], abs=1e-12)


def test_lean_in_generated_forests_is_within_altitude_tan_max_and_uses_it():
    base = generate_forest(WorldConfig(), np.random.default_rng(5))
    leaned = generate_forest(WorldConfig().with_(forest={"trunk_lean_deg": 10.0}),
                             np.random.default_rng(5))
    bxy, br = base.flat()
    lxy, lr = leaned.flat()
    assert len(lr) == len(br) and (leaned.kind[leaned.r > 0] == TRUNK).all()
    # each section is its base's circle, moved by at most 2·tan(10°)
    d = np.hypot(*(lxy[:, None, :] - bxy[None, :, :]).transpose(2, 0, 1))
    d[lr[:, None] != br[None, :]] = np.inf
    off = d.min(axis=1)
    assert off.max() <= 2.0 * math.tan(math.radians(10.0)) + 1e-9
    assert off.max() > 0.3 and np.median(off) > 0.05


def test_irregular_trunk_reaches_r_1_plus_irr_e_along_its_long_axis():
    # long axis towards the drone (θ = π), that lobe stretched fully (e = 1), no side lobes
    xy, r, _, _ = _one({"trunk_irregularity": 0.25}, r=0.4,
                       irregularity=[0.5, 1.0, 0.0, 0.0, 0.5, 0.5, 0.0, 0.0])
    assert len(r) == 3  # the core and the two lobes of the long axis
    assert _ranges((xy, r))[AHEAD] == pytest.approx(6.0 - 0.4 * 1.25, abs=1e-9)


def test_irregular_outline_stays_within_plus_minus_irr_times_r():
    rng = np.random.default_rng(1)
    irr = 0.3
    fc = WorldConfig().with_(forest={"trunk_irregularity": irr}).forest
    reach = []
    for _ in range(200):
        r0 = rng.uniform(0.15, 0.55)
        xy, r, _, _ = trunk_circles(fc, 2.0, np.array([[10.0, 0.0]]), np.array([r0]),
                                    {"irregularity": rng.random((1, 8))})
        assert 3 <= len(r) <= 5 and r[0] == pytest.approx(r0 * (1 - irr))  # the core first
        far = np.hypot(*(xy - [10.0, 0.0]).T) + r
        assert far.max() <= r0 * (1 + irr) + 1e-12  # within r(1 + irr) of the centre
        reach.append(far.max() / r0)
    # the long axis reaches out to r(1 + irr·e), e ∈ [0.5, 1]: an outline, not a circle
    assert min(reach) >= 1 + 0.5 * irr - 1e-12 and max(reach) > 1 + 0.95 * irr


def test_cluster_of_three_touching_stems_inside_the_footprint():
    xy, r, _, _ = _one({"cluster_prob": 1.0}, r=0.4, cluster=[0.0, 1.0, 1.0, 0.0, 0.5])
    rs = 2 * 0.4 * math.sin(math.pi / 3) / (2 * math.sin(math.pi / 3) + 2)
    assert len(r) == 3 and r == pytest.approx([rs] * 3, abs=1e-12)
    assert rs == pytest.approx(0.1856, abs=1e-4)
    d = np.hypot(*(xy - [6.0, 0.0]).T)
    assert d + r == pytest.approx([0.4] * 3, abs=1e-12)  # out to the footprint, not beyond
    pair = np.hypot(*(xy[:, None] - xy[None, :]).transpose(2, 0, 1))[np.triu_indices(3, 1)]
    assert pair == pytest.approx([2 * rs] * 3, abs=1e-12)  # touching
    rng = _ranges((xy, r))
    assert rng[AHEAD] == pytest.approx(6.0 - 0.4, abs=1e-9)  # the stem towards the drone
    # two stems 4 cm apart: narrower, and within the footprint
    xy2, r2, _, _ = _one({"cluster_prob": 1.0}, r=0.4, cluster=[0.0, 0.0, 1.0, 0.8, 0.0])
    assert len(r2) == 2 and r2[0] == pytest.approx((2 * 0.4 - 0.04) / 4, abs=1e-12)
    assert np.hypot(*(xy2[0] - xy2[1])) == pytest.approx(2 * r2[0] + 0.04, abs=1e-12)


def test_cluster_prob_one_makes_every_trunk_stems_inside_its_footprint():
    cfg = WorldConfig().with_(forest={"cluster_prob": 1.0})
    base = generate_forest(WorldConfig(), np.random.default_rng(8))
    f = generate_forest(cfg, np.random.default_rng(8))
    bxy, br = base.flat()
    sxy, sr = f.flat()
    assert 2 * len(br) <= len(sr) <= 3 * len(br)
    # every stem inside some base's footprint, and smaller than it
    d = np.hypot(*(sxy[:, None, :] - bxy[None, :, :]).transpose(2, 0, 1))
    inside = (d + sr[:, None] <= br[None, :] + 1e-12) & (sr[:, None] < br[None, :])
    assert inside.any(axis=1).all()


def test_branch_of_known_length_returns_at_its_tip_and_across_it():
    # length 1.0 m, radius 2 cm, pointing at the drone from a 0.3 m trunk 6 m ahead
    u = [0.0, (1.0 - 0.3) / 0.9, (0.02 - 0.01) / 0.02, 0.5]
    xy, r, kind, _ = _one({"branch_prob": 1.0}, branch=u)
    chain = kind == BRANCH
    assert r[chain] == pytest.approx(0.02) and chain.sum() == math.ceil(0.96 / 0.038) + 1
    steps = np.diff(np.sort(xy[chain, 0]))
    assert steps.max() <= 1.9 * 0.02 + 1e-12  # overlapping: no gap to slip through
    assert _ranges((xy, r))[AHEAD] == pytest.approx(6.0 - 0.3 - 1.0, abs=1e-9)  # 4.7 m
    # a beam crossing the branch (from 2 m to its side) returns within a radius of 2 m
    side = _ranges((xy, r), pos=(5.2, -2.0))[LEFT]
    assert 2.0 - 0.02 - 1e-9 <= side <= 2.0


def _shrub_forest(seed=4, **kw):
    cfg = WorldConfig().with_(forest={"shrubs_per_cell": (2, 4), **kw})
    return cfg, generate_forest(cfg, np.random.default_rng(seed))


def test_a_shrub_returns_a_scatter_of_ranges_not_an_arc():
    _, f = _shrub_forest(shrub_radius_m=(0.9, 1.0), shrub_density_per_m2=6.0)
    m = f.r > 0
    xy, r, kind = f.xy[m], f.r[m], f.kind[m]
    twigs = kind == SHRUB
    assert twigs.any() and (r[twigs] >= 0.01).all() and (r[twigs] <= 0.03).all()
    # one shrub: the twigs within its radius of the first one's neighbourhood centre
    seed_xy = xy[twigs][0]
    own = twigs & (np.hypot(*(xy - seed_xy).T) < 0.9)
    centre = xy[own].mean(axis=0)
    own = twigs & (np.hypot(*(xy - centre).T) <= 1.05)
    # about density × area twigs (a jittered grid: one per 1/6 m² square)
    assert 0.5 * 6 * math.pi * 0.9 ** 2 < own.sum() < 1.5 * 6 * math.pi * 1.0 ** 2
    pos = centre - [5.0, 0.0]
    d = _ranges((xy[own], r[own]), pos=tuple(pos))
    width = np.r_[0:12, 349:360]  # ±11.5° ≈ ±1 m at 5 m
    hits = d[width][d[width] > 0]
    assert len(hits) >= 5
    assert hits.max() - hits.min() > 0.5  # ranges through the depth of the shrub
    assert (d[width] == 0).any() or len(np.unique(np.round(hits, 2))) > 5
    assert hits.min() >= 4.0 - 0.05 and hits.max() <= 6.0 + 0.05


def test_shrubs_are_clear_of_trunks_other_shrubs_and_the_start():
    cfg, f = _shrub_forest(shrubs_per_cell=(3, 6), trunk_irregularity=0.2)
    m = f.r > 0
    xy, r, kind = f.xy[m], f.r[m], f.kind[m]
    tw, tr = xy[kind == SHRUB], r[kind == SHRUB]
    kxy, kr = xy[kind == TRUNK], r[kind == TRUNK]
    gap = np.hypot(*(tw[:, None] - kxy[None]).transpose(2, 0, 1)) - tr[:, None] - kr[None]
    assert gap.min() >= 0.0
    assert (np.hypot(*xy.T) - r >= cfg.forest.clear_zone_m).all()


def test_switch_streams_are_separate_and_trunks_stay_where_they_were():
    def circles(**kw):
        f = generate_forest(WorldConfig().with_(forest=kw), np.random.default_rng(11))
        m = f.r > 0
        keyed = {}
        for k in (TRUNK, BRANCH, SHRUB):
            sel = f.kind[m] == k
            keyed[k] = sorted(map(tuple, np.c_[f.xy[m][sel], f.r[m][sel]].tolist()))
        return keyed

    plain = circles()
    branch = circles(branch_prob=0.5)
    shrubs = circles(shrubs_per_cell=(1, 3))
    both = circles(branch_prob=0.5, shrubs_per_cell=(1, 3))
    assert branch[TRUNK] == shrubs[TRUNK] == both[TRUNK] == plain[TRUNK]
    assert both[BRANCH] == branch[BRANCH] and len(branch[BRANCH]) > 0
    assert both[SHRUB] == shrubs[SHRUB] and len(shrubs[SHRUB]) > 0


def test_same_seed_same_forest_and_episode_with_the_switches_on():
    cfg = WorldConfig().with_(forest=FIELD)

    def fly(seed):
        w = BatchWorld(cfg, 2)
        w.reset_envs([0, 1], [seed, seed + 1])
        rng = np.random.default_rng(0)
        for _ in range(40):
            w.step(rng.uniform(-1, 1, (2, 2)) + np.array([0.8, 0.0]))
        return w.forest_of(0), w.kinds_of(0), w._rev_dist.copy(), w.pos.copy()

    a, b, c = fly(3), fly(3), fly(4)
    for x, y in zip(a[0] + a[1:], b[0] + b[1:]):
        np.testing.assert_array_equal(x, y)
    assert len(a[0][1]) != len(c[0][1]) or not np.array_equal(a[0][1], c[0][1])
    kinds = set(a[1].tolist())
    assert kinds <= {TRUNK, BRANCH, SHRUB} and TRUNK in kinds and len(a[1]) == len(a[0][1])


def test_kinds_are_all_trunks_in_the_default_world():
    w = BatchWorld(WorldConfig(), 1)
    w.reset_env(0, 2)
    assert len(w.kinds_of(0)) == len(w.forest_of(0)[1]) > 0
    assert (w.kinds_of(0) == TRUNK).all() and w.near_r.shape[1] == K_NEAR


def _brute(p0, p1, xy, r, radius):
    """Swept-disc contact of the step ``p0 → p1`` and the clearance at ``p1``, over every
    circle (the kernel's formulas)."""
    s = p1 - p0
    seg2 = max(float(s @ s), 1e-18)
    w = xy - p0
    t = np.clip((w @ s) / seg2, 0.0, 1.0)
    h = w - t[:, None] * s
    hit = (np.sqrt((h ** 2).sum(axis=1)) - r - radius <= 0.0).any()
    e = xy - p1
    return bool(hit), float((np.sqrt((e ** 2).sum(axis=1)) - r - radius).min())


DENSE = {"trunk_irregularity": 0.3, "trunk_lean_deg": 10.0, "cluster_prob": 0.3,
         "branch_prob": 1.0, "branch_radius_m": (0.01, 0.015), "shrubs_per_cell": (8, 12),
         "shrub_density_per_m2": 100.0, "twig_radius_m": (0.01, 0.015)}


def test_a_circle_beyond_the_16_nearest_is_hit_on_its_first_touching_step():
    """20 twigs just behind the drone (bark 0.22 m away) and one ahead (bark 0.27 m): at
    1 m/s the body (0.2 m) touches the one ahead on physics step 4, before the next
    revolution refreshes the near list. The K_NEAR nearest alone hold only the twigs
    behind; with the shapes on the list keeps everything within reach."""
    ring = [(0.23 * math.cos(a), 0.23 * math.sin(a), 0.01)
            for a in np.radians(np.linspace(120.0, 240.0, 20))]

    def first_hit(cfg):
        w = BatchWorld(cfg, 1)
        w.reset_env(0, 1)
        place_trees(w, 0, [*ring, (0.28, 0.0, 0.01)], vel=(1.0, 0.0))
        for k in range(1, 10):
            w.step(np.array([[1.0, 0.0]]))
            if w.outcome[0] == COLLISION:
                return k
        return None

    assert first_hit(WorldConfig().with_(forest={"branch_prob": 0.5})) == 4
    assert first_hit(WorldConfig()) == 6  # the 16 nearest alone: a revolution late


def test_no_collision_missed_among_dense_branches_and_shrubs(n=8):
    """Every physics step of flights into dense shapes: the world's collision is exactly the
    brute-force test over every circle, and its clearance is exact whenever it matters
    (below the near-tree distance)."""
    cfg = WorldConfig(sensor=realistic_sensor()).with_(forest=DENSE)
    w = BatchWorld(cfg, n)
    w.reset_envs(range(n), range(500, 500 + n))
    forests = [w.forest_of(i) for i in range(n)]
    radius, near = cfg.drone.drone_radius_m, cfg.task.near_tree_m
    rng = np.random.default_rng(1)
    run_min = np.full(n, np.inf)
    collisions = crowded = 0
    for _ in range(1500):
        live = np.flatnonzero(w.outcome == RUNNING)
        if not len(live):
            break
        crowded = max(crowded, int((w.near_r > 0).sum(axis=1).max()))
        before = w.pos.copy()
        a = np.c_[np.ones(n), rng.uniform(-1, 1, n)]
        w.step(a)
        for i in live:
            hit, cl = _brute(before[i], w.pos[i], *forests[i], radius)
            assert hit == (w.outcome[i] == COLLISION), (i, w.steps[i])
            collisions += hit
            run_min[i] = min(run_min[i], cl)
            if run_min[i] < near:
                assert w.min_clearance[i] == pytest.approx(run_min[i], abs=1e-12)
    assert collisions >= n // 2  # the test flew into things
    assert crowded > K_NEAR  # ... where more than K_NEAR circles were within reach


@pytest.mark.parametrize(("key", "value", "message"), [
    ("trunk_irregularity", 0.6, "forest.trunk_irregularity must be a finite number in "
                                "\\[0, 0.5\\]"),
    ("trunk_lean_deg", -1.0, "forest.trunk_lean_deg must be a finite number in \\[0, 45\\]"),
    ("cluster_prob", 1.5, "forest.cluster_prob must be a finite number in \\[0, 1\\]"),
    ("branch_prob", "x", "forest.branch_prob must be a finite number"),
    ("branch_length_m", [1.2, 0.3], "forest.branch_length_m must be a pair low ≤ high"),
    ("branch_length_m", [0.05, 1.0], "forest.branch_length_m must start at ≥ 2 × "
                                     "forest.branch_radius_m"),
    ("branch_radius_m", [0.0, 0.02], "forest.branch_radius_m must be a pair low ≤ high of "
                                     "numbers > 0"),
    ("shrubs_per_cell", [1.5, 3], "forest.shrubs_per_cell must be a pair low ≤ high of "
                                  "integers ≥ 0"),
    ("shrub_radius_m", [0.3], "forest.shrub_radius_m must be a pair"),
    ("shrub_density_per_m2", 0.0, "forest.shrub_density_per_m2 must be a finite number in"),
    ("twig_radius_m", [0.03, 0.01], "forest.twig_radius_m must be a pair"),
])
def test_bad_shape_keys_get_one_precise_error(key, value, message):
    with pytest.raises(Exception, match=message) as e:
        world_from_dict({"forest": {key: value}}, flag="--world")
    assert str(e.value).startswith("--world: ") and "\n" not in str(e.value)


def test_compiled_shapes_equal_their_python_loops_and_the_reference_placement():
    from forestsim.sim import forest as F

    cfg = WorldConfig().with_(forest={**FIELD, "branch_prob": 0.5, "cluster_prob": 0.3})
    f = F.generate_forest(cfg, np.random.default_rng(21))
    ref = F.generate_forest_reference(cfg, np.random.default_rng(21))
    for a, b in ((f.xy, ref.xy), (f.r, ref.r), (f.kind, ref.kind)):
        np.testing.assert_array_equal(a, b)
    rng = np.random.default_rng(2)
    base = F.generate_forest(WorldConfig(), np.random.default_rng(21))
    bxy, br = base.flat()
    u = {k: rng.random((len(br), w)) for k, w in DRAW_WIDTH.items()}
    args = (bxy[:, 0].copy(), bxy[:, 1].copy(), br.copy(), 2.0, 0.15, 5.0, 2.5, 0.3, 0.5,
            np.array([0.3, 1.2]), np.array([0.01, 0.03]), u["irregularity"], u["lean"],
            u["cluster"], u["branch"])
    for a, b in zip(F._trunks(*args), F._trunks_py(*args)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    xy, r, kind = np.c_[rng.uniform(-40, 50, 3000), rng.uniform(-32, 32, 3000)], \
        rng.uniform(0.01, 0.5, 3000), rng.integers(0, 3, 3000).astype(np.int8)
    g = base.grid
    bargs = (xy, r, kind, g.x0, g.y0, float(g.cell), g.nx, g.ny, 60)
    for a, b in zip(F._bucket(*bargs), F._bucket_py(*bargs)):
        np.testing.assert_array_equal(a, b)
    sx, sy = rng.uniform(-30, 40, (40, 16)), rng.uniform(-30, 30, (40, 16))
    outer = rng.uniform(0.3, 1.0, (40, 16))
    picks = [np.full(40, -1, dtype=np.int64) for _ in range(2)]
    for fn, pick in zip((F._shrub_spots, F._shrub_spots_py), picks):
        fn(sx, sy, outer, outer > 0.4, xy[:, 0].copy(), xy[:, 1].copy(), r, g.x0, g.y0,
           g.nx * g.cell, g.ny * g.cell, pick)
    np.testing.assert_array_equal(*picks)
    assert (picks[0] >= 0).any() and (picks[0] < 0).any()
