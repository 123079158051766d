"""Ground returns of the tilted scan plane and of sloped terrain (forestsim.sim.raycast's
ground geometry, compiled into the revolution of forestsim.sim.kernel).

Expected ranges are computed here by hand: from height h a beam meets the ground at the
horizontal range h / slope, slope = tan(pitch)·cos θ − tan(roll)·sin θ + grade along it;
tan(tilt) = a / g₀ for the acceleration a the physics step applied."""

from __future__ import annotations

import math

import numpy as np
import pytest
from testlib import place_trees

from forestsim.runs import world_from_dict
from forestsim.sim import kernel
from forestsim.sim.config import WorldConfig, realistic_sensor
from forestsim.sim.raycast import GRAVITY_M_S2, ground_ranges
from forestsim.sim.world import COLLISION, RUNNING, BatchWorld

G0 = GRAVITY_M_S2
GROUND = WorldConfig().with_(sensor={"ground_returns": True, "tilt_from_acceleration": True})
# samples of the default sensor (1° apart, clockwise from forward)
AHEAD, RIGHT, BEHIND, LEFT = 0, 90, 180, 270


def revolution(cfg=GROUND, accel=(0.0, 0.0), grad=(0.0, 0.0), trees=()):
    """The reported ranges (m, 0 = none) of one revolution of a world with ``trees``, the
    drone at the origin after a step of acceleration ``accel`` on terrain rising ``grad``."""
    w = BatchWorld(cfg, 1)
    w.reset_env(0, 7)
    w.accel[0] = accel
    w.terrain_grad[0] = grad
    place_trees(w, 0, list(trees))
    return w.last_rev.distance_m[0].copy()


def tilt_accel(deg: float) -> float:
    return G0 * math.tan(math.radians(deg))


def test_pitch_6_deg_puts_the_ground_at_19_m_beyond_range_10_deg_at_11_3_m_ahead():
    assert 2.0 / math.tan(math.radians(6.0)) == pytest.approx(19.03, abs=0.01)
    d6 = revolution(accel=(tilt_accel(6.0), 0.0))
    assert (d6 == 0).all()  # 19 m > 16 m: nothing
    d10 = revolution(accel=(tilt_accel(10.0), 0.0))
    assert d10[AHEAD] == pytest.approx(2.0 / math.tan(math.radians(10.0)), abs=1e-9)
    assert d10[AHEAD] == pytest.approx(11.34, abs=0.01)
    assert d10[BEHIND] == 0 and d10[RIGHT] == 0 and d10[LEFT] == 0
    # 30° off the nose the beam descends at tan 10°·cos 30°
    assert d10[30] == pytest.approx(2.0 / (math.tan(math.radians(10.0)) * math.cos(
        math.radians(30.0))), rel=1e-12)
    assert d10[AHEAD] < d10[30] < 16.0


def test_braking_puts_the_ground_behind():
    d = revolution(accel=(-tilt_accel(10.0), 0.0))
    assert d[BEHIND] == pytest.approx(11.343, abs=1e-3) and d[AHEAD] == 0


def test_accelerating_right_rolls_right_down_and_puts_the_ground_to_the_right():
    d = revolution(accel=(0.0, -tilt_accel(10.0)))  # FLU: right is −y
    assert d[RIGHT] == pytest.approx(11.343, abs=1e-3)
    assert d[LEFT] == 0 and d[AHEAD] == 0 and d[BEHIND] == 0


@pytest.mark.parametrize(("grade", "ahead"), [(0.05, 0.0), (0.15, 2.0 / 0.15)])
def test_grade_uphill_ahead_on_a_level_drone(grade, ahead):
    d = revolution(accel=(0.0, 0.0), grad=(grade, 0.0))
    assert d[AHEAD] == pytest.approx(ahead, rel=1e-12)  # 5 %: 40 m, none; 15 %: 13.3 m
    assert d[BEHIND] == 0 and d[RIGHT] == 0


def test_tilt_and_grade_add_and_altitude_scales():
    cfg = GROUND.with_(sensor={"altitude_m": 1.0})
    d = revolution(cfg, accel=(tilt_accel(3.0), 0.0), grad=(0.05, 0.0))
    assert d[AHEAD] == pytest.approx(1.0 / (math.tan(math.radians(3.0)) + 0.05), rel=1e-12)


def test_the_nearer_of_trunk_and_ground_is_returned():
    tree = [(5.0, 0.0, 0.5)]  # bark 4.5 m ahead
    assert revolution(accel=(tilt_accel(10.0), 0.0), trees=tree)[AHEAD] == \
        pytest.approx(4.5, abs=1e-9)
    near = revolution(GROUND.with_(sensor={"altitude_m": 0.5}), accel=(tilt_accel(10.0), 0.0),
                      trees=[(8.0, 0.0, 0.5)])
    assert near[AHEAD] == pytest.approx(0.5 / math.tan(math.radians(10.0)), rel=1e-12)


