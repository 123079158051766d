"""What the daemon records: every topic of :data:`flightd.flightlog.TOPICS`, handed to the
onboard recorder (:class:`flightd.recorder.Recorder`) as plain Python payloads.

The calls run in the control loop, so they only build dicts; arrays stay numpy arrays (new
ones each revolution, never changed afterwards), and turning them into JSON is the recorder's
writer thread's work (:func:`flightd.flightlog.encode`). ``t`` is the daemon clock.

``/scan`` is what the policy saw, as ``foxglove.LaserScan``: perception leaves no beam empty
(a short gap takes its neighbour's range, a longer run of empty beams becomes range max), so
a beam at range max — nothing within range — is written as null (+inf in a LaserScan), and
Foxglove draws no ring of points at the range limit; ``/lidar/revolution`` keeps the raw
samples. The flight is on (``set_active``) while the vehicle is armed or the supervisor holds
or seeks control.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flightd import flightlog
from flightd.safety import Decision, State
from flightd.vehicle_state import VehicleState

#: Least time between two recorded vehicle states (s): at most 20 Hz.
VEHICLE_RECORD_S = 0.05
#: Supervisor states in which a flight is on whatever the vehicle reports.
ENGAGED_STATES = frozenset({State.ENGAGING, State.ENGAGED, State.STOPPING, State.HANDING_BACK})
_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
         "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def flight_metadata(config_yaml: str, policy_path: Path | None,
                    contract: dict[str, str] | None) -> dict[str, dict[str, str]]:
    """The metadata every flight file carries: the config, and the policy file (path, SHA-256
    of its bytes, the contract as its ONNX metadata map)."""
    meta = {flightlog.META_CONFIG: {"yaml": config_yaml}}
    if policy_path is not None:
        sha = hashlib.sha256(Path(policy_path).read_bytes()).hexdigest()
        meta[flightlog.META_POLICY] = {**(contract or {}), "path": str(policy_path),
                                       "sha256": sha}
    return meta


def flight_files(stats: dict[str, Any]) -> list[str]:
    """The files a recorder wrote, from its ``stats``."""
    return [str(f) for f in stats.get("paths") or []]


class BlackBox:
    """The daemon's recording points. ``recorder=None``: recording is off, every call returns
    at once."""

    def __init__(self, recorder: Any | None, range_max_m: float) -> None:
        self.rec = recorder
        self.on = recorder is not None
        self.range_max_m = range_max_m
        self._safety: tuple[str, str] | None = None
        self._vehicle_t = -math.inf
        self._armed = False
        self._engaged = False

    def revolution(self, t: float, angle_cw_deg: np.ndarray, distance_m: np.ndarray,
                   quality: np.ndarray | None, ranges: np.ndarray | None) -> None:
        """The revolution as received and, where perception made them, its binned ranges."""
        if not self.on:
            return
        self.rec.record("/lidar/revolution", t,
                        flightlog.pack_revolution(t, angle_cw_deg, distance_m, quality))
        if ranges is None:
            return
        n = ranges.shape[0]
        wall = time.time()
        sec = int(wall)
        self.rec.record("/scan", t, {
            "timestamp": {"sec": sec, "nsec": int((wall - sec) * 1e9)}, "frame_id": "base_link",
            "pose": _POSE, "start_angle": 0.0, "end_angle": 2 * math.pi * (n - 1) / n,
            "ranges": np.where(ranges >= self.range_max_m, np.inf, ranges),
            "intensities": []})

    def policy(self, t: float, obs: np.ndarray, body_velocity: Sequence[float] | None,
               raw: Sequence[float] | None, action: tuple[float, float] | None,
               trim: Sequence[float] | None = None) -> None:
        """What the policy saw, and what it said (``raw`` None: no inference ran);
        ``trim``: the LiDAR velocity trim then (taken from the reported velocity to give
        ``body_velocity``, added to the command), None without one."""
        if not self.on:
            return
        self.rec.record("/policy/observation", t, {
            "t": t, "obs": obs,
            "body_velocity": None if body_velocity is None else [float(v) for v in body_velocity],
            "trim": None if trim is None else [float(v) for v in trim]})
        if raw is not None:
            forward, left = action if action is not None else (math.nan, math.nan)
            self.rec.record("/policy/output", t, {"t": t, "raw": list(raw), "forward": forward,
                                                  "left": left})

    def decision(self, d: Decision, t: float) -> None:
        """The supervisor's limited command, its state on a change, and its events."""
        if not self.on:
            return
        rec = self.rec
        if d.velocity is not None:
            v = d.velocity
            rec.record("/command/limited", t, {
                "t": t, "kind": d.command.value, "forward": v.forward, "left": v.left,
                "up": v.up, "yaw_rate_ccw_deg_s": v.yaw_rate_ccw_deg_s})
        for e in d.events:
            rec.record("/safety/event", t, e.as_dict())
        state = (d.state.value, d.command.value)
        if state != self._safety:
            self._safety = state
            rec.record("/safety/state", t, {"t": t, "state": state[0], "command": state[1]})
        self._engaged = d.state in ENGAGED_STATES
        self._set_active(t, d.state.value)

    def sent(self, t: float, kind: str, sp: tuple[float, float, float, float],
             latency_ms: float | None) -> None:
        """A setpoint handed to the vehicle (``latency_ms``: since its revolution arrived)."""
        if not self.on:
            return
        self.rec.record("/command/sent", t, {
            "t": t, "kind": kind, "forward": sp[0], "left": sp[1], "up": sp[2],
            "yaw_rate_ccw_deg_s": sp[3], "latency_ms": latency_ms})

    def vehicle(self, s: VehicleState) -> None:
        if not self.on:
            return
        if s.t - self._vehicle_t >= VEHICLE_RECORD_S - 1e-6:
            self._vehicle_t = s.t
            self.rec.record("/vehicle/state", s.t, dict(vars(s)))
        self._armed = s.armed
        self._set_active(s.t, "armed" if s.armed else "disarmed")

    def _set_active(self, t: float, reason: str) -> None:
        self.rec.set_active(self._armed or self._engaged, t, reason)

    def close(self) -> dict[str, Any]:
        """End the current file; the recorder's stats."""
        if not self.on:
            return {}
        self.rec.close()
        return dict(self.rec.stats)
