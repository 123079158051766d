"""The RPLIDAR A2's return model (sensor.return_model: returns by chance, minimum range,
quality) and the vio / gps estimate presets.

Expected values are computed here by hand from SensorConfig's documented form: a hit at
exact range d on a circle of radius r returns with p = p_range(d)·p_width(w),
p_range = 1 up to return_range_full_m, then linear to return_prob_at_max at range_max;
p_width = min(1, w / return_width_full_deg), w = 2·asin(r/(d + r)); the ground's
p_ground = min(1, return_ground_full_m / d); quality = 4·round(63·p·(1 − d/(2·range_max)))."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
from testlib import place_trees

from forestsim.runs import world_from_dict
from forestsim.sim import raycast
from forestsim.sim.config import (
    OTHER_ESTIMATES,
    EstimateConfig,
    WorldConfig,
    estimate_from_dict,
    realistic_sensor,
)
from forestsim.sim.raycast import GRAVITY_M_S2
from forestsim.sim.world import BatchWorld

A2 = WorldConfig().with_(sensor={"return_model": True})
AHEAD = 0  # sample 0 of the default sensor looks forward


def hand_probability(d: float, r: float | None, full=8.0, at_max=0.5, width=1.0,
                     ground_full=4.0, range_max=16.0) -> float:
    pr = 1.0 if d <= full else 1.0 - (1.0 - at_max) * (d - full) / (range_max - full)
    if r is None:  # the ground
        return pr * min(1.0, ground_full / d)
    w = math.degrees(2.0 * math.asin(r / (d + r)))
    return pr * min(1.0, w / width)


def hand_quality(d: float, p: float, range_max=16.0) -> int:
    return 4 * min(max(round(63.0 * p * (1.0 - 0.5 * d / range_max)), 1), 63)


def revolutions(cfg: WorldConfig, trees, n: int, accel=(0.0, 0.0)):
    """(distance, quality) of ``n`` revolutions of a world at rest at the origin."""
    w = BatchWorld(cfg, 1)
    w.reset_env(0, 7)
    w.accel[0] = accel
    place_trees(w, 0, trees)
    dist, qual = [w.last_rev.distance_m[0].copy()], [w.last_rev.quality[0].copy()]
    for _ in range(n - 1):
        w._scan(np.array([0]))
        dist.append(w.last_rev.distance_m[0].copy())
        qual.append(w.last_rev.quality[0].copy())
    return np.array(dist), np.array(qual)


def test_a_wide_trunk_near_always_returns_with_the_quality_of_its_range():
    geometric = BatchWorld(WorldConfig(), 1)
    geometric.reset_env(0, 7)
    place_trees(geometric, 0, [(3.0, 0.0, 0.5)])
    exact = geometric.last_rev.distance_m[0]
    seen = exact > 0
    assert seen.sum() > 10 and exact[AHEAD] == pytest.approx(2.5, abs=1e-12)
    d, q = revolutions(A2, [(3.0, 0.0, 0.5)], 50)
    np.testing.assert_array_equal(d, np.broadcast_to(exact, d.shape))  # every beam, always
    assert (q[:, ~seen] == 0).all()
    assert (q[:, AHEAD] == hand_quality(2.5, 1.0)).all() and hand_quality(2.5, 1.0) == 232


def test_a_thin_circle_far_returns_with_the_computed_probability():
    """r = 5 cm, centre 12 m ahead: p = 0.753 · 0.477 = 0.36; binomial over 3000 revolutions."""
    d_hit = 12.0 - 0.05
    p = hand_probability(d_hit, 0.05)
    assert p == pytest.approx((1 - 0.5 * 3.95 / 8) * math.degrees(2 * math.asin(0.05 / 12)),
                              rel=1e-12)
    assert 0.35 < p < 0.37
    n = 3000
    d, q = revolutions(A2, [(12.0, 0.0, 0.05)], n)
    assert (d[:, 1:] == 0).all()  # only the beam ahead meets it
    back = d[:, AHEAD] > 0
    k = int(back.sum())
    assert abs(k - n * p) < 4.5 * math.sqrt(n * p * (1 - p))
    np.testing.assert_allclose(d[back, AHEAD], d_hit, atol=1e-9)
    assert (q[back, AHEAD] == hand_quality(d_hit, p)).all() and (q[~back, AHEAD] == 0).all()
    # neither stuck nor alternating: runs of returns look independent
    both = (back[1:] & back[:-1]).sum()
    assert abs(both - (n - 1) * p * p) < 5 * math.sqrt((n - 1) * p * p)


def test_ground_returns_weaken_with_range():
    """Pitched 10° at 2 m, the ground is 11.34 m ahead: p = p_range · 4 / 11.34 = 0.28."""
    a = GRAVITY_M_S2 * math.tan(math.radians(10.0))
    cfg = A2.with_(sensor={"ground_returns": True, "tilt_from_acceleration": True})
    d_hit = 2.0 / math.tan(math.radians(10.0))
    p = hand_probability(d_hit, None)
    assert 0.27 < p < 0.29
    n = 2000
    d, q = revolutions(cfg, [], n, accel=(a, 0.0))
    back = d[:, AHEAD] > 0
    assert abs(back.sum() - n * p) < 4.5 * math.sqrt(n * p * (1 - p))
    np.testing.assert_allclose(d[back, AHEAD], d_hit, rtol=1e-12)
    assert (q[back, AHEAD] == hand_quality(d_hit, p)).all()


def test_below_the_minimum_range_the_a2_reports_zero():
    """Bark 0.1 m from the LiDAR: without the return model the sample reports 0.1 m (and
    perception clips it to range_min, 0.15 m); the A2 reports 0, quality 0."""
    tree = [(0.6, 0.0, 0.5)]
    w = BatchWorld(WorldConfig(), 1)
    w.reset_env(0, 7)
    place_trees(w, 0, tree)
    assert w.last_rev.distance_m[0, AHEAD] == pytest.approx(0.1, abs=1e-12)
    assert w.last_rev.quality is None
    d, q = revolutions(A2, tree, 1)
    assert d[0, AHEAD] == 0 and q[0, AHEAD] == 0
    # the same with range noise: a noisy range below the minimum is 0 too
    d, q = revolutions(A2.with_(sensor={"noise_std_m": 0.02}), tree, 5)
    assert (d[:, AHEAD] == 0).all() and (q[:, AHEAD] == 0).all()
    d, _ = revolutions(A2, [(0.66, 0.0, 0.5)], 1)  # 0.16 m: above it
    assert d[0, AHEAD] == pytest.approx(0.16, abs=1e-12)


def test_quality_falls_with_range_and_for_thin_targets():
    sure = A2.with_(sensor={"return_prob_at_max": 1.0, "return_width_full_deg": 0.0})
    qs = []
    for x in (1.0, 3.0, 6.0, 9.0, 12.0, 15.0):
        d, q = revolutions(sure, [(x + 0.5, 0.0, 0.5)], 1)
        assert d[0, AHEAD] == pytest.approx(x, abs=1e-9)
        assert q[0, AHEAD] == hand_quality(x, 1.0)
        qs.append(int(q[0, AHEAD]))
    assert qs == sorted(qs, reverse=True) and qs[0] > qs[-1]
    assert qs[0] == 244 and qs[-1] == 132  # 63·(1 − 1/32) → 61, 63·(1 − 15/32) → 33
    # at one range, a thin trunk (when it returns) reports less than a wide one
    _, q_wide = revolutions(A2, [(10.5, 0.0, 0.5)], 1)
    _, q_thin = revolutions(A2, [(10.02, 0.0, 0.02)], 40)
    thin = q_thin[:, AHEAD][q_thin[:, AHEAD] > 0]
    assert len(thin) > 0 and (thin < q_wide[0, AHEAD]).all()
    assert set(thin.tolist()) == {hand_quality(10.0, hand_probability(10.0, 0.02))}


def test_the_cast_reports_the_radius_of_the_circle_each_beam_hit():
    rng = np.random.default_rng(4)
    M = 360
    ang = np.deg2rad(np.arange(M) * -1.0)
    ux, uy = np.cos(ang), np.sin(ang)
    for _ in range(10):
        k = 60
        txy = rng.uniform(-12, 12, (k, 2))
        tr = rng.uniform(0.05, 0.6, k)
        keep = np.hypot(*txy.T) > tr + 0.3
        txy, tr = txy[keep], tr[keep]
        ox = np.zeros(M)
        out, hit_r, plain = np.empty(M), np.empty(M), np.empty(M)
        args = (0.0, 0.0, 0.0, ox, ox, False, ux, uy, 0.0, 0.0, -1.0, 1.0, 1e-9,
                np.ascontiguousarray(txy[:, 0]), np.ascontiguousarray(txy[:, 1]), tr, len(tr),
                16.0)
        raycast._cast_world(*args, out, hit_r)
        raycast._cast_world(*args, plain, np.empty(0))
        t = raycast.ray_circle_t(0.0, 0.0, ux[:, None], uy[:, None], txy[None, :, 0],
                                 txy[None, :, 1], tr[None, :])
        near = t.argmin(axis=1)
        hit = np.isfinite(out)
        assert hit.sum() > 20
        np.testing.assert_array_equal(out, plain)  # the radii change no range
        np.testing.assert_allclose(out[hit], t[hit, near[hit]], rtol=1e-12)
        np.testing.assert_array_equal(hit_r[hit], tr[near[hit]])
        assert (hit_r[~hit] == 0).all()


@pytest.mark.parametrize(("key", "value", "message"), [
    ("return_model", "yes", "sensor.return_model must be true or false, not 'yes'"),
    ("return_prob_at_max", 1.5, "sensor.return_prob_at_max must be a finite number in "
                                r"\[0, 1\], not 1.5"),
    ("return_range_full_m", -1.0, "sensor.return_range_full_m must be a finite number ≥ 0"),
    ("return_width_full_deg", float("nan"), "sensor.return_width_full_deg must be a finite"),
    ("return_ground_full_m", 0.0, "sensor.return_ground_full_m must be a finite number > 0"),
    ("return_width_full_deg", 2.0, "sensor.return_width_full_deg acts only with the return "
                                   "model: set sensor.return_model=true"),
])
def test_bad_return_keys_get_one_precise_error(key, value, message):
    with pytest.raises(Exception, match=message) as e:
        world_from_dict({"sensor": {key: value}}, flag="--world")
    assert str(e.value).startswith("--world: ") and "\n" not in str(e.value)


def _digest(cfg: WorldConfig, n: int = 4, steps: int = 60, seed0: int = 100) -> str:
    w = BatchWorld(cfg, n)
    w.reset_envs(range(n), range(seed0, seed0 + n))
    rng = np.random.default_rng(0)
    h = hashlib.sha256()
    for _ in range(steps):
        obs, r, _, _ = w.step(rng.uniform(-1, 1, (n, 2)))
        for a in (w._rev_angle, w._rev_dist, obs, r):
            h.update(a.tobytes())
    return h.hexdigest()[:16]


REALISTIC = WorldConfig().with_(sensor=vars(realistic_sensor()))
GROUND = WorldConfig().with_(sensor={**vars(realistic_sensor()), "ground_returns": True,
                                     "tilt_from_acceleration": True, "altitude_m": 0.5},
                             forest={"terrain_grade": 0.05})


@pytest.mark.parametrize(("cfg", "digest"), [
    (WorldConfig(), "e8153673b929b9f6"),
    (REALISTIC, "5f5f6efdb3b6a382"),
    (GROUND, "8d64c3f0ac787ead"),
])
def test_switched_off_the_world_is_what_it_was_bit_for_bit(cfg, digest):
    """Revolutions, observations and rewards of 4 seeds × 60 steps, hashed before the
    return model existed."""
    assert _digest(cfg) == digest


def test_the_return_model_shifts_no_other_draw():
    """Every hit sure to return and no minimum range: the same bits as without the model."""
    sure = {"return_model": True, "return_range_full_m": 16.0, "return_width_full_deg": 0.0,
            "return_ground_full_m": 1e9, "range_min_m": 0.0}
    for cfg in (REALISTIC, GROUND):
        assert _digest(cfg.with_(sensor=sure)) == _digest(cfg.with_(sensor={"range_min_m": 0.0}))
    assert _digest(REALISTIC.with_(sensor={"return_model": True})) != _digest(REALISTIC)


def test_a_world_returns_the_same_alone_and_in_a_batch():
    """... and in a batch spread over numba's threads."""
    cfg = GROUND.with_(sensor={"return_model": True})
    w1, w5 = BatchWorld(cfg, 1), BatchWorld(cfg, 5)
    wt = BatchWorld(cfg, 5, threads=True)
    w1.reset_env(0, 3)
    w5.reset_envs(np.arange(5), [10, 11, 3, 12, 13])
    wt.reset_envs(np.arange(5), [13, 12, 11, 10, 3])
    rng = np.random.default_rng(2)
    dropped = 0
    for _ in range(40):
        a = rng.uniform(-1, 1, (5, 2)) + np.array([0.8, 0.0])
        w1.step(a[2:3])
        w5.step(a)
        wt.step(np.concatenate([a[[4, 3, 1, 0]], a[2:3]]))
        for w, i in ((w5, 2), (wt, 4)):
            np.testing.assert_array_equal(w1._rev_dist[0], w._rev_dist[i])
            np.testing.assert_array_equal(w1._rev_quality[0], w._rev_quality[i])
        q = w1._rev_quality[0]
        assert ((q > 0) == (w1._rev_dist[0] > 0)).all()
        dropped += int(((q > 0) & (q < 4 * 63)).sum())
    assert dropped > 0


