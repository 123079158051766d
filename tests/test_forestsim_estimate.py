"""forestsim's estimate errors (``WorldConfig.estimate``): PX4's velocity and heading estimate.

Expected values are worked out by hand: a heading error ``e`` turns the flown velocity by
``+e`` (CCW) away from the LiDAR's x axis while the LiDAR stays put and the velocity input
reports the command frame; a velocity bias adds to the input; a delay of ``D`` physics
steps shows the velocity of ``D`` steps ago; with ``flown`` the vehicle settles at the
command minus the velocity error while the input reads the command; correlated noise is
Gauss–Markov, ``exp(−Δt/τ)`` correlated. With every error off — or on and exactly zero —
the flight is bitwise the one without the section.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from testlib import place_trees as clear_forest

from forestsim.sim.config import (
    EstimateConfig,
    WorldConfig,
    estimate_from_dict,
    px4_estimate,
    realistic_sensor,
)
from forestsim.sim.world import BatchWorld

CFG = WorldConfig(observe_velocity=True)
DT = CFG.drone.dt_s
VMAX = CFG.drone.max_speed_m_s
DV = CFG.drone.max_acc_m_s2 * DT  # the speed gained per physics step at the acceleration limit
NB = 360  # beams before the velocity inputs


def world(cfg: WorldConfig, seed: int = 1, trees=()) -> BatchWorld:
    w = BatchWorld(cfg, 1)
    w.reset_env(0, seed)
    clear_forest(w, 0, trees)
    return w


def on(**est) -> WorldConfig:
    return CFG.with_(estimate=est)


# ----------------------------------------------------------------------------- heading
@pytest.mark.parametrize("vehicle", ["paper", "px4"])
def test_heading_error_turns_the_flight_ccw_and_not_the_lidar(vehicle):
    """e = +10°, command (1, 0): the drone flies at +10° from the LiDAR's x axis (every
    step, both vehicle models); its velocity input says it flies straight ahead (the
    command frame); the LiDAR, at the same pose, sees what it sees without the error."""
    drone = {"vehicle": vehicle, "velocity_tau_s": 0.2 if vehicle == "px4" else 0.0}
    trees = [(6.0, 0.0, 0.3), (3.0, 3.0, 0.2)]
    w = world(on(heading_error_std_deg=1.0).with_(drone=drone), trees=trees)
    w.heading_err_deg[0] = 10.0
    ref = world(CFG.with_(drone=drone), trees=trees)
    np.testing.assert_array_equal(w.observation()[0, :NB], ref.observation()[0, :NB])
    # a trunk dead ahead (bark at 5.7 m) lies in beam 0, not in beam 350 or 10
    assert w.obs[0, 0] == pytest.approx((5.7 - 8.0) / 8.0, abs=1e-6)
    for n in range(1, 250):
        obs, *_ = w.step(np.array([[1.0, 0.0]]))
        assert math.degrees(math.atan2(w.vel[0, 1], w.vel[0, 0])) == pytest.approx(10.0,
                                                                                  abs=1e-9)
        assert math.degrees(math.atan2(w.pos[0, 1], w.pos[0, 0])) == pytest.approx(10.0,
                                                                                  abs=1e-9)
        speed = math.hypot(*w.vel[0])
        assert obs[0, NB] == pytest.approx(speed / VMAX, abs=1e-6)
        assert obs[0, NB + 1] == pytest.approx(0.0, abs=1e-6)
        if vehicle == "paper":  # the acceleration limit, along the rotated command
            assert speed == pytest.approx(min(n * DV, VMAX), abs=1e-12)
        if n % w.sps == 0:  # a revolution: at the same pose, the error-free world's view
            ref.pos[0] = w.pos[0]
            ref.hist[0] = w.hist[0]
            ref._scan(np.array([0]))
            np.testing.assert_array_equal(obs[0, :NB], ref.observation()[0, :NB])
    assert w.outcome[0] == 0  # still flying
    assert w.vel[0, 1] == pytest.approx(VMAX * math.sin(math.radians(10.0)), abs=1e-6)


def test_heading_error_sign_a_left_command_turns_left_too():
    """e = −30°, command (0, 1) (left): flown at 90° − 30° = 60° in the LiDAR frame."""
    w = world(on(heading_error_std_deg=1.0))
    w.heading_err_deg[0] = -30.0
    for _ in range(100):
        w.step(np.array([[0.0, 1.0]]))
    assert math.degrees(math.atan2(w.vel[0, 1], w.vel[0, 0])) == pytest.approx(60.0, abs=1e-9)


def test_heading_drift_is_a_random_walk_with_the_configured_rate():
    """Random walk of e: after t seconds, e − e₀ ~ N(0, drift²·t) over worlds; e₀ untouched
    when no drift is configured."""
    drift, steps, n = 2.0, 250, 300
    cfg = on(heading_error_std_deg=3.0, heading_drift_deg_per_sqrt_s=drift)
    w = BatchWorld(cfg, n)
    w.reset_envs(np.arange(n), list(range(n)))
    e0 = w.heading_err_deg.copy()
    w.tree_r[:] = 0.0
    w.near_r[:] = 0.0
    for _ in range(steps):
        w.step(np.zeros((n, 2)))
    d = w.heading_err_deg - e0
    expect = drift * math.sqrt(steps * DT)  # 4.47°
    assert d.std() == pytest.approx(expect, rel=0.15)
    assert abs(d.mean()) < 4 * expect / math.sqrt(n)
    still = BatchWorld(on(heading_error_std_deg=3.0), 4)
    still.reset_envs(np.arange(4), list(range(4)))
    np.testing.assert_array_equal(still.heading_err_deg, e0[:4])  # same draws, no walk
    for _ in range(20):
        still.step(np.zeros((4, 2)))
    np.testing.assert_array_equal(still.heading_err_deg, e0[:4])


# ----------------------------------------------------------------------------- velocity
def test_velocity_bias_adds_to_the_velocity_input():
    """Bias (0.2, 0): every decision's velocity input is (truth + 0.2) / max_speed."""
    cfg = on(velocity_bias_std_m_s=0.5).with_(action_repeat=5)
    w = world(cfg)
    w.vel_bias[0] = (0.2, 0.0)
    for k in range(30):
        obs, *_ = w.step(np.array([[0.6, 0.5 if k < 15 else -0.5]]))
        expect = np.clip((w.vel[0] + (0.2, 0.0)) / VMAX, -1, 1)
        np.testing.assert_allclose(obs[0, NB:], expect, rtol=0, atol=1e-7)
    assert w.vel[0, 0] == pytest.approx(0.6, abs=1e-9)  # physics flies the truth
    assert obs[0, NB] == pytest.approx(0.8, abs=1e-6)