def test_compiled_ground_matches_the_numpy_reference():
    rng = np.random.default_rng(3)
    cfg = GROUND.with_(sensor={"altitude_m": 1.3})
    for _ in range(20):
        ax, ay = rng.normal(0.0, 2.0, 2)
        grade, up = rng.uniform(0.0, 0.2), rng.uniform(-np.pi, np.pi)
        w = BatchWorld(cfg, 1)
        w.reset_env(0, 11)
        place_trees(w, 0, [])
        w.accel[0] = ax, ay
        w.terrain_grad[0] = grade * math.cos(up), grade * math.sin(up)
        _, exact, ux, uy, *_ = kernel.exact_revolution(0, w._params(), w._state(), 0)
        ref = ground_ranges(np.arctan2(uy, ux), 1.3, math.atan(ax / G0),
                            math.atan(-ay / G0), grade, up)
        ref[ref > cfg.sensor.range_max_m] = np.inf
        np.testing.assert_allclose(exact, ref, rtol=1e-12)
        assert np.isfinite(exact).any() or not np.isfinite(ref).any()


def test_the_tilt_follows_the_acceleration_the_step_applied():
    """Full-stick forward from rest with the px4 vehicle (no acceleration limit after its
    lag): the first step's Δv/dt tilts the plane, and the revolution sees the ground."""
    cfg = GROUND.with_(drone={"vehicle": "px4", "velocity_tau_s": 0.1, "max_acc_m_s2": 50.0})
    w = BatchWorld(cfg, 1)
    w.reset_env(0, 5)
    place_trees(w, 0, [])
    for _ in range(cfg.steps_per_scan):
        v0 = w.vel[0].copy()
        w.step(np.array([[1.0, 0.0]]))
        a = (w.vel[0] - v0) / cfg.drone.dt_s
        np.testing.assert_allclose(w.accel[0], a, rtol=1e-12, atol=1e-12)
    assert a[0] > 0
    d = w.last_rev.distance_m[0]
    expect = 2.0 / (a[0] / G0)
    assert expect < 16.0 and d[AHEAD] == pytest.approx(expect, rel=1e-9)
    assert d[BEHIND] == 0


def test_ground_returns_are_not_collisions():
    cfg = GROUND.with_(forest={"terrain_grade": 0.3})  # ground 6.7 m uphill
    w = BatchWorld(cfg, 1)
    w.reset_env(0, 9)
    place_trees(w, 0, [])
    for _ in range(100):
        w.step(np.array([[1.0, 0.0]]))
    assert (w.last_rev.distance_m[0] > 0).any()
    assert w.outcome[0] == RUNNING and w.outcome[0] != COLLISION


def test_terrain_direction_is_per_episode_from_its_seed():
    cfg = GROUND.with_(forest={"terrain_grade": 0.1, "terrain_undulation_m": 0.5,
                               "terrain_wavelength_m": 8.0})
    w = BatchWorld(cfg, 3)
    w.reset_envs([0, 1, 2], [21, 22, 21])
    g = w.terrain_grad
    np.testing.assert_allclose(np.hypot(g[:, 0], g[:, 1]), 0.1, rtol=1e-12)
    assert (g[0] == g[2]).all() and not np.allclose(g[0], g[1])
    wv = w.terrain_wave
    np.testing.assert_allclose(np.hypot(wv[:, 0], wv[:, 1]), 2 * np.pi / 8.0, rtol=1e-12)
    assert (wv[0] == wv[2]).all() and not np.allclose(wv[0], wv[1])
    assert not np.allclose(np.arctan2(g[0, 1], g[0, 0]), np.arctan2(wv[0, 1], wv[0, 0]))
    # the terrain's draw leaves every other draw of the episode as it was
    off = BatchWorld(GROUND, 1)
    off.reset_env(0, 21)
    assert w.noise_key[0] == off.noise_key[0]
    assert (w.tree_r[0] == off.tree_r[0]).all()


def wave_revolution(cfg, wave, accel=(0.0, 0.0), grad=(0.0, 0.0)):
    """Exact ranges (``inf`` = none) and beam unit vectors of a treeless world at the
    origin with the ground's sinusoid ``wave`` = (wx, wy, phase)."""
    w = BatchWorld(cfg, 1)
    w.reset_env(0, 7)
    place_trees(w, 0, [])
    w.accel[0], w.terrain_grad[0], w.terrain_wave[0] = accel, grad, wave
    _, exact, ux, uy, *_ = kernel.exact_revolution(0, w._params(), w._state(), 0)
    return exact, ux, uy


