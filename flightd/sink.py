"""Where the supervisor's decisions become vehicle calls (the only place that makes them),
and the counters of a run."""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flightd.blackbox import BlackBox
from flightd.control import Velocity
from flightd.lograte import RepeatLimiter
from flightd.safety import Command, Decision, Request, Transition

log = logging.getLogger("flightd")


# ---------------------------------------------------------------------------- statistics
@dataclass
class Stats:
    revolutions: int = 0
    commands: int = 0  # setpoints handed to the vehicle layer (the stop setpoint included)
    policy_commands: int = 0
    requests: int = 0
    transitions: int = 0  # every supervisor event, normal state changes included
    safety_events: int = 0  # faults, overrides, breaches, aborts, refusals
    policy_failures: int = 0
    lidar_faults: int = 0
    latency_ms: deque = field(default_factory=lambda: deque(maxlen=100_000))
    nearest_m: float = math.inf
    last_velocity: Velocity | None = None
    events: list[Transition] = field(default_factory=list)

    def latency(self, q: float) -> float:
        return float(np.percentile(np.asarray(self.latency_ms), q)) if self.latency_ms else 0.0


# ---------------------------------------------------------------------------- the sink
class VehicleSink:
    """Turns decisions into vehicle calls; the only place that does."""

    def __init__(self, vehicle: Any, stats: Stats, publish: Callable[[str, Any], None],
                 clock: Callable[[], float] = time.monotonic,
                 blackbox: BlackBox | None = None) -> None:
        self.vehicle = vehicle
        self.blackbox = blackbox or BlackBox(None, math.inf)
        self.clock = clock
        self.stats = stats
        self.publish = publish
        self.last: tuple[float, float, float, float] | None = None
        self.last_sent_t = 0.0
        self._request_tasks: set[asyncio.Task] = set()
        self._errors = RepeatLimiter()

    async def apply(self, d: Decision, *, t_rev: float | None = None) -> None:
        self.blackbox.decision(d, self.clock())
        for e in d.events:
            log.info("safety: %s → %s (%s): %s", e.old.value, e.new.value, e.kind, e.reason)
            self.publish("event", e.as_dict())
        if d.events:
            self.publish("safety", {"state": d.state.value, "command": d.command.value})
        if d.command != Command.NONE and d.velocity is not None:
            v = d.velocity
            sp = (v.forward, v.left, v.up, v.yaw_rate_ccw_deg_s)
            now = self.clock()
            # MAVSDK repeats the last setpoint at 20 Hz: send on change, on every revolution
            # (fresh decision) and at least every 0.5 s
            if sp != self.last or t_rev is not None or now - self.last_sent_t > 0.5:
                try:
                    await self.vehicle.set_velocity_body_flu(*sp)
                except Exception as e:  # a refused setpoint must not kill the loop
                    self._errors.log(log, logging.WARNING, "setpoint",
                                     "vehicle refused setpoint %s: %s", sp, e)
                else:
                    latency = None if t_rev is None else (time.perf_counter() - t_rev) * 1e3
                    if latency is not None:
                        self.stats.latency_ms.append(latency)
                    self.blackbox.sent(now, d.command.value, sp, latency)
                    self.stats.commands += 1
                    self.stats.policy_commands += d.command == Command.POLICY
                    self.stats.last_velocity = v
                    self.last, self.last_sent_t = sp, now
                    self.publish("command", {"kind": d.command.value, "forward": v.forward,
                                             "left": v.left, "up": v.up,
                                             "yaw_rate_ccw_deg_s": v.yaw_rate_ccw_deg_s})
        else:
            if self.last is not None and self.last != (0.0, 0.0, 0.0, 0.0):
                # We stop commanding. MAVSDK keeps repeating the last setpoint at 20 Hz, so
                # leave a zero velocity behind: should the vehicle still be in OFFBOARD
                # (a one-way link loss), it hovers instead of flying the policy's last
                # command blind. Outside OFFBOARD PX4 ignores it.
                try:
                    await self.vehicle.set_velocity_body_flu(0.0, 0.0, 0.0, 0.0)
                except Exception as e:
                    self._errors.log(log, logging.WARNING, "stop setpoint",
                                     "vehicle refused the stop setpoint: %s", e)
                else:
                    self.stats.commands += 1
                    self.blackbox.sent(self.clock(), "stop", (0.0, 0.0, 0.0, 0.0), None)
            self.last = None
        if d.request is not None:
            self.stats.requests += 1
            task = asyncio.get_running_loop().create_task(self._request(d.request))
            self._request_tasks.add(task)
            task.add_done_callback(self._request_tasks.discard)

    async def _request(self, r: Request) -> None:
        fn = {Request.START_OFFBOARD: "start_offboard", Request.HOLD: "hold",
              Request.LAND: "land", Request.RETURN: "return_to_launch"}[r]
        try:
            await getattr(self.vehicle, fn)()
            log.info("vehicle: %s requested", r.value)
        except Exception as e:  # the supervisor retries; just report it
            self._errors.log(log, logging.WARNING, ("request", r), "vehicle: %s request failed: %s",
                             r.value, e)
            self.publish("event", {"kind": "request_failed", "request": r.value,
                                   "reason": str(e)})

    async def drain(self, timeout_s: float = 3.0) -> None:
        if self._request_tasks:
            await asyncio.wait(list(self._request_tasks), timeout=timeout_s)