@pytest.mark.parametrize("repeat", [1, 5])
def test_velocity_delay_shows_the_velocity_of_delay_steps_ago(repeat):
    """Delay 0.06 s = 3 steps. From rest at full forward the speed after step n is n·Δv
    (acceleration limit), so the input after step n reads max(n − 3, 0)·Δv."""
    cfg = on(velocity_delay_s=0.06).with_(action_repeat=repeat)
    assert cfg.velocity_delay_steps == 3
    w = world(cfg)
    assert w.observation()[0, NB] == 0.0
    for d in range(1, 14):
        obs, *_ = w.step(np.array([[1.0, 0.0]]))
        n = d * repeat
        assert w.vel[0, 0] == pytest.approx(n * DV, abs=1e-12)
        assert obs[0, NB] == pytest.approx(max(n - 3, 0) * DV / VMAX, abs=1e-7)


def test_velocity_noise_is_white_with_the_configured_std():
    std = 0.1
    cfg = on(velocity_noise_std_m_s=std).with_(action_repeat=5, task={"max_time_s": 1e3})
    w = world(cfg)
    err = []
    for k in range(1500):
        obs, *_ = w.step(np.array([[0.3 if k < 100 else 0.0, 0.0]]))
        err.append(obs[0, NB:] * VMAX - w.vel[0])
    assert w.outcome[0] == 0  # still flying (a finished world repeats its last input)
    e = np.array(err[20:])
    assert e.std(axis=0) == pytest.approx([std, std], rel=0.08)
    assert np.abs(e.mean(axis=0)).max() < 4 * std / math.sqrt(len(e))
    lag1 = np.corrcoef(e[1:, 0], e[:-1, 0])[0, 1]
    assert abs(lag1) < 0.1
    # and the observation is stable between calls (the noise belongs to the decision)
    np.testing.assert_array_equal(w.observation(), w.observation())


