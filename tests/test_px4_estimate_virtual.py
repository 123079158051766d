"""The virtual PX4's estimate errors (forestsim.sitl.px4.estimate): it reports its estimate,
turns body setpoints with its estimated heading and flies its estimated velocity to the
setpoint, as PX4 does; without an estimate it knows the truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from forestsim.sim.config import EstimateConfig, px4_estimate
from forestsim.sitl.px4 import Px4Model
from forestsim.sitl.px4.estimate import FlownEstimate
from forestsim.sitl.world import SitlOptions

VEL_ONLY = 0b0000_0101_1100_0111


def _sp(vx: float):
    return mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_BODY_NED, VEL_ONLY, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, 0)


def _fly_forward(m: Px4Model, speed: float, seconds: float) -> list[tuple[float, ...]]:
    """Take off, engage OFFBOARD, stream ``speed`` forward; (truth vn, ve, estimate vn, ve)
    at 50 Hz over the last half of the stream."""
    assert m.pilot("arm") == "armed" and m.pilot("takeoff") == "takeoff"
    t = 0.0
    while t < 20.0 and m.mode != "HOLD":
        t += 0.02
        m.step(t)
    for _ in range(100):
        t += 0.02
        m.handle(_sp(0.0), t)
        m.step(t)
    assert m.pilot("offboard") == "OFFBOARD"
    out = []
    n = round(seconds / 0.02)
    for k in range(n):
        t += 0.02
        m.handle(_sp(speed), t)
        m.step(t)
        if k > n // 2:
            lp = m._make("LOCAL_POSITION_NED")  # what flightd receives
            assert (lp.vx, lp.vy) == pytest.approx((m.est_vn, m.est_ve), abs=1e-6)
            out.append((m.vn, m.ve, m.est_vn, m.est_ve))
    return out


def test_without_an_estimate_the_virtual_px4_knows_the_truth():
    m = Px4Model(now=0.0)
    rows = _fly_forward(m, 1.0, 6.0)
    assert m.estimate is None and m.est_yaw == m.yaw
    assert all(r[0] == r[2] and r[1] == r[3] for r in rows)
    assert rows[-1][0] == pytest.approx(1.0, abs=0.01)


def test_a_bias_is_flown_and_not_seen():
    """A constant velocity error b: PX4 drives its estimate (truth + b) to the setpoint, so
    the truth settles at setpoint − b while the telemetry reports the setpoint."""
    est = EstimateConfig(velocity_bias_std_m_s=0.2, flown=True)
    m = Px4Model(now=0.0, estimate=est, estimate_seed=5)
    bf, bl = m.estimate.bias
    assert abs(bf) > 0.01 and abs(bl) > 0.01  # this seed draws both
    rows = _fly_forward(m, 1.0, 8.0)
    vn, ve, evn, eve = rows[-1]
    # facing north: forward = north, left = west (−east)
    assert evn == pytest.approx(1.0, abs=0.02) and eve == pytest.approx(0.0, abs=0.02)
    assert vn == pytest.approx(1.0 - bf, abs=0.02) and ve == pytest.approx(bl, abs=0.02)
    # not flown: the vehicle flies the setpoint, only the telemetry is off
    m2 = Px4Model(now=0.0, estimate=EstimateConfig(velocity_bias_std_m_s=0.2), estimate_seed=5)
    vn, ve, evn, eve = _fly_forward(m2, 1.0, 8.0)[-1]
    assert vn == pytest.approx(1.0, abs=0.02) and evn == pytest.approx(1.0 + bf, abs=0.02)


def test_body_setpoints_are_turned_with_the_estimated_heading():
    est = EstimateConfig(heading_error_std_deg=10.0)
    m = Px4Model(now=0.0, estimate=est, estimate_seed=1)
    e = m.estimate.heading_err  # estimated − true, counter-clockwise
    assert abs(math.degrees(e)) > 1.0
    assert m.est_yaw == pytest.approx(-e)  # true heading north (0)
    vn, ve, evn, eve = _fly_forward(m, 1.0, 8.0)[-1]
    # forward along the estimated heading (clockwise −e from north), in truth and estimate
    assert vn == pytest.approx(math.cos(-e), abs=0.02)
    assert ve == pytest.approx(math.sin(-e), abs=0.02)
    assert (evn, eve) == pytest.approx((vn, ve))
    assert m._make("ATTITUDE").yaw == pytest.approx(-e, abs=1e-6)  # what flightd receives


def test_the_gauss_markov_error_has_the_set_std_per_axis():
    cfg = EstimateConfig(velocity_noise_std_m_s=0.05, velocity_noise_lateral_scale=3.0,
                         velocity_error_tau_s=0.5, flown=True)
    errs = []
    for seed in range(40):
        f = FlownEstimate(cfg, seed)
        for _ in range(100):
            f.step(0.02)
        errs.append(f.noise)
    e = np.array(errs)
    assert e[:, 0].std() == pytest.approx(0.05, rel=0.3)
    assert e[:, 1].std() == pytest.approx(0.15, rel=0.3)
    # and its correlation time: one τ apart the correlation is about e⁻¹
    f = FlownEstimate(cfg, 99)
    xs = []
    for _ in range(20000):
        f.step(0.02)
        xs.append(f.noise[1])
    x = np.array(xs) - np.mean(xs)
    lag = 25
    assert float(np.mean(x[:-lag] * x[lag:]) / np.var(x)) == pytest.approx(math.exp(-1), abs=0.1)


def test_the_options_refuse_an_estimate_for_the_real_px4():
    SitlOptions(estimate=px4_estimate(matched=True), response="sih")  # the virtual one: fine
    with pytest.raises(ValueError, match="virtual PX4's"):
        SitlOptions(px4="real", estimate=px4_estimate(matched=True))
    with pytest.raises(ValueError, match="response must be"):
        SitlOptions(response="fast")