def test_undulation_by_hand_a_trough_between_crests_20_m_apart():
    """The drone 1.5 m above a trough of −cos(2πx/20) (amplitude 1 m): the LiDAR at
    z = 0.5 m meets the ground where −cos(2πx/20) = 0.5, x = 20/3 m, ahead and behind."""
    cfg = GROUND.with_(sensor={"altitude_m": 1.5}, forest={"terrain_undulation_m": 1.0})
    exact, ux, _ = wave_revolution(cfg, (2 * math.pi / 20, 0.0, -math.pi / 2))
    assert exact[AHEAD] == pytest.approx(20 / 3, abs=2e-6)
    assert exact[BEHIND] == pytest.approx(20 / 3, abs=2e-6)
    assert exact[RIGHT] == np.inf and exact[LEFT] == np.inf  # level along y
    seen = np.isfinite(exact)
    np.testing.assert_allclose(exact[seen] * np.abs(ux[seen]), 20 / 3, atol=2e-6)
    np.testing.assert_array_equal(seen, np.abs(ux) * 16.0 >= 20 / 3)


def test_undulating_ground_matches_a_dense_brute_force_search():
    """The first zero of the beam's clearance above the ground, searched on a 1 mm grid."""
    rng = np.random.default_rng(5)
    for _ in range(6):
        amp, lam = rng.uniform(0.2, 1.5), rng.uniform(5.0, 30.0)
        along, phase = rng.uniform(-np.pi, np.pi, 2)
        k = 2 * np.pi / lam
        wave = (k * math.cos(along), k * math.sin(along), phase)
        accel = tuple(rng.normal(0.0, 1.0, 2))
        grade, up = rng.uniform(0.0, 0.1), rng.uniform(-np.pi, np.pi)
        grad = (grade * math.cos(up), grade * math.sin(up))
        cfg = GROUND.with_(sensor={"altitude_m": 1.0}, forest={"terrain_undulation_m": amp})
        exact, ux, uy = wave_revolution(cfg, wave, accel, grad)
        r = np.arange(1, 16001) * 1e-3
        s = (accel[0] / G0 + grad[0]) * ux + (accel[1] / G0 + grad[1]) * uy
        wk = wave[0] * ux + wave[1] * uy
        f = 1.0 - s[:, None] * r - amp * (np.sin(phase + wk[:, None] * r) - math.sin(phase))
        below = f <= 0
        first = np.where(below.any(axis=1), r[np.argmax(below, axis=1)], np.inf)
        hit = np.isfinite(first)
        assert hit.any() and not hit.all()
        np.testing.assert_array_equal(np.isfinite(exact), hit)
        np.testing.assert_allclose(exact[hit], first[hit], atol=1.01e-3)


def _fly(cfg: WorldConfig, n: int = 4, steps: int = 60):
    w = BatchWorld(cfg, n)
    w.reset_envs(range(n), range(100, 100 + n))
    rng = np.random.default_rng(0)
    revs, rewards = [], []
    for _ in range(steps):
        _, r, _, _ = w.step(rng.uniform(-1, 1, (n, 2)))
        revs.append(w._rev_dist.copy())
        rewards.append(r)
    return np.array(revs), np.array(rewards), w.pos.copy(), w.outcome.copy()


@pytest.mark.parametrize("sensor", [None, realistic_sensor()])
def test_switched_off_or_out_of_reach_the_ground_changes_nothing(sensor):
    base = WorldConfig() if sensor is None else WorldConfig(sensor=sensor)
    off = base.with_(sensor={"ground_returns": False, "tilt_from_acceleration": False},
                     forest={"terrain_grade": 0.0})
    # the ground's code path on, the ground far below: the same bits as without it
    far = base.with_(sensor={"ground_returns": True, "tilt_from_acceleration": True,
                             "altitude_m": 1e9})
    far_wave = far.with_(forest={"terrain_grade": 0.05, "terrain_undulation_m": 0.5})
    ref = _fly(base)
    for cfg in (off, far, far_wave):
        for a, b in zip(ref, _fly(cfg)):
            assert a.tobytes() == b.tobytes()


@pytest.mark.parametrize(("key", "value", "message"), [
    ("sensor.tilt_from_acceleration", True, "set sensor.ground_returns=true"),
    ("forest.terrain_grade", 0.1, "set sensor.ground_returns=true"),
    ("forest.terrain_undulation_m", 0.3, "set sensor.ground_returns=true"),
    ("forest.terrain_grade", -0.1, "forest.terrain_grade must be a finite number ≥ 0"),
    ("forest.terrain_wavelength_m", 0.0, "forest.terrain_wavelength_m must be a finite "
                                         "number > 0"),
    ("sensor.altitude_m", 0.0, "sensor.altitude_m must be a finite number > 0"),
])
def test_bad_ground_keys_get_one_precise_error(key, value, message):
    section, name = key.split(".")
    with pytest.raises(Exception, match=message) as e:
        world_from_dict({section: {name: value}}, flag="--world")
    assert str(e.value).startswith("--world: ") and "\n" not in str(e.value)