def test_per_episode_errors_come_from_the_episode_seed():
    """Bias and heading error are drawn per episode, from its own seed: the same seed gives
    the same values, whatever else is switched on; over seeds they have the set std."""
    n = 500
    a = BatchWorld(on(velocity_bias_std_m_s=0.2, heading_error_std_deg=4.0), n)
    a.reset_envs(np.arange(n), list(range(n)))
    assert a.vel_bias.std(axis=0) == pytest.approx([0.2, 0.2], rel=0.12)
    assert a.heading_err_deg.std() == pytest.approx(4.0, rel=0.12)
    assert len(np.unique(a.vel_bias[:, 0])) == n
    b = BatchWorld(on(velocity_bias_std_m_s=0.1, velocity_noise_std_m_s=0.3).with_(
        sensor=vars(realistic_sensor())), 3)
    b.reset_envs(np.arange(3), [2, 0, 1])
    np.testing.assert_array_equal(b.vel_bias, a.vel_bias[[2, 0, 1]] / 2)
    np.testing.assert_array_equal(b.heading_err_deg, 0.0)
    # the first observation already carries the bias
    np.testing.assert_allclose(b.observation()[:, NB:], np.clip(b.vel_meas / VMAX, -1, 1))


ALL_ON = dict(velocity_bias_std_m_s=0.2, velocity_noise_std_m_s=0.12, velocity_delay_s=0.04,
              heading_error_std_deg=8.0, heading_drift_deg_per_sqrt_s=1.0)


@pytest.mark.parametrize("vehicle", ["paper", "px4"])
@pytest.mark.parametrize("flown", [False, True])
def test_a_worlds_flight_does_not_depend_on_its_batch(vehicle, flown):
    """Every error on, realistic sensor, delays: episode seed 3 flies the same alone or as
    the third of five worlds (same actions) — and on numba's threads; also with the error
    flown and its noise Gauss–Markov."""
    est = {**ALL_ON, "flown": True, "velocity_error_tau_s": 1.0} if flown else ALL_ON
    cfg = CFG.with_(sensor=vars(realistic_sensor()), estimate=est, action_repeat=5,
                    drone={"vehicle": vehicle, "velocity_tau_s": 0.3,
                           "max_action_delay_steps": 4})
    w1 = BatchWorld(cfg, 1)
    w5 = BatchWorld(cfg, 5)
    w5t = BatchWorld(cfg, 5, threads=True)
    w1.reset_env(0, 3)
    for w in (w5, w5t):
        w.reset_envs(np.arange(5), [10, 11, 3, 12, 13])
    rng = np.random.default_rng(2)
    for _ in range(60):
        a = rng.uniform(-1, 1, (5, 2)) + np.array([0.8, 0.0])
        o1, r1, *_ = w1.step(a[2:3])
        o5, r5, *_ = w5.step(a)
        o5t, r5t, *_ = w5t.step(a)
        np.testing.assert_array_equal(o1[0], o5[2])
        np.testing.assert_array_equal(w1.pos[0], w5.pos[2])
        assert r1[0] == r5[2]
        np.testing.assert_array_equal(o5, o5t)
        np.testing.assert_array_equal(r5, r5t)
        np.testing.assert_array_equal(w5.pos, w5t.pos)
    assert w1.heading_err_deg[0] == w5.heading_err_deg[2] != 0.0
    assert not np.allclose(o1[0, NB:] * VMAX, w1.vel[0])  # the input really is an estimate
    np.testing.assert_array_equal(w1.vel_err[0], w5.vel_err[2])
    assert (w1.vel_err[0] != 0.0).all() == flown


# ----------------------------------------------------------------------------- flown error
PX4_LAG = {"vehicle": "px4", "velocity_tau_s": 0.4}


