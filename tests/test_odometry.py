"""flightd.odometry: point-to-line ICP between two revolutions, and the velocity trim."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightd.odometry import OdometryConfig, VelocityTrim, register, scan_points

TREES = np.array([[3.0, 1.0, 0.3], [2.0, -2.5, 0.2], [-3.0, 0.5, 0.4], [5.0, -1.0, 0.25],
                  [-1.0, 3.0, 0.35], [0.5, -4.0, 0.3], [6.0, 3.5, 0.5], [-4.5, -3.0, 0.3]])


def cast(x, y, yaw: float, trees: np.ndarray = TREES, n: int = 360,
         noise: float = 0.0, rng: np.random.Generator | None = None):
    """A revolution (CW angles, metres, 0 = no return) from pose (x, y, yaw) among circles;
    ``x``, ``y`` may be arrays, one origin per sample (a LiDAR moving while it turns)."""
    cw = np.arange(n) * (360.0 / n)
    th = yaw - np.radians(cw)  # RPLIDAR angles are clockwise from its 0° (= forward here)
    ux, uy = np.cos(th), np.sin(th)
    best = np.full(n, np.inf)
    for cx, cy, r in trees:
        wx, wy = cx - np.asarray(x), cy - np.asarray(y)
        b = wx * ux + wy * uy
        disc = b * b - (wx * wx + wy * wy - r * r)
        t = b - np.sqrt(np.maximum(disc, 0.0))
        best = np.where((disc >= 0) & (t > 0) & (t < best), t, best)
    if noise:
        best = best + rng.normal(0.0, noise, n)
    return cw, np.where(np.isfinite(best), best, 0.0)


def test_points_are_body_flu_in_scan_order() -> None:
    cfg = OdometryConfig()
    # a return at 90° clockwise is on the right: body y < 0
    p = scan_points(np.array([90.0, 0.0, 200.0]), np.array([2.0, 1.0, 30.0]), cfg)
    assert p.shape == (2, 2)  # the 30 m return is beyond max_range_m
    np.testing.assert_allclose(p, [[1.0, 0.0], [0.0, -2.0]], atol=1e-12)


@pytest.mark.parametrize("dx,dy,dyaw_deg", [(0.1, 0.0, 0.0), (0.08, -0.05, 0.0),
                                            (-0.03, 0.12, 1.5), (0.0, 0.0, 0.0)])
def test_register_recovers_the_motion(dx: float, dy: float, dyaw_deg: float) -> None:
    cfg = OdometryConfig()
    prev = scan_points(*cast(0.0, 0.0, 0.0), cfg)
    cur = scan_points(*cast(dx, dy, math.radians(dyaw_deg)), cfg)
    # started from a guess 3 cm off, as from a drifting estimate
    reg = register(prev, cur, (dx + 0.03, dy - 0.03), cfg)
    assert reg.ok
    assert abs(reg.x - dx) < 0.004 and abs(reg.y - dy) < 0.004
    assert abs(math.degrees(reg.yaw_rad) - dyaw_deg) < 0.1


def test_register_refuses_a_scene_that_fixes_no_position() -> None:
    cfg = OdometryConfig()
    one = np.array([[2.0, 0.0, 0.3]])  # one thin trunk: too few points
    reg = register(scan_points(*cast(0, 0, 0, one), cfg),
                   scan_points(*cast(0.1, 0, 0, one), cfg), (0.1, 0.0), cfg)
    assert not reg.ok
    empty = np.zeros((0, 2))
    assert not register(empty, empty, (0.0, 0.0), cfg).ok


def _fly(bias, seconds, rng, trim=None, scene=TREES, noise=0.01, v=(1.0, 0.2), t0=0.0):
    """Fly straight at ``v`` for ``seconds``, revolutions at 10 Hz; the autopilot reports
    ``v + bias``. Returns the trim after each revolution."""
    cfg = OdometryConfig()
    trim = trim or VelocityTrim(cfg)
    out = []
    for k in range(round(seconds * 10)):
        t = t0 + 0.1 * k
        x, y = v[0] * t - 1.0, v[1] * t - 0.3
        pts = scan_points(*cast(x, y, 0.0, scene, noise=noise, rng=rng), cfg)
        out.append(trim.update(pts, t, (v[0] + bias[0], v[1] + bias[1])))
    return trim, np.array(out)


def test_trim_converges_to_the_estimate_error() -> None:
    rng = np.random.default_rng(3)
    trim, out = _fly((0.05, -0.15), 2.0, rng)
    np.testing.assert_allclose(out[-1], (0.05, -0.15), atol=0.02)
    assert trim.lidar_velocity is not None
    np.testing.assert_allclose(trim.lidar_velocity, (1.0, 0.2), atol=0.05)


def test_trim_without_estimate_error_stays_small() -> None:
    rng = np.random.default_rng(4)
    _, out = _fly((0.0, 0.0), 2.0, rng)
    assert np.abs(out).max() < 0.02


def test_trim_is_bounded_and_ignores_an_outlier() -> None:
    rng = np.random.default_rng(5)
    _, out = _fly((0.9, 0.0), 3.0, rng)  # an error beyond the outlier gate: never believed
    assert np.abs(out).max() == 0.0
    cfg = OdometryConfig(outlier_m_s=2.0, max_trim_m_s=0.25)
    _, out = _fly((0.9, 0.0), 3.0, rng, trim=VelocityTrim(cfg))
    assert math.hypot(*out[-1]) == pytest.approx(0.25)


def test_trim_holds_then_fades_without_measurements() -> None:
    rng = np.random.default_rng(6)
    trim, out = _fly((0.0, -0.2), 2.0, rng)
    held = tuple(out[-1])
    nothing = np.zeros((0, 2))
    assert trim.update(nothing, 2.5, (1.0, 0.0)) == held  # within hold_s
    assert trim.update(nothing, 2.85, (1.0, 0.0)) == held  # the last measurement: 1.9 s
    faded = trim.update(nothing, 1.9 + 1.0 + 0.5, (1.0, 0.0))  # halfway through fade_s
    np.testing.assert_allclose(faded, np.array(held) * 0.5, atol=1e-9)
    assert trim.update(nothing, 4.0, (1.0, 0.0)) == (0.0, 0.0)
    # and the first revolution after the gap measures nothing (no recent previous one)
    assert trim.lidar_velocity is None


@pytest.mark.parametrize("field,value", [("max_range_m", 0.1), ("iterations", 0),
                                         ("gate_m", (0.1, 0.3)), ("huber_m", 0.0),
                                         ("min_pairs", 2), ("max_trim_m_s", -1.0)])
def test_config_refuses_nonsense(field: str, value) -> None:
    with pytest.raises(ValueError, match=field):
        OdometryConfig(**{field: value})


@pytest.mark.parametrize("enabled", [True, False])
def test_the_daemon_trims_the_command_and_the_policys_velocity(enabled: bool) -> None:
    """The pipeline, the shipped policy, a drone flying north at (1.0, 0.2) m/s body FLU
    while the autopilot reports (1.05, 0.05): the estimate is 0.15 m/s off across."""
    from flightd.app import Pipeline
    from flightd.config import SHIPPED_POLICY, defaults, with_overrides
    from flightd.policy import Policy
    from flightd.replay import Revolution
    from flightd.safety import PolicyOutput
    from flightd.vehicle_state import at_origin

    cfg = with_overrides(defaults(), odometry={"enabled": enabled})
    p = Pipeline(cfg, Policy(SHIPPED_POLICY, cfg.perception_config()))
    sent = []
    handle = p.supervisor.handle
    p.supervisor.handle = lambda ev: (sent.append(ev) if isinstance(ev, PolicyOutput)
                                      else None) or handle(ev)
    rng = np.random.default_rng(7)
    for k in range(20):
        t = 0.1 * k
        # FLU left 0.05 reported = NED east −0.05 at heading north
        p.on_vehicle(at_origin(t, vn=1.05, ve=-0.05, in_air=True))
        cw, d = cast(1.0 * t - 1.0, 0.2 * t - 0.3, 0.0, noise=0.01, rng=rng)
        p.on_revolution(Revolution(t, cw, d), t)
    assert len(sent) == 20
    if enabled:
        np.testing.assert_allclose(p.trim, (0.05, -0.15), atol=0.02)
        np.testing.assert_allclose(p.body_velocity, (1.0, 0.2), atol=0.02)
        last = sent[-1]
        assert (last.forward, last.left) == pytest.approx(
            (p.action[0] + p.trim[0], p.action[1] + p.trim[1]))
    else:
        assert p.trim == (0.0, 0.0)
        assert p.body_velocity == pytest.approx((1.05, 0.05))
        assert (sent[-1].forward, sent[-1].left) == pytest.approx(p.action)


def test_the_simulator_flies_the_trim_as_the_daemon_does() -> None:
    """forestsim's ``lidar_trim``: a flight controller whose velocity estimate is off by a
    per-flight bias (flown, as PX4 flies it) drifts by that bias; with the trim the drone
    flies what was asked and the policy is given the true velocity."""
    from forestsim.sim.config import WorldConfig
    from forestsim.sim.world import RUNNING, BatchWorld

    base = WorldConfig(action_repeat=5, observe_velocity=True).with_(
        estimate={"velocity_bias_std_m_s": 0.15, "flown": True})
    with pytest.raises(ValueError, match="observe_velocity"):
        WorldConfig(lidar_trim=True)
    out = {}
    for trim in (False, True):
        w = BatchWorld(base.with_(lidar_trim=trim), 6)
        w.reset_envs(range(6), range(6))
        for _ in range(30):  # 3 s at 0.8 m/s forward
            w.step(np.tile([0.8, 0.0], (6, 1)))
        live = w.outcome == RUNNING
        assert live.sum() >= 3
        out[trim] = (w.vel[live], w.vel_bias[live], w.trim[live], w.observation()[live, -2:])
    vel, bias, trim, obs_v = out[True]
    np.testing.assert_allclose(trim, bias, atol=0.03)
    np.testing.assert_allclose(vel, np.tile([0.8, 0.0], (len(vel), 1)), atol=0.04)
    np.testing.assert_allclose(obs_v, vel, atol=0.04)  # max_speed 1 m/s: the input is m/s
    vel, bias, _, _ = out[False]
    np.testing.assert_allclose(vel, np.array([0.8, 0.0]) - bias, atol=0.04)
    assert np.abs(bias).max() > 0.08  # the check above is not vacuous


def test_the_flight_log_keeps_each_decisions_trim(tmp_path) -> None:
    from flightd import flightlog
    from flightd.blackbox import BlackBox

    bb = BlackBox(None, 16.0)
    seen = []
    bb.rec = type("Rec", (), {"record": lambda self, topic, t, data: seen.append((topic, data))})()
    bb.on = True
    bb.policy(1.0, np.zeros(360, np.float32), (1.0, 0.2), (0.5, 0.1), (0.5, 0.1), (0.05, -0.15))
    bb.policy(1.1, np.zeros(360, np.float32), (1.0, 0.2), (0.5, 0.1), (0.5, 0.1))
    obs = [d for topic, d in seen if topic == "/policy/observation"]
    assert [o["trim"] for o in obs] == [[0.05, -0.15], None]
    schema = flightlog.TOPICS["/policy/observation"][1]
    assert "trim" in schema["properties"]


def test_unknown_velocities_and_bad_samples_measure_nothing() -> None:
    cfg = OdometryConfig()
    cw, d = cast(0.0, 0.0, 0.0)
    cw[::7] = np.nan  # a sample whose angle is lost
    pts = scan_points(cw, d, cfg)
    assert np.isfinite(pts).all() and len(pts) > 40
    trim = VelocityTrim(cfg)
    # the vehicle's velocity is not known yet (NaN until PX4 reports it) at the first
    # revolution, whose moment the second one's LiDAR velocity is compared at
    trim.update(pts, 0.0, (math.nan, 0.0))
    cw2, d2 = cast(0.1, 0.0, 0.0)
    assert trim.update(scan_points(cw2, d2, cfg), 0.1, (1.0, 0.0)) == (0.0, 0.0)
    assert trim.lidar_velocity is None
    cw3, d3 = cast(0.2, 0.0, 0.0)
    trim.update(scan_points(cw3, d3, cfg), 0.2, (1.0, 0.0))
    assert trim.lidar_velocity == pytest.approx((1.0, 0.0), abs=0.01)


def test_an_accelerating_drone_with_an_exact_estimate_needs_no_trim() -> None:
    """The LiDAR's velocity is the mean over one turn between the two revolutions; compared
    with the velocity reported at the revolution's end, an acceleration of 1 m/s² would read
    as a 0.1 m/s estimate error."""
    cfg = OdometryConfig()
    trim = VelocityTrim(cfg)
    rng = np.random.default_rng(8)
    a = 1.0  # m/s² forward, from rest
    out = []
    for k in range(16):
        t = 0.1 * k
        ts = t - 0.1 + np.arange(1, 361) * (0.1 / 360)  # each sample at its own time
        x = 0.5 * a * np.maximum(ts, 0.0) ** 2 - 1.0
        pts = scan_points(*cast(x, np.full(360, -0.3), 0.0, noise=0.005, rng=rng), cfg)
        out.append(trim.update(pts, t, (a * t, 0.0)))  # reported = the truth at t
    assert trim.lidar_velocity is not None
    assert np.abs(np.array(out)).max() < 0.03
