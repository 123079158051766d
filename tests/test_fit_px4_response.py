"""The response fit (forestsim.sitl.response_fit, tools/fit_px4_response.py) and the virtual
PX4's fitted response.

The fit must recover a known delay, lag and acceleration limit (and the two-lag shape) from
synthetic traces made the way the tool flies them — flightd's limiter at 10 Hz with send
jitter, a 50 Hz response sampled with noise — by an integrator written here, independent of
the tool's model. The virtual PX4 with :data:`PX4_SIH_RESPONSE` must then respond with the
fitted delay and lag: in the model with a fake clock, and flown in-process through flightd's
vehicle adapter (MAVSDK) and the tool's own flight loop.
"""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from testlib import free_udp_port, wait_state

from flightd.control import limit_acceleration
from forestsim.sitl import response_fit as F
from forestsim.sitl.px4 import PX4_SIH_RESPONSE, PX4_SIH_STOCK_RESPONSE, Px4Model, VirtualPX4
from forestsim.sitl.response_flight import fly

_TOOL = Path(__file__).resolve().parents[1] / "tools" / "fit_px4_response.py"



def commands(experiments, rng, max_acc=0.6, rate=10.0):
    """The tool's command sequence, back to back, with ±3 ms send jitter."""
    t_all, u_all, t0 = [], [], 0.0
    cmd = 0.0
    for e in experiments:
        n = math.ceil(e.duration_s() * rate)
        ts = t0 + np.arange(n) / rate + rng.uniform(-0.003, 0.003, n)
        for k, t in enumerate(ts):
            d = e.desired(k / rate)
            cmd = d if e.shape == "raw" else limit_acceleration((d, 0.0), (cmd, 0.0), 1 / rate,
                                                                max_acc)[0]
            t_all.append(t)
            u_all.append(cmd)
        t0 += n / rate
    return np.asarray(t_all), np.asarray(u_all), t0


def respond(t_cmd, u_cmd, t_end, *, delay, tau, max_acc=None, slow_tau=None, slow_frac=0.0,
            dt=1e-3):
    """Ground truth for the tests: the response integrated at 1 kHz (not the tool's code)."""
    t = np.arange(0.0, t_end, dt)
    i = np.searchsorted(t_cmd, t - delay, side="right") - 1
    u = np.where(i >= 0, u_cmd[np.clip(i, 0, None)], 0.0)
    fast = slow = 0.0
    y = np.empty_like(t)
    for k, uk in enumerate(u):
        y[k] = (1 - slow_frac) * fast + slow_frac * slow
        dv = (uk - fast) * dt / tau
        if max_acc is not None:
            dv = max(-max_acc * dt, min(max_acc * dt, dv))
        fast += dv
        if slow_tau:
            slow += (uk - slow) * dt / slow_tau
    return t, y


def sampled(t, y, rng, noise=0.005):
    """50 Hz samples with ±2 ms timing jitter and Gaussian noise."""
    ts = np.arange(0.0, t[-1], 0.02) + rng.uniform(0.0, 0.002, len(np.arange(0.0, t[-1], 0.02)))
    return ts, np.interp(ts, t, y) + rng.normal(0.0, noise, len(ts))


def synthetic(experiments, seed=1, **truth):
    rng = np.random.default_rng(seed)
    t_cmd, u_cmd, t_end = commands(experiments, rng)
    ts, ys = sampled(*respond(t_cmd, u_cmd, t_end, **truth), rng)
    return F.Segment(t_cmd, u_cmd, ts, ys, t_start=0.0, y_start=0.0)


def test_hold_average_sees_a_delay_between_grid_points():
    grid = np.arange(0.0, 2.0 + 1e-9, 0.01)
    u = F.shifted_hold_average(np.array([0.0, 1.0]), np.array([0.0, 1.0]), grid, 0.013)
    k = round(1.01 / 0.01)  # the cell [1.01, 1.02) holds the step at 1.013
    assert u[k - 1] == pytest.approx(0.0) and u[k + 1] == pytest.approx(1.0)
    assert u[k] == pytest.approx(0.7, abs=1e-9)