@pytest.mark.parametrize("flown", [False, True])
def test_a_flown_bias_moves_the_truth_and_the_input_reads_the_command(flown):
    """px4 model, lag 0.4 s, bias (0.2, 0), command 0.5 m/s forward. Flown: PX4 drives its
    estimate (truth + 0.2) to 0.5, so the truth settles at 0.3 and the input at 0.5 / 1;
    not flown: the truth 0.5, the input 0.7. First step: the limiter lets the setpoint grow
    by Δv, the lag moves the truth α = 1 − exp(−Δt/τ) of the way to its target."""
    w = world(on(velocity_bias_std_m_s=0.5, flown=flown).with_(drone=PX4_LAG))
    w.vel_bias[0] = (0.2, 0.0)
    alpha = 1.0 - math.exp(-DT / 0.4)
    w.step(np.array([[0.5, 0.0]]))
    assert w.vel[0, 0] == pytest.approx(alpha * (DV - (0.2 if flown else 0.0)), abs=1e-12)
    for _ in range(600):  # 12 s = 30 lags
        obs, *_ = w.step(np.array([[0.5, 0.0]]))
    truth = 0.3 if flown else 0.5
    assert w.vel[0, 0] == pytest.approx(truth, abs=1e-9)
    assert w.vel[0, 1] == pytest.approx(0.0, abs=1e-12)
    assert obs[0, NB] == pytest.approx((truth + 0.2) / VMAX, abs=1e-6)
    assert obs[0, NB + 1] == pytest.approx(0.0, abs=1e-7)


def test_a_flown_error_lives_in_the_command_frame():
    """Heading error +30°, bias (0.2, 0) flown, paper model, command (0.5, 0): the command
    frame's truth is 0.5 − 0.2 = 0.3 ahead, so in the LiDAR's frame the drone flies
    0.3·(cos 30°, sin 30°); the input (command frame) reads (0.5, 0)."""
    w = world(on(velocity_bias_std_m_s=0.5, heading_error_std_deg=1.0, flown=True))
    w.vel_bias[0] = (0.2, 0.0)
    w.heading_err_deg[0] = 30.0
    for _ in range(200):
        obs, *_ = w.step(np.array([[0.5, 0.0]]))
    c, sn = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))
    np.testing.assert_allclose(w.vel[0], (0.3 * c, 0.3 * sn), rtol=0, atol=1e-12)
    np.testing.assert_allclose(obs[0, NB:], (0.5, 0.0), rtol=0, atol=1e-6)


def test_the_lateral_noise_is_the_scale_times_the_forward():
    """``velocity_noise_lateral_scale`` 3: the Gauss–Markov noise's std along the command
    frame's y is 3× that along x, at the start (stationary law) and 150 steps later."""
    n = 400
    w = BatchWorld(on(velocity_noise_std_m_s=0.05, velocity_noise_lateral_scale=3.0,
                      velocity_error_tau_s=0.5, flown=True), n)
    w.reset_envs(np.arange(n), list(range(n)))
    g = [w.vel_err.copy()]
    for _ in range(150):
        w.step(np.zeros((n, 2)))
    g.append(w.vel_err.copy())
    for e in g:
        assert e[:, 0].std() == pytest.approx(0.05, rel=0.15)
        assert e[:, 1].std() == pytest.approx(0.15, rel=0.15)


def test_correlated_noise_is_gauss_markov_with_the_set_std_and_time():
    """τ = 0.5 s, std 0.1: over 400 worlds (2 axes each) the noise has std 0.1 at the
    start (stationary law) and 3 s later, mean 0, correlation exp(−Δt/τ) one step
    (0.9608) and 25 steps (e⁻¹ = 0.368) apart; the input is the truth plus it (no bias, no
    delay); flown, with command 0, the paper model accelerates toward its negative."""
    std, tau, n = 0.1, 0.5, 400
    w = BatchWorld(on(velocity_noise_std_m_s=std, velocity_error_tau_s=tau, flown=True), n)
    w.reset_envs(np.arange(n), list(range(n)))
    w.tree_r[:] = 0.0
    w.near_r[:] = 0.0
    g = [w.vel_err.copy()]
    for k in range(175):
        obs, *_ = w.step(np.zeros((n, 2)))
        if k == 0:  # target −g₀, the acceleration limit Δv per step on the norm
            norm = np.linalg.norm(g[0], axis=1, keepdims=True)
            np.testing.assert_allclose(w.vel, -g[0] * np.minimum(1.0, DV / norm), rtol=0,
                                       atol=1e-12)
        g.append(w.vel_err.copy())
        np.testing.assert_allclose(obs[:, NB:], (w.vel + w.vel_err) / VMAX, rtol=0, atol=1e-7)
    g = np.array(g)  # (steps + 1, n, 2)
    se = 1.0 / math.sqrt(2 * n)
    for t in (0, 150):
        assert g[t].std() == pytest.approx(std, rel=4 * se / math.sqrt(2))
        assert abs(g[t].mean()) < 4 * std * se
    for lag in (1, 25):
        rho = np.corrcoef(g[150].ravel(), g[150 + lag].ravel())[0, 1]
        expect = math.exp(-lag * DT / tau)
        assert rho == pytest.approx(expect, abs=4 * (1 - expect**2) * se + 1e-3)


