"""Fly response experiments through flightd's own vehicle adapter and command limiter, and
record the commands, the true velocity and the vehicle's estimate."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Sequence

from forestsim.sitl.response_fit import Experiment, Record


def to_body(vn: float, ve: float, vd: float, yaw_deg: float) -> tuple[float, float, float]:
    """NED velocity → body FLU (forward, left, up) for a heading clockwise from north."""
    p = math.radians(yaw_deg)
    c, s = math.cos(p), math.sin(p)
    return vn * c + ve * s, vn * s - ve * c, -vd


async def fly(link, truth, experiments: Sequence[Experiment], *, max_speed: float,
              max_acc: float, rate_hz: float = 10.0, clock: Callable[[], float] = time.monotonic,
              t0: float | None = None, say: Callable[[str], None] = print) -> Record:
    """Fly the experiments through ``link`` (a connected :class:`flightd.vehicle.Vehicle`,
    already in OFFBOARD), sampling ``truth`` (``velocity()``, ``pose()``) and the link's
    state; the commands go through flightd's limiter at ``rate_hz``."""
    from flightd.config import VehicleConfig
    from flightd.control import altitude_hold_up, limit_acceleration, limit_speed

    vc = VehicleConfig()
    t0 = clock() if t0 is None else t0
    rec = Record()
    stop = asyncio.Event()
    target_alt = -link.state.down_m

    async def sample() -> None:
        last_truth = last_est = None
        while not stop.is_set():
            now = clock() - t0
            (vn, ve, vd), yaw = truth.velocity(), truth.pose()[3]
            if (vn, ve, vd, yaw) != last_truth:
                last_truth = (vn, ve, vd, yaw)
                rec.rows.append((now, "truth", *to_body(vn, ve, vd, yaw), yaw))
            st = link.state
            est = (st.vn, st.ve, st.vd, st.yaw_deg)
            if est != last_est and all(map(math.isfinite, est)):
                last_est = est
                rec.rows.append((now, "estimate", *to_body(*est), st.yaw_deg))
            await asyncio.sleep(0.004)

    sampler = asyncio.create_task(sample())
    period = 1.0 / rate_hz
    cmd = (0.0, 0.0)
    last_t: float | None = None
    tick = clock()
    try:
        for e in experiments:
            w = {"name": e.name, "axis": e.axis, "shape": e.shape, "magnitude": e.magnitude,
                 "t_start": tick - t0, "t_profile": tick - t0 + e.lead_s}
            k = 0
            t_exp = tick
            while True:
                tick = t_exp + k * period
                k += 1
                await asyncio.sleep(max(0.0, tick - clock()))
                now = clock()
                if now - t_exp >= e.duration_s():
                    break
                if link.state.flight_mode != "OFFBOARD":
                    raise RuntimeError(f"{e.name}: the vehicle left OFFBOARD "
                                       f"({link.state.flight_mode})")
                d = e.desired(now - t_exp)
                want = limit_speed(d if e.axis == "forward" else 0.0,
                                   d if e.axis == "left" else 0.0, max_speed)
                if e.shape == "raw":
                    cmd = want
                else:
                    dt = 0.0 if last_t is None else min(0.5, max(0.0, now - last_t))
                    cmd = limit_acceleration(want, cmd, dt, max_acc)
                last_t = now
                up = altitude_hold_up(-link.state.down_m, target_alt, vc.altitude_gain_per_s,
                                      vc.max_vertical_speed_m_s)
                t_send = clock() - t0
                await link.set_velocity_body_flu(cmd[0], cmd[1], up, 0.0)
                rec.rows.append((t_send, "command", cmd[0], cmd[1], up, math.nan))
                along = cmd[0] if e.axis == "forward" else cmd[1]
                if "t_reach" not in w and along >= e.magnitude - 1e-9:
                    w["t_reach"] = t_send
                if "t_reach" in w and "t_hold_end" not in w and d == 0.0:
                    w["t_hold_end"] = t_send
                if "t_hold_end" in w and "t_zero" not in w and abs(along) < 1e-9:
                    w["t_zero"] = t_send
            w["t_end"] = tick - t0
            rec.windows.append(w)
            say(f"  {e.name:18s} done ({w['t_end'] - w['t_start']:.1f} s)")
    finally:
        stop.set()
        await sampler
    return rec


async def wait_until(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll ``pred`` every 50 ms; raise RuntimeError(``what`` within the timeout) after it."""
    t_end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > t_end:
            raise RuntimeError(f"{what} within {timeout_s:g} s")
        await asyncio.sleep(0.05)