def test_fit_recovers_delay_lag_and_acceleration_limit():
    exps = [F.Experiment("forward", "step", m) for m in (0.3, 0.6, 1.0, 1.5)]
    exps += [F.Experiment("forward", "raw", m) for m in (1.0, 1.5)]
    seg = synthetic(exps, delay=0.12, tau=0.35, max_acc=1.5)
    fits = F.fit_models([seg])
    full = fits["lag+delay+acc"]
    assert full["delay_s"] == pytest.approx(0.12, abs=0.015)
    assert full["tau_s"] == pytest.approx(0.35, rel=0.1)
    assert full["max_acc_m_s2"] == pytest.approx(1.5, rel=0.1)
    assert full["rms_m_s"] < 0.008  # the noise is 0.005
    # each missing part of the model shows as a larger error
    assert fits["lag"]["rms_m_s"] > fits["lag+delay"]["rms_m_s"] > 1.3 * full["rms_m_s"]


def test_a_limit_the_input_never_reaches_is_not_reported():
    exps = [F.Experiment("left", s, m) for s in ("step", "ramp") for m in (0.6, 1.5)]
    seg = synthetic(exps, seed=2, delay=0.05, tau=0.5)  # no limit; commands change ≤ 0.6 m/s²
    fit = F.fit_models([seg], ("lag+delay+acc",))["lag+delay+acc"]
    assert fit["max_acc_m_s2"] is None
    assert fit["delay_s"] == pytest.approx(0.05, abs=0.015)
    assert fit["tau_s"] == pytest.approx(0.5, rel=0.1)


def test_fit_recovers_the_two_lag_response():
    exps = F.plan(["forward"], ["step", "ramp"], [0.3, 0.6, 1.0, 1.5], [1.0])
    seg = synthetic(exps, seed=3, delay=0.24, tau=0.25, slow_tau=7.6, slow_frac=0.36)
    fits = F.fit_models([seg], ("lag", "2lag+delay"))
    two = fits["2lag+delay"]
    assert two["delay_s"] == pytest.approx(0.24, abs=0.02)
    assert two["tau_s"] == pytest.approx(0.25, rel=0.15)
    assert two["slow_tau_s"] == pytest.approx(7.6, rel=0.25)
    assert two["slow_frac"] == pytest.approx(0.36, abs=0.05)
    assert fits["lag"]["rms_m_s"] > 3 * two["rms_m_s"]  # one lag cannot do it


# --------------------------------------------------------------------------- the virtual PX4
VEL_ONLY = 0b0000_0101_1100_0111


def _sp(vx: float):
    return mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_BODY_NED, VEL_ONLY, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, 0)


def _offboard_model(**kw) -> tuple[Px4Model, float]:
    m = Px4Model(now=0.0, **kw)
    assert m.pilot("arm") == "armed" and m.pilot("takeoff") == "takeoff"
    t = 0.0
    while t < 20.0 and m.mode != "HOLD":
        t += 0.02
        m.step(t)
    t_end = t + 3.0
    while t < t_end:  # let the take-off settle, streaming hover
        t += 0.02
        if round(t / 0.02) % 2 == 0:
            m.handle(_sp(0.0), t)
        m.step(t)
    assert m.pilot("offboard") == "OFFBOARD"
    return m, t


def _step_response(m: Px4Model, t: float, speed: float, seconds: float) -> F.Segment:
    """A body-forward step at ``t`` (setpoints at 20 Hz); the north velocity at 50 Hz."""
    ts, ys = [], []
    for k in range(round(seconds / 0.02)):
        t += 0.02
        if k % 2 == 0:
            m.handle(_sp(speed), t - 0.013)  # received between physics steps
        m.step(t)
        ts.append(t)
        ys.append(m.vn)
    t0 = ts[0] - 0.02
    return F.Segment(np.array([t0 - 0.013 - 1.0, t0 + 0.007]), np.array([0.0, speed]),
                     np.array(ts), np.array(ys), t_start=t0 - 1.0, y_start=0.0)


def _fit_as_fitted(seg: F.Segment, response: dict) -> dict:
    """The model PX4's fit chose: lag + delay (+ limit), or two lags, the slow one as fitted."""
    if response["slow_frac"] > 0:
        slow = (response["slow_tau_s"], response["slow_frac"])
        return F.fit_models([seg], ("2lag+delay",), slow=slow)["2lag+delay"]
    return F.fit_models([seg], ("lag+delay+acc",))["lag+delay+acc"]


@pytest.mark.parametrize("response", [PX4_SIH_RESPONSE, PX4_SIH_STOCK_RESPONSE],
                         ids=["sih", "sih-stock"])
