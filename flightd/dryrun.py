"""The dry-run's side of the daemon: a simulated vehicle, the shipped recording as the LiDAR,
and virtual time for replays run as fast as possible. Nothing here talks to hardware."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import replace

from flightd.config import DATA_DIR, Config
from flightd.control import lag_alpha
from flightd.frames import body_flu_to_ned_velocity
from flightd.replay import Revolution
from flightd.vehicle_state import VehicleState, at_origin

SAMPLE_RECORDING = DATA_DIR / "sample.rplcap"
#: Time constant of the simulated vehicle's velocity response (s).
VELOCITY_LAG_S = 0.3
#: Descent rate of the simulated vehicle in LAND (m/s).
LAND_SPEED_M_S = 0.7
#: The simulated battery, a 4S LiPo: 4.2 V a cell full, 3.5 V empty, linear in between ...
BATTERY_FULL_V, BATTERY_EMPTY_V = 16.8, 14.0
#: ... drained from full to empty in this long (s), a small multirotor's hover endurance.
BATTERY_ENDURANCE_S = 1200.0


def _mode_request(name: str, mode: str) -> Callable[[DryRunVehicle], object]:
    async def request(self: DryRunVehicle) -> None:
        self.requests.append(name)
        self.s = replace(self.s, flight_mode=mode)

    request.__name__ = name
    request.__doc__ = f"Obeyed at once: the mode becomes {mode}."
    return request


class DryRunVehicle:
    """A simulated, already flying drone, with the real vehicle's interface.

    Its pilot selects OFFBOARD once setpoints have streamed for ``pilot_engage_after_s``
    (default: half a second past the supervisor's ``safety.pilot_switch_after_s``, before
    which an OFFBOARD is taken for PX4's own), once; mode requests are obeyed at once;
    commanded velocities are followed with a first-order lag while in OFFBOARD. It flies
    level (roll and pitch 0) on a battery that starts full and drains at a constant rate.
    """

    def __init__(self, cfg: Config, *, pilot_engage_after_s: float | None = None,
                 rate_hz: float = 20.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self.rate_hz = rate_hz
        self.engage_after = (cfg.safety.pilot_switch_after_s + 0.5
                             if pilot_engage_after_s is None else pilot_engage_after_s)
        self.auto = cfg.vehicle.engagement == "auto"
        self.s = at_origin(clock(), armed=True, in_air=True, flight_mode="POSCTL",
                           down_m=-cfg.vehicle.target_altitude_m, landed_state="IN_AIR",
                           battery_v=BATTERY_FULL_V, battery_remaining=1.0)
        self.cmd = (0.0, 0.0, 0.0, 0.0)
        self.stream_since: float | None = None
        self.pilot_engaged = False
        self.setpoints = 0
        self.requests: list[str] = []
        self.closed = False
        self.on_setpoint: Callable[[], None] | None = None

    async def connect(self, url: str, timeout_s: float = 10.0) -> None:
        return None

    async def wait_healthy(self, timeout_s: float = 10.0) -> None:
        return None

    def _advance(self) -> VehicleState:
        """Step the simulation to the clock's time and return the new state."""
        now = self.clock()
        s = self.s
        dt = max(0.0, now - s.t)
        mode = s.flight_mode
        if (not self.auto and not self.pilot_engaged and self.stream_since is not None
                and now - self.stream_since >= self.engage_after and mode == "POSCTL"):
            mode = "OFFBOARD"
            self.pilot_engaged = True
        vn = ve = vd = 0.0
        if mode == "OFFBOARD":
            forward, left, up, _ = self.cmd
            want_n, want_e = body_flu_to_ned_velocity(forward, left, s.yaw_deg)
            k = lag_alpha(dt, VELOCITY_LAG_S)
            vn, ve, vd = s.vn + (want_n - s.vn) * k, s.ve + (want_e - s.ve) * k, s.vd + (
                -up - s.vd) * k
        down, in_air = s.down_m + vd * dt, s.in_air
        if mode == "LAND" and in_air:
            down = min(0.0, down + LAND_SPEED_M_S * dt)
            in_air = down < -0.05
        charge = max(0.0, s.battery_remaining - dt / BATTERY_ENDURANCE_S)
        self.s = replace(s, t=now, flight_mode=mode, vn=vn, ve=ve, vd=vd, in_air=in_air,
                         north_m=s.north_m + vn * dt, east_m=s.east_m + ve * dt, down_m=down,
                         battery_remaining=charge,
                         battery_v=BATTERY_EMPTY_V + (BATTERY_FULL_V - BATTERY_EMPTY_V) * charge)
        return self.s

    async def states(self) -> AsyncIterator[VehicleState]:
        while not self.closed:
            yield self._advance()
            await asyncio.sleep(1.0 / self.rate_hz)

    async def set_velocity_body_flu(self, forward: float, left: float, up: float,
                                    yaw_rate_ccw_deg_s: float) -> None:
        if not all(math.isfinite(v) for v in (forward, left, up, yaw_rate_ccw_deg_s)):
            raise ValueError("non-finite setpoint")  # the real Vehicle refuses these too
        if self.on_setpoint is not None:
            self.on_setpoint()
        self.cmd = (forward, left, up, yaw_rate_ccw_deg_s)
        self.setpoints += 1
        if self.stream_since is None:
            self.stream_since = self.clock()

    start_offboard = _mode_request("start_offboard", "OFFBOARD")
    hold = _mode_request("hold", "HOLD")
    land = _mode_request("land", "LAND")
    return_to_launch = _mode_request("return", "RETURN_TO_LAUNCH")

    async def close(self) -> None:
        self.closed = True


class VirtualClock:
    """Dry-run time when replaying as fast as possible (``speed=0``): it follows the
    recording's own timestamps, so timers (stale LiDAR, stop/hover times, the simulated
    pilot) behave as in real time and the run is deterministic."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


async def paced(revs: Iterator[Revolution], speed: float,
                stop: asyncio.Event) -> AsyncIterator[Revolution]:
    """Yield revolutions at their recorded pace × ``speed`` (0 = as fast as possible)."""
    t0_rec: float | None = None
    t0 = time.monotonic()
    for rev in revs:
        if stop.is_set():
            return
        if t0_rec is None:
            t0_rec = rev.t
        if speed > 0:
            delay = (rev.t - t0_rec) / speed - (time.monotonic() - t0)
            if delay > 0:
                await asyncio.sleep(delay)
        else:
            await asyncio.sleep(0)
        yield rev