def test_the_revolution_carries_its_quality_only_with_the_return_model():
    w = BatchWorld(A2, 2)
    w.reset_envs([0, 1], [5, 6])
    rev = w.last_rev
    assert rev.quality.dtype == np.uint8 and rev.quality.shape == rev.distance_m.shape
    assert ((rev.quality > 0) == (rev.distance_m > 0)).all()
    assert rev.quality.max() <= 252 and (rev.quality % 4 == 0).all()


# ----------------------------------------------------------------------------- estimates
def test_vio_and_gps_presets_load_through_world_overrides():
    from forestsim.runs import world_for

    for name in ("vio", "gps"):
        preset = OTHER_ESTIMATES[name]
        assert estimate_from_dict({"preset": name}) == preset and preset.enabled
        assert preset.flown
        got = world_for(None, [f"estimate.preset={name}", "estimate.velocity_delay_s=0.04"],
                        False)
        assert got.estimate == EstimateConfig(**{**vars(preset), "velocity_delay_s": 0.04})
        assert world_for(None, [f"estimate.preset={name}"], False).velocity_delay_steps == \
            round(preset.velocity_delay_s / 0.02)
    vio, gps = OTHER_ESTIMATES["vio"], OTHER_ESTIMATES["gps"]
    # the T265 is the quicker, quieter velocity source; GPS has no drift but a larger offset
    assert vio.velocity_noise_std_m_s < gps.velocity_noise_std_m_s
    assert vio.velocity_delay_s < gps.velocity_delay_s
    assert vio.heading_drift_deg_per_sqrt_s > 0 == gps.heading_drift_deg_per_sqrt_s
    assert vio.heading_error_std_deg < gps.heading_error_std_deg
    with pytest.raises(ValueError, match=r"unknown estimate.preset 'rtk' \(known: \['gps', "):
        estimate_from_dict({"preset": "rtk"})


def test_a_preset_flies():
    cfg = WorldConfig().with_(estimate=OTHER_ESTIMATES["gps"], observe_velocity=True)
    w = BatchWorld(cfg, 2)
    w.reset_envs([0, 1], [1, 2])
    for _ in range(20):
        w.step(np.array([[1.0, 0.0], [1.0, 0.0]]))
    assert not np.allclose(w.vel_meas, w.vel)