def test_the_model_with_a_fitted_response_has_its_delay_and_lag(response):
    m, t = _offboard_model(**response)
    seg = _step_response(m, t, 1.0, 4.0)
    fit = _fit_as_fitted(seg, response)
    assert fit["delay_s"] == pytest.approx(response["delay_s"], abs=0.015)
    assert fit["tau_s"] == pytest.approx(response["tau_s"], rel=0.1)
    assert fit["max_acc_m_s2"] == (pytest.approx(response["max_acc_m_s2"], rel=0.05)
                                   if response["max_acc_m_s2"] else None)
    assert fit["rms_m_s"] < 0.01
    # nothing moves before the delay; after 3 s the slow part (if any) still holds back
    t_rel = seg.t - seg.t[0]
    assert np.all(np.abs(seg.y[t_rel < response["delay_s"] - 0.03]) < 1e-9)
    at_3s = np.interp(3.0, t_rel, seg.y)
    if response["slow_frac"]:
        assert 0.7 < at_3s < 0.85
    else:
        assert at_3s == pytest.approx(1.0, abs=0.01)


def test_the_model_default_is_the_plain_lag_and_the_limit_limits():
    m, t = _offboard_model()
    assert (m.tau_s, m.delay_s, m.max_acc_m_s2, m.slow_frac) == (0.3, 0.0, 0.0, 0.0)
    m, t = _offboard_model(max_acc_m_s2=0.5)
    seg = _step_response(m, t, 1.0, 3.0)
    acc = np.diff(seg.y) / 0.02
    assert acc.max() == pytest.approx(0.5, rel=1e-6)
    assert seg.y[-1] == pytest.approx(1.0, abs=0.02)
    with pytest.raises(ValueError, match="delay_s"):
        Px4Model(now=0.0, delay_s=-0.1)
    with pytest.raises(ValueError, match="slow_frac"):
        Px4Model(now=0.0, slow_tau_s=5.0, slow_frac=1.5)


def test_a_velocity_set_from_outside_resets_both_lags():
    m, t = _offboard_model(**PX4_SIH_STOCK_RESPONSE)  # delay and both lags
    _step_response(m, t, 1.0, 3.0)
    m.vn = m.ve = 0.0  # what a crash does (forestsim.sitl.world.ForestPX4.crash)
    seg = _step_response(m, t + 3.0, 0.0, 1.0)
    assert np.all(np.abs(seg.y) < 1e-9)


def test_virtual_px4_flown_by_flightd_responds_with_the_fitted_delay_and_lag():
    """Through MAVSDK and the tool's flight loop, as ``--vehicle virtual`` flies it."""
    from flightd.vehicle import Vehicle

    port = free_udp_port()

    async def go():
        with VirtualPX4(port, script="arm@0.2,takeoff@0.4", **PX4_SIH_RESPONSE) as px4:
            v = Vehicle()
            try:
                await v.connect(f"udpin://127.0.0.1:{port}", 10.0)
                await wait_state(v, lambda s: s.flight_mode == "HOLD" and s.down_m < -2.4, 15.0)
                await v.start_offboard()
                await wait_state(v, lambda s: s.flight_mode == "OFFBOARD", 3.0)
                exp = F.Experiment("forward", "raw", 1.0, hold_s=2.5, settle_s=0.3)
                return await fly(v, px4, [exp], max_speed=1.5, max_acc=0.6, say=lambda _: 0)
            finally:
                await v.close()

    rec = asyncio.run(asyncio.wait_for(go(), 40.0))
    (w,) = rec.windows
    seg = F.segment(rec.rows, [w])
    fit = _fit_as_fitted(seg, PX4_SIH_RESPONSE)
    assert fit["delay_s"] == pytest.approx(PX4_SIH_RESPONSE["delay_s"], abs=0.03)
    assert fit["tau_s"] == pytest.approx(PX4_SIH_RESPONSE["tau_s"], rel=0.2)
    assert fit["max_acc_m_s2"] == pytest.approx(PX4_SIH_RESPONSE["max_acc_m_s2"], rel=0.15)
    assert fit["rms_m_s"] < 0.02
    cmds = [r for r in rec.rows if r[1] == "command"]
    assert max(r[2] for r in cmds) == pytest.approx(1.0) and all(r[3] == 0.0 for r in cmds)


def test_the_tool_refuses_a_missing_earlier_run_in_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(_TOOL), "--out", str(tmp_path / "out"),
         "--from-traces", str(tmp_path / "missing")],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"fit_px4_response: error: --from-traces {tmp_path / 'missing'}: no traces.csv there"
    ]