def test_white_noise_is_not_flown():
    """τ = 0: the noise stays the input's own; a flown error then is the bias alone."""
    w = world(on(velocity_noise_std_m_s=0.2, flown=True))
    for _ in range(100):
        obs, *_ = w.step(np.array([[0.5, 0.0]]))
    np.testing.assert_array_equal(w.vel_err[0], 0.0)
    assert w.vel[0, 0] == pytest.approx(0.5 - w.vel_bias[0, 0], abs=1e-12)
    assert w.vel_bias[0, 0] == 0.0
    assert abs(obs[0, NB] - 0.5) > 1e-4  # the input is noisy


# Digests of a flight with every error on, not flown, white noise (the realistic sensor,
# action repeat 5, 120 decisions of 4 worlds): recorded with the code before ``flown`` and
# correlated noise existed — with them off the flight is bit for bit the one before.
FLIGHT_SHA256 = {"paper": "0967ffac881a76b9", "px4": "16a3c76801002300"}


@pytest.mark.parametrize("drone", [{}, {"vehicle": "px4", "velocity_tau_s": 0.3,
                                        "max_action_delay_steps": 4}])
def test_not_flown_white_noise_flies_bitwise_as_before(drone):
    cfg = CFG.with_(sensor=vars(realistic_sensor()), estimate=ALL_ON, action_repeat=5,
                    drone=drone)
    assert not cfg.estimate.flown and cfg.estimate.velocity_error_tau_s == 0.0
    h = hashlib.sha256()
    for rec in _flight(cfg, steps=120):
        for a in rec:
            h.update(np.ascontiguousarray(a).tobytes())
    assert h.hexdigest()[:16] == FLIGHT_SHA256[drone.get("vehicle", "paper")]


# ----------------------------------------------------------------------------- defaults
def _flight(cfg: WorldConfig, zero: bool = False, steps: int = 150):
    w = BatchWorld(cfg, 4)
    w.reset_envs(np.arange(4), [21, 22, 23, 24])
    if zero:  # the errors on, every drawn value exactly zero
        w.vel_bias[:] = 0.0
        w.heading_err_deg[:] = 0.0
        w.vel_meas[:] = 0.0
    rng = np.random.default_rng(5)
    out = []
    for _ in range(steps):
        obs, rew, *_ = w.step(rng.uniform(-1, 1, (4, 2)) + np.array([0.7, 0.0]))
        out.append((obs.copy(), rew.copy(), w.pos.copy(), w.vel.copy(), w.outcome.copy()))
    return out


@pytest.mark.parametrize("drone", [{}, {"vehicle": "px4", "velocity_tau_s": 0.3,
                                        "max_action_delay_steps": 4}])
@pytest.mark.parametrize("flown", [False, True])
def test_zero_errors_fly_bitwise_the_world_without_the_section(drone, flown):
    """The section absent (as in every world written before it existed) and the errors on
    but exactly zero give the same flight, bit for bit: rotation by 0, bias 0, delay 0 —
    flown or not."""
    d = CFG.with_(sensor=vars(realistic_sensor()), action_repeat=5, drone=drone).to_dict()
    del d["estimate"]
    absent = WorldConfig.from_dict(d)
    assert absent == WorldConfig.from_dict({**d, "estimate": {}})
    assert not absent.estimate.enabled
    zeroed = absent.with_(estimate={"heading_error_std_deg": 5.0, "velocity_bias_std_m_s": 0.3,
                                    "flown": flown})
    assert zeroed.estimate.enabled
    a = _flight(absent)
    b = _flight(zeroed, zero=True)
    for x, y in zip(a, b):
        for u, v in zip(x, y):
            np.testing.assert_array_equal(u, v)
    # not a vacuous comparison: with the drawn (non-zero) values the flight differs
    c = _flight(zeroed)
    assert not np.array_equal(a[-1][2], c[-1][2])


def test_default_estimate_is_off_and_the_input_is_the_truth():
    assert not WorldConfig().estimate.enabled
    w = BatchWorld(CFG, 2)
    assert w._estimate_state() is None  # the compiled step runs without them
    w.reset_envs(np.arange(2), [1, 2])
    for _ in range(10):
        obs, *_ = w.step(np.array([[1.0, 0.3], [0.5, -1.0]]))
        np.testing.assert_array_equal(
            obs[:, NB:], np.clip(w.vel / VMAX, -1, 1).astype(np.float32))


# ----------------------------------------------------------------------------- config
def test_estimate_round_trips_and_presets():
    cfg = WorldConfig().with_(estimate=px4_estimate(matched=False))
    assert WorldConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.with_(estimate={"velocity_delay_s": 0.0}).estimate.velocity_bias_std_m_s == 0.2
    m, s = px4_estimate(), px4_estimate(matched=False)
    assert m.enabled and s.enabled
    for f in ("velocity_bias_std_m_s", "velocity_noise_std_m_s", "heading_error_std_deg"):
        assert getattr(s, f) > getattr(m, f)  # stock EKF2 is the worse estimate
    assert m.flown and s.flown  # PX4 flies its estimate
    # matched: fitted per axis (worse across than along, correlated over about a second);
    # stock: isotropic, its correlation time assumed
    assert m.velocity_noise_lateral_scale > 2 and 0.5 < m.velocity_error_tau_s < 2.0
    assert s.velocity_noise_lateral_scale == 1.0 and s.velocity_error_tau_s == 2.0
    assert not EstimateConfig(flown=True, velocity_error_tau_s=1.0).enabled  # no error alone
    got = estimate_from_dict({"preset": "px4_stock", "velocity_delay_s": 0.1})
    assert got == EstimateConfig(**{**vars(s), "velocity_delay_s": 0.1})
    assert estimate_from_dict(None) == EstimateConfig()


@pytest.mark.parametrize(("section", "message"), [
    ({"estimate": {"velocity_bias": 0.1}}, "unknown world key estimate.velocity_bias"),
    ({"estimate": {"preset": "px4"}}, "unknown estimate.preset 'px4'"),
    ({"estimate": {"velocity_noise_std_m_s": -0.1}}, "velocity_noise_std_m_s must be"),
    ({"estimate": {"velocity_delay_s": 0.03}}, "not a whole number of physics steps"),
    ({"estimate": {"flown": 1}}, "estimate.flown must be true or false, not 1"),
    ({"estimate": {"velocity_error_tau_s": True}}, "velocity_error_tau_s must be a finite"),
    ({"sensor": {"noise": 0.1}}, "unknown world key sensor.noise"),
])
def test_bad_estimate_values_are_refused_by_name(section, message):
    with pytest.raises(ValueError, match=message):
        WorldConfig.from_dict(section)


def test_the_cli_world_overrides_reach_the_section(capsys):
    """``forestsim evaluate POLICY --world estimate.preset=px4_stock`` (the override path
    of forestsim.cli), and a bad key there is one error line, exit status 2."""
    from forestsim.cli import main
    from forestsim.runs import world_for

    policy = str(Path(__file__).resolve().parents[1] / "policies" / "forest_v2.onnx")
    base = world_for(policy, [], False)
    got = world_for(policy, ["estimate.preset=px4_stock", "estimate.velocity_delay_s=0.1"],
                     False)
    assert got == base.with_(estimate={**vars(px4_estimate(matched=False)),
                                       "velocity_delay_s": 0.1})
    # a policy whose metadata spells the section out (all zeros) gets the preset too
    v4 = str(Path(__file__).resolve().parents[1] / "policies" / "forest_v4.onnx")
    assert world_for(v4, [], False).estimate == EstimateConfig()
    got = world_for(v4, ["estimate.preset=px4_matched", "estimate.velocity_delay_s=0.1"], False)
    assert got.estimate == replace(px4_estimate(matched=True), velocity_delay_s=0.1)
    assert main(["evaluate", policy, "--world", "estimate.bias=0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown world key estimate.bias" in err[0]
