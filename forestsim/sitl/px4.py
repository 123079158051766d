"""A virtual PX4 multicopter that speaks MAVLink 2 over UDP (pymavlink), for SITL and tests.

Why it exists: flightd must be tested against a *real* MAVLink vehicle process with the real
mavsdk library — not a mock of mavsdk — and the forest SITL needs a vehicle whose pose follows
the daemon's velocity setpoints with a PX4-like lag. Real PX4 SITL needs Gazebo and a build tree;
this needs pymavlink and a few milliseconds of CPU per second.

What it does (the PX4 behaviour it mimics is that of PX4 v1.14+ offboard control):

* Like PX4 SITL it *sends* to ``host:port`` (default ``127.0.0.1:14540``) from its own socket;
  the client listens with ``udpin://0.0.0.0:<port>`` and replies to the vehicle's source port.
* Streams: HEARTBEAT 1 Hz (PX4 custom modes, ARMED flag; one extra heartbeat right after a mode
  or arming change so clients see it without waiting up to a second — real PX4 waits),
  SYS_STATUS 5 Hz (gyro/accel/mag/baro/GPS/RC/PREARM present+enabled+healthy), HOME_POSITION
  0.5 Hz and on request, EXTENDED_SYS_STATE 5 Hz, LOCAL_POSITION_NED / ATTITUDE /
  ATTITUDE_QUATERNION 25 Hz, GLOBAL_POSITION_INT 10 Hz, GPS_RAW_INT / RC_CHANNELS 5 Hz,
  BATTERY_STATUS 1 Hz, STATUSTEXT on events.
* Commands (COMMAND_LONG and COMMAND_INT, each answered with COMMAND_ACK): arm/disarm,
  DO_SET_MODE, NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH, REQUEST_MESSAGE, SET_MESSAGE_INTERVAL
  (ACK only), GET_HOME_POSITION, REQUEST_AUTOPILOT_CAPABILITIES; legacy SET_MODE; PARAM_* for a
  small parameter table; TIMESYNC.
* PX4 offboard rules: OFFBOARD is accepted only while a setpoint stream (gaps < 0.5 s) has been
  present for ``offboard_min_stream_s`` (1.0 s, like PX4); in OFFBOARD a setpoint gap longer than
  ``COM_OF_LOSS_T`` runs the ``COM_OBL_RC_ACT`` failsafe (default 0 = Position mode = POSCTL).
  SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED and the body frames (BODY_NED,
  BODY_OFFSET_NED, BODY_FRD: forward/right rotated by the current yaw); velocity, position, yaw
  and yaw-rate fields honour ``type_mask``.
* Physics at 50 Hz: first-order velocity lag (``tau_s`` 0.3 s) towards the mode's target velocity,
  yaw-rate lag 0.15 s, ground clamp, takeoff to ``MIS_TAKEOFF_ALT``, position hold in HOLD,
  LAND with auto-disarm after ``COM_DISARM_LAND``, RTL (climb, return, land), geofence
  (``GF_MAX_HOR_DIST`` / ``GF_MAX_VER_DIST`` → ``GF_ACTION``), optional data-link-loss failsafe.
* A scriptable pilot (:func:`parse_script`): arm, take off, flip the mode switch, deflect the
  sticks (→ POSCTL when ``COM_RC_OVERRIDE`` allows it; 3 by default here, as PX4's offboard guide
  recommends), land/rtl/hold, drop and restore the link — at absolute times or relative to an
  event (``sticks@offboard+4``).

Limits (it is not a simulator of PX4 internals): no attitude dynamics, no EKF, no preflight
checks beyond the PREARM bit, fixed stream rates, commands accepted from any system id.

Use in-process (``VirtualPX4(port).start()``, accessors for pose/velocity/mode and a log of
received setpoints with receive timestamps) or as a process::

    python -m forestsim.sitl.px4 --port 14540 --script "arm@0.5,takeoff@1" --control-port 0

The process prints one JSON line ``{"event": "ready", ...}`` with its control port; the control
port takes JSON requests over UDP (:class:`Px4Control`) so a test can read the state of, and
script, a vehicle running in another process.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import select
import signal
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass

from pymavlink.dialects.v20 import common as mavlink

__all__ = [
    "DEFAULT_PARAMS",
    "MODES",
    "PX4_SIH_RESPONSE",
    "PX4_SIH_STOCK_RESPONSE",
    "ModeChange",
    "PilotStep",
    "Px4Control",
    "Px4Model",
    "Px4Process",
    "Setpoint",
    "Snapshot",
    "VirtualPX4",
    "custom_mode",
    "main",
    "mode_from_custom",
    "parse_script",
]

# --- PX4 custom modes -------------------------------------------------------------------------
#: Flight-mode names exactly as MAVSDK's ``FlightMode`` enum names them → (main mode, sub mode).
MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0),
    "ALTCTL": (2, 0),
    "POSCTL": (3, 0),
    "READY": (4, 1),
    "TAKEOFF": (4, 2),
    "HOLD": (4, 3),
    "MISSION": (4, 4),
    "RETURN_TO_LAUNCH": (4, 5),
    "LAND": (4, 6),
    "FOLLOW_ME": (4, 8),
    "ACRO": (5, 0),
    "OFFBOARD": (6, 0),
    "STABILIZED": (7, 0),
    "RATTITUDE": (8, 0),
}
_AUTO_MODES = {"READY", "TAKEOFF", "HOLD", "MISSION", "RETURN_TO_LAUNCH", "LAND", "FOLLOW_ME"}
_MANUAL_MODES = {"MANUAL", "ALTCTL", "POSCTL", "ACRO", "STABILIZED", "RATTITUDE"}
#: COM_OBL_RC_ACT (offboard loss) → mode; NAV_DLL_ACT (data-link loss) → mode.
_OBL_ACTION = {0: "POSCTL", 1: "ALTCTL", 2: "MANUAL", 3: "RETURN_TO_LAUNCH", 4: "LAND", 5: "HOLD"}
_DLL_ACTION = {1: "HOLD", 2: "RETURN_TO_LAUNCH", 3: "LAND"}
_GF_ACTION = {2: "HOLD", 3: "RETURN_TO_LAUNCH", 5: "LAND"}


def custom_mode(name: str) -> int:
    """PX4 HEARTBEAT ``custom_mode`` for a MAVSDK flight-mode name (``main << 16 | sub << 24``)."""
    main_mode, sub_mode = MODES[name]
    return (main_mode << 16) | (sub_mode << 24)


def mode_from_custom(value: int) -> str | None:
    """Inverse of :func:`custom_mode`; None when PX4 has no such mode."""
    main_mode, sub_mode = (value >> 16) & 0xFF, (value >> 24) & 0xFF
    for name, (m, s) in MODES.items():
        if m == main_mode and (s == sub_mode or (m != 4 and sub_mode == 0)):
            return name
    if main_mode == 4 and sub_mode == 0:
        return "HOLD"
    return None


#: The parameter table (PX4 names). Values here are what the virtual vehicle uses.
DEFAULT_PARAMS: dict[str, float] = {
    "COM_OF_LOSS_T": 1.0,  # s, offboard setpoint loss timeout
    # offboard loss action: 0 Position, 1 Altitude, 2 Manual, 3 RTL, 4 Land, 5 Hold
    "COM_OBL_RC_ACT": 0.0,
    # bit0: sticks override auto modes, bit1: sticks override offboard (PX4 default 1)
    "COM_RC_OVERRIDE": 3.0,
    "COM_DISARM_LAND": 2.0,  # s on the ground after landing before auto-disarm
    "COM_DL_LOSS_T": 10.0,  # s without GCS heartbeat = data link lost
    "NAV_DLL_ACT": 0.0,  # data-link-loss action: 0 disabled, 1 Hold, 2 RTL, 3 Land
    "MIS_TAKEOFF_ALT": 2.5,  # m
    "RTL_RETURN_ALT": 5.0,  # m (PX4 default 60; a forest test field is smaller)
    "MPC_XY_VEL_MAX": 12.0,  # m/s
    "MPC_Z_VEL_MAX_UP": 3.0,  # m/s
    "MPC_Z_VEL_MAX_DN": 1.5,  # m/s
    "MPC_LAND_SPEED": 0.7,  # m/s
    "MPC_TKO_SPEED": 1.5,  # m/s
    "GF_MAX_HOR_DIST": 0.0,  # m from home, 0 = off
    "GF_MAX_VER_DIST": 0.0,  # m above home, 0 = off
    "GF_ACTION": 2.0,  # 0 none, 1 warning, 2 Hold, 3 Return, 5 Land
    "CP_DIST": -1.0,  # collision prevention off (it does not act in offboard anyway)
}

_TYPE_POS = 0b111
_TYPE_VEL = 0b111 << 3
_TYPE_YAW = 1 << 10
_TYPE_YAW_RATE = 1 << 11
_BODY_FRAMES = {
    mavlink.MAV_FRAME_BODY_NED,
    mavlink.MAV_FRAME_BODY_OFFSET_NED,
    mavlink.MAV_FRAME_BODY_FRD,
}
_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)
_EARTH_R = 6378137.0


# --- records ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Setpoint:
    """One received SET_POSITION_TARGET_LOCAL_NED, stamped with the vehicle's receive time."""

    t: float  # receive time, the vehicle's clock (time.monotonic by default)
    frame: int
    type_mask: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    yaw: float
    yaw_rate: float
    sysid: int


@dataclass(frozen=True)
class ModeChange:
    """A flight-mode (or arming) change and why it happened."""

    t: float
    mode: str
    armed: bool
    reason: str


@dataclass(frozen=True)
class Snapshot:
    """A consistent copy of the vehicle state (local NED, metres, m/s, yaw degrees CW from N)."""

    t: float
    mode: str
    armed: bool
    in_air: bool
    landed_state: int
    north: float
    east: float
    down: float
    vn: float
    ve: float
    vd: float
    yaw_deg: float
    link_up: bool
    setpoint_count: int
    last_setpoint_t: float | None
    rc_override: bool


@dataclass(frozen=True)
class PilotStep:
    """One scripted pilot action: ``action`` (with optional ``arg``) at ``anchor`` + ``delay_s``."""

    action: str
    arg: str | None
    anchor: str  # "start" | "armed" | "airborne" | "offboard"
    delay_s: float


_ACTIONS = {
    "arm",
    "disarm",
    "takeoff",
    "offboard",
    "mode",
    "sticks",
    "land",
    "rtl",
    "hold",
    "link_down",
    "link_up",
}
_ANCHORS = {"start", "armed", "airborne", "offboard"}


def parse_script(text: str | Iterable[str]) -> list[PilotStep]:
    """Parse a pilot script such as ``"arm@0.5,takeoff:3@1,offboard@6,sticks:2@offboard+4"``.

    Each item is ``ACTION[:ARG]@WHEN``; WHEN is seconds after start, or ``EVENT+SECONDS`` with
    EVENT one of start/armed/airborne/offboard (the first time that happened). Actions: arm,
    disarm, takeoff[:ALT_M], offboard (pilot flips to OFFBOARD), mode:NAME (mode switch to a
    MAVSDK flight-mode name), sticks[:SECONDS] (deflect the sticks), land, rtl, hold,
    link_down, link_up. Raises ValueError naming the bad item.
    """
    items = [s.strip() for s in (text.split(",") if isinstance(text, str) else text)]
    steps: list[PilotStep] = []
    for item in items:
        if not item:
            continue
        if "@" not in item:
            raise ValueError(f"pilot script item {item!r}: missing '@WHEN' (e.g. 'arm@0.5')")
        what, when = item.rsplit("@", 1)
        action, _, arg = what.partition(":")
        action = action.strip().lower()
        if action not in _ACTIONS:
            raise ValueError(
                f"pilot script item {item!r}: unknown action {action!r} "
                f"(expected one of {', '.join(sorted(_ACTIONS))})"
            )
        anchor, delay_txt = "start", when
        if "+" in when:
            anchor, delay_txt = when.split("+", 1)
            anchor = anchor.strip().lower()
            if anchor not in _ANCHORS:
                raise ValueError(
                    f"pilot script item {item!r}: unknown event {anchor!r} "
                    f"(expected one of {', '.join(sorted(_ANCHORS))})"
                )
        try:
            delay = float(delay_txt)
        except ValueError:
            raise ValueError(f"pilot script item {item!r}: {delay_txt!r} is not seconds") from None
        if not math.isfinite(delay) or delay < 0:
            raise ValueError(f"pilot script item {item!r}: time must be a finite number >= 0")
        if action == "mode" and arg.strip().upper() not in MODES:
            raise ValueError(
                f"pilot script item {item!r}: unknown flight mode {arg!r} "
                f"(expected one of {', '.join(MODES)})"
            )
        if action in ("takeoff", "sticks") and arg:
            try:
                float(arg)
            except ValueError:
                raise ValueError(f"pilot script item {item!r}: {arg!r} is not a number") from None
        steps.append(PilotStep(action, arg.strip() or None, anchor, delay))
    return steps


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _clip(v: float, lim: float) -> float:
    return max(-lim, min(lim, v))


def _clip_xy(vn: float, ve: float, lim: float) -> tuple[float, float]:
    s = math.hypot(vn, ve)
    if s > lim > 0:
        return vn * lim / s, ve * lim / s
    return vn, ve


# --- the vehicle model: pure logic with an explicit clock ---------------------------------------
#: PX4's horizontal velocity response to flightd's body-velocity commands, fitted by
#: ``tools/fit_px4_response.py`` against PX4 SITL SIH (quadrotor, EKF2 matched to SIH, the
#: velocity-loop gains of ``px4/sitl_sih.params``: ``forestsim.sitl.real_px4.SITL_PARAMS``),
#: flown through flightd's own vehicle adapter and command limiter: a first-order lag of
#: 0.35 s seen 0.17 s late, its change limited to 2.1 m/s² (the means of the forward and left
#: fits of three runs; spread ±0.06 s in the delay, ±0.09 s in the lag). The limit only acts
#: on steps far above flightd's own 0.6 m/s² (raw steps peaked at 1.9–2.6 m/s²). The virtual
#: vehicle adds no delay of its own (measured by the same tool). Pass it to
#: :class:`Px4Model`, :class:`VirtualPX4` or :class:`Px4Process` (``**PX4_SIH_RESPONSE``);
#: their own defaults are the plain 0.3 s lag the rest of the SITL was built and measured with.
PX4_SIH_RESPONSE: dict[str, float] = {
    "tau_s": 0.35,
    "delay_s": 0.17,
    "max_acc_m_s2": 2.1,
    "slow_tau_s": 0.0,
    "slow_frac": 0.0,
}
#: The same fit with PX4's stock velocity-loop gains (``MPC_XY_VEL_P_ACC`` 1.8,
#: ``MPC_XY_VEL_I_ACC`` 0.4) against SIH's linear drag: 0.24 s late, 64 % of it a lag of
#: 0.25 s and 36 % a lag of 7.6 s (a PI loop against drag; ~80 % of a command after 3 s).
#: Two runs agreed to 0.013 m/s RMS.
PX4_SIH_STOCK_RESPONSE: dict[str, float] = {
    "tau_s": 0.25,
    "delay_s": 0.24,
    "max_acc_m_s2": 0.0,
    "slow_tau_s": 7.6,
    "slow_frac": 0.36,
}


class Px4Model:
    """PX4-like mode logic and kinematics, driven by explicit times (no sockets, no threads).

    :meth:`handle` takes a decoded MAVLink message and returns the replies; :meth:`step` advances
    the physics and the pilot script to time ``now``; :meth:`due_messages` returns the telemetry
    that is due. :class:`VirtualPX4` wires these to a UDP socket and a thread; tests can drive
    the model directly with a fake clock.
    """

    def __init__(
        self,
        *,
        now: float,
        script: Iterable[PilotStep] = (),
        yaw_deg: float = 0.0,
        ned: tuple[float, float, float] = (0.0, 0.0, 0.0),
        params: dict[str, float] | None = None,
        tau_s: float = 0.3,
        delay_s: float = 0.0,
        max_acc_m_s2: float = 0.0,
        slow_tau_s: float = 0.0,
        slow_frac: float = 0.0,
        offboard_min_stream_s: float = 1.0,
        home: tuple[float, float, float] = (47.397742, 8.545594, 488.0),
        heartbeat_on_change: bool = True,
        max_log: int = 200_000,
    ) -> None:
        self.params = dict(DEFAULT_PARAMS)
        for k, v in (params or {}).items():
            if k not in self.params:
                raise ValueError(f"unknown parameter {k!r} (known: {', '.join(self.params)})")
            self.params[k] = float(v)
        for name, v in (
            ("tau_s", tau_s),
            ("delay_s", delay_s),
            ("max_acc_m_s2", max_acc_m_s2),
            ("slow_tau_s", slow_tau_s),
            ("slow_frac", slow_frac),
        ):
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if slow_frac > 1:
            raise ValueError(f"slow_frac must be in [0, 1], got {slow_frac!r}")
        self.tau_s = float(tau_s)
        self.delay_s = float(delay_s)
        self.max_acc_m_s2 = float(max_acc_m_s2)
        self.slow_tau_s = float(slow_tau_s)
        self.slow_frac = float(slow_frac) if slow_tau_s > 0 else 0.0
        self._targets: deque[tuple[float, tuple[float, float, float, float]]] = deque()
        # the horizontal velocity's fast and slow parts (north, east); vn/ve are their blend
        self._v_fast = self._v_slow = self._v_out = (0.0, 0.0)
        self.offboard_min_stream_s = float(offboard_min_stream_s)
        self.home = home
        self.heartbeat_on_change = heartbeat_on_change
        self.t_start = now
        self.t = now  # latest time seen (messages and steps): stamps logs
        self._t_phys = now  # time the kinematics were last integrated to
        self.n, self.e, self.d = (float(x) for x in ned)
        self.vn = self.ve = self.vd = 0.0
        self.yaw = math.radians(yaw_deg)
        self.yaw_rate = 0.0
        self.armed = False
        self.mode = "HOLD"
        self.hold_point = (self.n, self.e, self.d)
        self.takeoff_d = self.d
        self.rtl_phase = "climb"
        self.ground_since: float | None = now
        self.sticks_until = -1.0
        self.rc_override = False
        self.link_up = True
        self.last_sp: Setpoint | None = None
        self.stream_since: float | None = None
        self.setpoints: deque[Setpoint] = deque(maxlen=max_log)
        self.setpoint_count = 0
        self.mode_log: list[ModeChange] = [ModeChange(now, self.mode, False, "boot")]
        self.statustexts: list[tuple[float, str]] = []
        self.received: dict[str, int] = {}
        self.gcs_heartbeat_t: float | None = None
        self.dll_triggered = False
        self.gf_breached = False
        self.events: dict[str, float] = {"start": now}
        self.script = list(script)
        self._done_steps: set[int] = set()
        self._out: list = []  # messages produced out of band (statustext, heartbeat on change)
        self._next: dict[str, float] = {}
        self.rates_hz: dict[str, float] = {
            "HEARTBEAT": 1.0,
            "SYS_STATUS": 5.0,
            "HOME_POSITION": 0.5,
            "EXTENDED_SYS_STATE": 5.0,
            "LOCAL_POSITION_NED": 25.0,
            "ATTITUDE": 25.0,
            "ATTITUDE_QUATERNION": 25.0,
            "GLOBAL_POSITION_INT": 10.0,
            "GPS_RAW_INT": 5.0,
            "RC_CHANNELS": 5.0,
            "BATTERY_STATUS": 1.0,
        }

    # -- state helpers --------------------------------------------------------------------------
    @property
    def in_air(self) -> bool:
        return self.d < -0.05

    def landed_state(self) -> int:
        if not self.in_air:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.mode == "TAKEOFF":
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.mode == "LAND" or (self.mode == "RETURN_TO_LAUNCH" and self.rtl_phase == "land"):
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def snapshot(self) -> Snapshot:
        return Snapshot(
            t=self.t,
            mode=self.mode,
            armed=self.armed,
            in_air=self.in_air,
            landed_state=self.landed_state(),
            north=self.n,
            east=self.e,
            down=self.d,
            vn=self.vn,
            ve=self.ve,
            vd=self.vd,
            yaw_deg=math.degrees(self.yaw) % 360.0,
            link_up=self.link_up,
            setpoint_count=self.setpoint_count,
            last_setpoint_t=self.last_sp.t if self.last_sp else None,
            rc_override=self.rc_override,
        )

    def offboard_available(self, now: float) -> bool:
        """PX4's rule: a setpoint stream recently alive and present for long enough."""
        return (
            self.last_sp is not None
            and self.stream_since is not None
            and now - self.last_sp.t < 0.5
            and now - self.stream_since >= self.offboard_min_stream_s
        )

    def status(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.statustexts.append((self.t, text))
        self._out.append(mavlink.MAVLink_statustext_message(severity, text.encode()[:50]))

    def set_mode(self, mode: str, reason: str) -> None:
        if mode == self.mode:
            return
        self.mode = mode
        if mode == "HOLD":
            self.hold_point = (self.n, self.e, self.d if self.in_air else 0.0)
        elif mode == "RETURN_TO_LAUNCH":
            self.rtl_phase = "climb"
        if mode == "OFFBOARD":
            self.events.setdefault("offboard", self.t)
        self.mode_log.append(ModeChange(self.t, mode, self.armed, reason))
        if self.heartbeat_on_change:
            self._out.append(self._heartbeat())

    def set_armed(self, armed: bool, reason: str) -> None:
        if armed == self.armed:
            return
        self.armed = armed
        if armed:
            self.events.setdefault("armed", self.t)
            self.hold_point = (self.n, self.e, self.d)
            self.ground_since = self.t
        self.mode_log.append(ModeChange(self.t, self.mode, armed, reason))
        self.status("Armed by " + reason if armed else "Disarmed by " + reason)
        if self.heartbeat_on_change:
            self._out.append(self._heartbeat())

    # -- the pilot ------------------------------------------------------------------------------
    def pilot(self, action: str, arg: str | None = None) -> str:
        """Do one pilot action now; returns what happened (for logs and the control port)."""
        if action == "arm":
            if self.armed:
                return "already armed"
            self.set_armed(True, "pilot")
            return "armed"
        if action == "disarm":
            if self.in_air:
                return "refused: in air"
            self.set_armed(False, "pilot")
            return "disarmed"
        if action == "takeoff":
            if not self.armed:
                return "refused: not armed"
            alt = float(arg) if arg else self.params["MIS_TAKEOFF_ALT"]
            self.takeoff_d = -abs(alt)
            self.set_mode("TAKEOFF", "pilot takeoff")
            return "takeoff"
        if action == "offboard":
            if not self.offboard_available(self.t):
                self.status(
                    "Switching to Offboard is currently not available",
                    mavlink.MAV_SEVERITY_CRITICAL,
                )
                return "refused: no offboard setpoint stream"
            self.rc_override = False
            self.set_mode("OFFBOARD", "pilot mode switch")
            return "OFFBOARD"
        if action == "mode":
            name = (arg or "").upper()
            if name not in MODES:
                return f"refused: unknown mode {arg!r}"
            if name == "OFFBOARD":
                return self.pilot("offboard")
            self.set_mode(name, "pilot mode switch")
            return name
        if action == "sticks":
            self.sticks_until = self.t + (float(arg) if arg else 1.0)
            override = int(self.params["COM_RC_OVERRIDE"])
            if (self.mode == "OFFBOARD" and override & 2) or (
                self.mode in _AUTO_MODES and override & 1 and self.in_air
            ):
                self.rc_override = True
                self.status("RC override: switching to Position mode", mavlink.MAV_SEVERITY_WARNING)
                self.set_mode("POSCTL", "RC stick override")
                return "POSCTL"
            return f"sticks moved, mode stays {self.mode}"
        if action in ("land", "rtl", "hold"):
            name = {"land": "LAND", "rtl": "RETURN_TO_LAUNCH", "hold": "HOLD"}[action]
            self.set_mode(name, "pilot mode switch")
            return name
        if action in ("link_down", "link_up"):
            self.link_up = action == "link_up"
            return action
        return f"refused: unknown action {action!r}"

    def _run_script(self) -> None:
        for i, step in enumerate(self.script):
            if i in self._done_steps or step.anchor not in self.events:
                continue
            if self.t >= self.events[step.anchor] + step.delay_s:
                self._done_steps.add(i)
                result = self.pilot(step.action, step.arg)
                self.statustexts.append((self.t, f"pilot {step.action}: {result}"))

    # -- physics --------------------------------------------------------------------------------
    def _hold_velocity(self, target: tuple[float, float, float], lim: float = 2.0):
        vn, ve = _clip_xy(1.0 * (target[0] - self.n), 1.0 * (target[1] - self.e), lim)
        vd = _clip(1.0 * (target[2] - self.d), 1.0)
        return vn, ve, vd

    def _offboard_target(self) -> tuple[float, float, float, float]:
        sp = self.last_sp
        if sp is None:
            return 0.0, 0.0, 0.0, 0.0
        vn = ve = vd = 0.0
        if not sp.type_mask & _TYPE_VEL:
            if sp.frame in _BODY_FRAMES:
                c, s = math.cos(self.yaw), math.sin(self.yaw)
                vn, ve, vd = sp.vx * c - sp.vy * s, sp.vx * s + sp.vy * c, sp.vz
            else:
                vn, ve, vd = sp.vx, sp.vy, sp.vz
        elif not sp.type_mask & _TYPE_POS:
            tgt = (sp.x, sp.y, sp.z)
            if sp.frame in _BODY_FRAMES:
                c, s = math.cos(self.yaw), math.sin(self.yaw)
                tgt = (self.n + sp.x * c - sp.y * s, self.e + sp.x * s + sp.y * c, self.d + sp.z)
            vn, ve, vd = self._hold_velocity(tgt, lim=5.0)
        yaw_rate = 0.0
        if not sp.type_mask & _TYPE_YAW_RATE:
            yaw_rate = sp.yaw_rate
        elif not sp.type_mask & _TYPE_YAW:
            yaw_rate = _clip(2.0 * _wrap_pi(sp.yaw - self.yaw), math.radians(90))
        return vn, ve, vd, yaw_rate

    def _target(self) -> tuple[float, float, float, float]:
        p = self.params
        if not self.armed:
            return 0.0, 0.0, (p["MPC_LAND_SPEED"] if self.in_air else 0.0), 0.0
        mode = self.mode
        if mode == "OFFBOARD":
            return self._offboard_target()
        if mode == "TAKEOFF":
            vn, ve, _ = self._hold_velocity(self.hold_point)
            return vn, ve, -p["MPC_TKO_SPEED"], 0.0
        if mode == "LAND":
            return 0.0, 0.0, p["MPC_LAND_SPEED"], 0.0
        if mode == "RETURN_TO_LAUNCH":
            alt = max(p["RTL_RETURN_ALT"], -self.d)
            if self.rtl_phase == "climb":
                return 0.0, 0.0, -p["MPC_TKO_SPEED"], 0.0
            if self.rtl_phase == "return":
                vn, ve, _ = self._hold_velocity((0.0, 0.0, 0.0), lim=3.0)
                return vn, ve, _clip(-alt - self.d, 1.0), 0.0
            return 0.0, 0.0, p["MPC_LAND_SPEED"], 0.0
        if mode in _MANUAL_MODES:
            if self.t < self.sticks_until:  # pitch stick forward: 2 m/s along the heading
                return 2.0 * math.cos(self.yaw), 2.0 * math.sin(self.yaw), 0.0, 0.0
            return 0.0, 0.0, 0.0, 0.0
        return (*self._hold_velocity(self.hold_point), 0.0)  # HOLD and other auto modes

    def step(self, now: float) -> None:
        """Advance the pilot script, the mode logic and the kinematics to ``now``."""
        dt = min(max(now - self._t_phys, 0.0), 0.1)
        self._t_phys = now
        self.t = max(self.t, now)
        self._run_script()
        p = self.params
        # PX4 rules that change modes
        if self.mode == "OFFBOARD" and (
            self.last_sp is None or now - self.last_sp.t > p["COM_OF_LOSS_T"]
        ):
            act = _OBL_ACTION.get(int(p["COM_OBL_RC_ACT"]), "POSCTL")
            self.status("Failsafe: offboard setpoints lost", mavlink.MAV_SEVERITY_CRITICAL)
            self.set_mode(act, "offboard setpoint loss (COM_OF_LOSS_T)")
        if self.armed and self.in_air:
            self._check_geofence()
            self._check_datalink(now)
        if self.mode == "TAKEOFF" and self.d <= self.takeoff_d + 0.05:
            self.set_mode("HOLD", "takeoff complete")
        if self.mode == "RETURN_TO_LAUNCH":
            if self.rtl_phase == "climb" and -self.d >= p["RTL_RETURN_ALT"] - 0.1:
                self.rtl_phase = "return"
            elif self.rtl_phase == "return" and math.hypot(self.n, self.e) < 0.5:
                self.rtl_phase = "land"
        # kinematics
        if (self.vn, self.ve) != self._v_out:  # set from outside (a reset, a crash)
            self._v_fast = self._v_slow = self._v_out = (self.vn, self.ve)
            self._targets.clear()  # the response starts afresh
        vn_t, ve_t, vd_t, yr_t = self._delayed(now, self._target())
        vn_t, ve_t = _clip_xy(vn_t, ve_t, p["MPC_XY_VEL_MAX"])
        vd_t = max(-p["MPC_Z_VEL_MAX_UP"], min(p["MPC_Z_VEL_MAX_DN"], vd_t))
        a = 1.0 - math.exp(-dt / self.tau_s) if self.tau_s > 0 else 1.0
        self._horizontal(vn_t, ve_t, a, dt)
        self.vd += a * (vd_t - self.vd)
        self.yaw_rate += (1.0 - math.exp(-dt / 0.15)) * (yr_t - self.yaw_rate)
        self.n += self.vn * dt
        self.e += self.ve * dt
        self.d += self.vd * dt
        self.yaw = _wrap_pi(self.yaw + self.yaw_rate * dt)
        if self.d >= 0.0:  # the ground
            self.d = 0.0
            self.vd = min(self.vd, 0.0)
            if self.vd >= 0.0:  # resting on the ground: no sliding
                self.vn = self.ve = 0.0
            if self.ground_since is None:
                self.ground_since = now
        else:
            if self.ground_since is not None and self.armed:
                self.events.setdefault("airborne", now)
            self.ground_since = None
        landing = self.mode == "LAND" or (
            self.mode == "RETURN_TO_LAUNCH" and self.rtl_phase == "land"
        )
        if (
            self.armed
            and landing
            and self.ground_since is not None
            and now - self.ground_since >= p["COM_DISARM_LAND"]
        ):
            self.set_armed(False, "auto disarm after landing")

    def _horizontal(self, vn_t: float, ve_t: float, a: float, dt: float) -> None:
        """One step of the horizontal velocity: ``1 − slow_frac`` of it lags the target with
        ``tau_s``, ``slow_frac`` with ``slow_tau_s``; the change is limited to
        ``max_acc_m_s2``."""
        f = self.slow_frac
        fn, fe = self._v_fast
        fn, fe = fn + a * (vn_t - fn), fe + a * (ve_t - fe)
        sn, se = self._v_slow
        if f > 0:
            b = 1.0 - math.exp(-dt / self.slow_tau_s)
            sn, se = sn + b * (vn_t - sn), se + b * (ve_t - se)
        dvn, dve = (1 - f) * fn + f * sn - self.vn, (1 - f) * fe + f * se - self.ve
        if self.max_acc_m_s2 > 0:
            lim = self.max_acc_m_s2 * dt
            k = math.hypot(dvn, dve)
            if k > lim:  # scale both parts' changes alike
                k = lim / k
                fn, fe = (
                    self._v_fast[0] + k * (fn - self._v_fast[0]),
                    self._v_fast[1] + k * (fe - self._v_fast[1]),
                )
                sn, se = (
                    self._v_slow[0] + k * (sn - self._v_slow[0]),
                    self._v_slow[1] + k * (se - self._v_slow[1]),
                )
                dvn, dve = dvn * k, dve * k
        self._v_fast, self._v_slow = (fn, fe), (sn, se)
        self.vn += dvn
        self.ve += dve
        self._v_out = (self.vn, self.ve)

    def _delayed(self, now: float, target: tuple[float, float, float, float]):
        """The target as it was ``delay_s`` ago (linear between physics steps)."""
        if self.delay_s <= 0:
            return target
        hist = self._targets
        hist.append((now, target))
        t_q = now - self.delay_s
        while len(hist) >= 2 and hist[1][0] <= t_q:
            hist.popleft()
        t_a, a = hist[0]
        if t_q <= t_a or len(hist) < 2:
            return a
        t_b, b = hist[1]
        w = (t_q - t_a) / (t_b - t_a) if t_b > t_a else 1.0
        return tuple(x + w * (y - x) for x, y in zip(a, b))

    def _check_geofence(self) -> None:
        p = self.params
        hor = p["GF_MAX_HOR_DIST"] > 0 and math.hypot(self.n, self.e) > p["GF_MAX_HOR_DIST"]
        ver = p["GF_MAX_VER_DIST"] > 0 and -self.d > p["GF_MAX_VER_DIST"]
        if not (hor or ver):
            self.gf_breached = False
            return
        if self.gf_breached:
            return
        self.gf_breached = True
        self.status("Geofence violated", mavlink.MAV_SEVERITY_CRITICAL)
        act = _GF_ACTION.get(int(p["GF_ACTION"]))
        if act:
            self.set_mode(act, "geofence breach (GF_ACTION)")

    def _check_datalink(self, now: float) -> None:
        act = _DLL_ACTION.get(int(self.params["NAV_DLL_ACT"]))
        if act is None or self.gcs_heartbeat_t is None:
            return
        lost = now - self.gcs_heartbeat_t > self.params["COM_DL_LOSS_T"]
        if lost and not self.dll_triggered:
            self.dll_triggered = True
            self.status("Failsafe: data link lost", mavlink.MAV_SEVERITY_CRITICAL)
            self.set_mode(act, "data link loss (NAV_DLL_ACT)")
        elif not lost:
            self.dll_triggered = False

    # -- MAVLink in -----------------------------------------------------------------------------
    def handle(self, msg, now: float) -> list:
        """Apply one received message at time ``now``; return the replies to send."""
        self.t = max(self.t, now)
        name = msg.get_type()
        self.received[name] = self.received.get(name, 0) + 1
        out: list = []
        if name == "HEARTBEAT":
            if msg.type != mavlink.MAV_TYPE_GCS and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                return out
            self.gcs_heartbeat_t = now
        elif name == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(msg, now)
        elif name in ("COMMAND_LONG", "COMMAND_INT"):
            out.extend(self._on_command(msg))
        elif name == "SET_MODE":
            mode = mode_from_custom(msg.custom_mode)
            if mode is not None:
                self._request_mode(mode, "SET_MODE")
        elif name == "PARAM_REQUEST_READ":
            key = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
            names = list(self.params)
            if 0 <= msg.param_index < len(names) and not key:
                key = names[msg.param_index]
            if key in self.params:
                out.append(self._param_value(key))
        elif name == "PARAM_REQUEST_LIST":
            out.extend(self._param_value(k) for k in self.params)
        elif name == "PARAM_SET":
            key = msg.param_id.rstrip("\x00")
            if key in self.params and math.isfinite(msg.param_value):
                self.params[key] = float(msg.param_value)
                out.append(self._param_value(key))
        elif name == "TIMESYNC" and msg.tc1 == 0:
            out.append(mavlink.MAVLink_timesync_message(int(now * 1e9), msg.ts1))
        elif name == "PING" and msg.target_system == 0:
            out.append(mavlink.MAVLink_ping_message(msg.time_usec, msg.seq, 0, 0))
        return out

    def _on_setpoint(self, msg, now: float) -> None:
        sp = Setpoint(
            t=now,
            frame=msg.coordinate_frame,
            type_mask=msg.type_mask,
            x=msg.x,
            y=msg.y,
            z=msg.z,
            vx=msg.vx,
            vy=msg.vy,
            vz=msg.vz,
            yaw=msg.yaw,
            yaw_rate=msg.yaw_rate,
            sysid=msg.get_srcSystem(),
        )
        values = (sp.x, sp.y, sp.z, sp.vx, sp.vy, sp.vz, sp.yaw, sp.yaw_rate)
        used = [not sp.type_mask & b for b in (1, 2, 4, 8, 16, 32, _TYPE_YAW, _TYPE_YAW_RATE)]
        if any(u and not math.isfinite(v) for u, v in zip(used, values)):
            self.status("Offboard: rejected non-finite setpoint", mavlink.MAV_SEVERITY_WARNING)
            return
        if self.last_sp is None or now - self.last_sp.t > 0.5:
            self.stream_since = now
        self.last_sp = sp
        self.setpoints.append(sp)
        self.setpoint_count += 1

    def _request_mode(self, mode: str, source: str) -> int:
        if mode == "OFFBOARD" and not self.offboard_available(self.t):
            self.status(
                "Switching to Offboard is currently not available", mavlink.MAV_SEVERITY_CRITICAL
            )
            return mavlink.MAV_RESULT_DENIED
        if mode in ("TAKEOFF", "LAND", "RETURN_TO_LAUNCH") and not self.armed:
            return mavlink.MAV_RESULT_DENIED
        if mode == "TAKEOFF":
            self.takeoff_d = -abs(self.params["MIS_TAKEOFF_ALT"])
        if mode == "OFFBOARD":
            self.rc_override = False
        self.set_mode(mode, source)
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_command(self, msg) -> list:
        c = msg.command
        p1, p2, p3 = msg.param1, msg.param2, msg.param3
        extra: list = []
        if c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p1 >= 0.5:
                self.set_armed(True, "command")
                result = mavlink.MAV_RESULT_ACCEPTED
            elif self.in_air and int(p2) != 21196:
                result = mavlink.MAV_RESULT_DENIED
            else:
                self.set_armed(False, "command")
                result = mavlink.MAV_RESULT_ACCEPTED
        elif c == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(p1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                result = mavlink.MAV_RESULT_UNSUPPORTED
            else:
                mode = mode_from_custom((int(p2) << 16) | (int(p3) << 24))
                result = (
                    self._request_mode(mode, "DO_SET_MODE")
                    if mode
                    else mavlink.MAV_RESULT_UNSUPPORTED
                )
        elif c == mavlink.MAV_CMD_NAV_TAKEOFF:
            if not self.armed:
                result = mavlink.MAV_RESULT_DENIED
            else:
                alt = self.params["MIS_TAKEOFF_ALT"]
                p7 = msg.param7 if msg.get_type() == "COMMAND_LONG" else msg.z
                if math.isfinite(p7) and p7 > self.home[2]:
                    alt = p7 - self.home[2]
                self.takeoff_d = -abs(alt)
                self.set_mode("TAKEOFF", "NAV_TAKEOFF")
                result = mavlink.MAV_RESULT_ACCEPTED
        elif c == mavlink.MAV_CMD_NAV_LAND:
            result = self._request_mode("LAND", "NAV_LAND")
        elif c == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = self._request_mode("RETURN_TO_LAUNCH", "NAV_RETURN_TO_LAUNCH")
        elif c in (
            mavlink.MAV_CMD_REQUEST_MESSAGE,
            mavlink.MAV_CMD_GET_HOME_POSITION,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        ):
            if c == mavlink.MAV_CMD_GET_HOME_POSITION:
                want = mavlink.MAVLINK_MSG_ID_HOME_POSITION
            elif c == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                want = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            else:
                want = int(p1)
            reply = self._message_by_id(want)
            if reply is None:
                result = mavlink.MAV_RESULT_UNSUPPORTED
            else:
                extra.append(reply)
                result = mavlink.MAV_RESULT_ACCEPTED
        elif c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = mavlink.MAV_RESULT_ACCEPTED
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        ack = mavlink.MAVLink_command_ack_message(
            c, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        return [ack, *extra]

    def _param_value(self, key: str):
        names = list(self.params)
        return mavlink.MAVLink_param_value_message(
            key.encode(),
            self.params[key],
            mavlink.MAV_PARAM_TYPE_REAL32,
            len(names),
            names.index(key),
        )

    # -- MAVLink out ----------------------------------------------------------------------------
    def _boot_ms(self) -> int:
        return int((self.t - self.t_start) * 1000) & 0xFFFFFFFF

    def _heartbeat(self):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        state = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR,
            mavlink.MAV_AUTOPILOT_PX4,
            base,
            custom_mode(self.mode),
            state,
            3,
        )

    def _latlon(self) -> tuple[int, int, int]:
        lat0, lon0, alt0 = self.home
        lat = lat0 + math.degrees(self.n / _EARTH_R)
        lon = lon0 + math.degrees(self.e / (_EARTH_R * math.cos(math.radians(lat0))))
        return int(lat * 1e7), int(lon * 1e7), int((alt0 - self.d) * 1000)

    def _message_by_id(self, msg_id: int):
        factories: dict[int, Callable[[], object]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: lambda: self._make("SYS_STATUS"),
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: lambda: self._make("HOME_POSITION"),
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: lambda: self._make("EXTENDED_SYS_STATE"),
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }
        f = factories.get(msg_id)
        return f() if f else None

    def _autopilot_version(self):
        caps = (
            mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        )
        v = (1 << 24) | (15 << 16) | (0 << 8) | 255  # "1.15.0 release"
        return mavlink.MAVLink_autopilot_version_message(
            caps, v, v, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x4650584A
        )

    def _make(self, name: str):
        ms = self._boot_ms()
        if name == "HEARTBEAT":
            return self._heartbeat()
        if name == "SYS_STATUS":
            return mavlink.MAVLink_sys_status_message(
                _SENSORS, _SENSORS, _SENSORS, 250, 16200, 500, 80, 0, 0, 0, 0, 0, 0
            )
        if name == "HOME_POSITION":
            lat, lon = int(self.home[0] * 1e7), int(self.home[1] * 1e7)
            alt = int(self.home[2] * 1e3)
            return mavlink.MAVLink_home_position_message(
                lat,
                lon,
                alt,
                0.0,
                0.0,
                0.0,
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                int((self.t - self.t_start) * 1e6),
            )
        if name == "EXTENDED_SYS_STATE":
            return mavlink.MAVLink_extended_sys_state_message(
                mavlink.MAV_VTOL_STATE_UNDEFINED, self.landed_state()
            )
        if name == "LOCAL_POSITION_NED":
            return mavlink.MAVLink_local_position_ned_message(
                ms, self.n, self.e, self.d, self.vn, self.ve, self.vd
            )
        if name == "ATTITUDE":
            return mavlink.MAVLink_attitude_message(ms, 0.0, 0.0, self.yaw, 0.0, 0.0, self.yaw_rate)
        if name == "ATTITUDE_QUATERNION":
            h = self.yaw / 2.0
            return mavlink.MAVLink_attitude_quaternion_message(
                ms, math.cos(h), 0.0, 0.0, math.sin(h), 0.0, 0.0, self.yaw_rate
            )
        if name == "GLOBAL_POSITION_INT":
            lat, lon, alt = self._latlon()
            hdg = int(math.degrees(self.yaw) % 360.0 * 100)
            return mavlink.MAVLink_global_position_int_message(
                ms,
                lat,
                lon,
                alt,
                int(-self.d * 1000),
                int(self.vn * 100),
                int(self.ve * 100),
                int(self.vd * 100),
                hdg,
            )
        if name == "GPS_RAW_INT":
            lat, lon, alt = self._latlon()
            return mavlink.MAVLink_gps_raw_int_message(
                int((self.t - self.t_start) * 1e6),
                3,
                lat,
                lon,
                alt,
                80,
                120,
                int(math.hypot(self.vn, self.ve) * 100),
                0,
                14,
            )
        if name == "RC_CHANNELS":
            deflected = self.t < self.sticks_until
            sw = {"OFFBOARD": 1900, "POSCTL": 1100}.get(self.mode, 1500)
            ch = [1500, 1100 if deflected else 1500, 1500, 1500, sw] + [1500] * 13
            return mavlink.MAVLink_rc_channels_message(ms, 8, *ch, 200)
        if name == "BATTERY_STATUS":
            return mavlink.MAVLink_battery_status_message(
                0,
                mavlink.MAV_BATTERY_FUNCTION_ALL,
                mavlink.MAV_BATTERY_TYPE_LIPO,
                2500,
                [4050] * 4 + [65535] * 6,
                500,
                -1,
                -1,
                80,
            )
        raise KeyError(name)

    def due_messages(self, now: float) -> list:
        """Telemetry due at ``now`` plus anything produced out of band since the last call."""
        out, self._out = self._out, []
        for name, hz in self.rates_hz.items():
            nxt = self._next.get(name, now)
            if now >= nxt:
                out.append(self._make(name))
                self._next[name] = max(nxt + 1.0 / hz, now)
        return out


# --- the UDP vehicle --------------------------------------------------------------------------
class VirtualPX4:
    """A :class:`Px4Model` on a UDP socket, run by a background thread at ``physics_hz``.

    ``port``/``host`` is where the client listens (PX4 SITL convention: the vehicle sends to
    127.0.0.1:14540). Accessors return consistent snapshots; they are safe from any thread.
    """

    def __init__(
        self,
        port: int,
        host: str = "127.0.0.1",
        *,
        script: str | Iterable[PilotStep] = (),
        yaw_deg: float = 0.0,
        ned: tuple[float, float, float] = (0.0, 0.0, 0.0),
        params: dict[str, float] | None = None,
        tau_s: float = 0.3,
        delay_s: float = 0.0,
        max_acc_m_s2: float = 0.0,
        slow_tau_s: float = 0.0,
        slow_frac: float = 0.0,
        offboard_min_stream_s: float = 1.0,
        physics_hz: float = 50.0,
        sysid: int = 1,
        compid: int = 1,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not 0 < int(port) < 65536:
            raise ValueError(f"port must be 1..65535, got {port}")
        steps = parse_script(script) if isinstance(script, str) else list(script)
        self.target = (host, int(port))
        self.clock = clock
        self.physics_hz = float(physics_hz)
        self.model = Px4Model(
            now=clock(),
            script=steps,
            yaw_deg=yaw_deg,
            ned=ned,
            params=params,
            tau_s=tau_s,
            delay_s=delay_s,
            max_acc_m_s2=max_acc_m_s2,
            slow_tau_s=slow_tau_s,
            slow_frac=slow_frac,
            offboard_min_stream_s=offboard_min_stream_s,
        )
        self._mav_out = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._mav_in = mavlink.MAVLink(None)
        self._mav_in.robust_parsing = True
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self.sent_count = 0

    # lifecycle
    def start(self) -> VirtualPX4:
        """Open the socket and start the vehicle thread (the pilot script's clock starts now)."""
        if self._thread is not None:
            return self
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("0.0.0.0", 0))
        self._sock.setblocking(False)
        with self._lock:
            now = self.clock()
            self.model.t_start = self.model.t = self.model._t_phys = now
            self.model.events["start"] = now
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="virtual-px4", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close the socket (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> VirtualPX4:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def local_port(self) -> int:
        """The vehicle's own UDP port (where the client's replies arrive)."""
        return self._sock.getsockname()[1] if self._sock else 0

    # accessors
    def snapshot(self) -> Snapshot:
        with self._lock:
            return self.model.snapshot()

    def pose(self) -> tuple[float, float, float, float]:
        """(north, east, down, yaw_deg) in local NED; yaw clockwise from north."""
        s = self.snapshot()
        return s.north, s.east, s.down, s.yaw_deg

    def velocity(self) -> tuple[float, float, float]:
        s = self.snapshot()
        return s.vn, s.ve, s.vd

    @property
    def mode(self) -> str:
        return self.snapshot().mode

    @property
    def armed(self) -> bool:
        return self.snapshot().armed

    @property
    def in_air(self) -> bool:
        return self.snapshot().in_air

    def setpoints(self, since: float | None = None) -> list[Setpoint]:
        """Received setpoints (receive-time stamped), optionally only those after ``since``."""
        with self._lock:
            sps = list(self.model.setpoints)
        return sps if since is None else [s for s in sps if s.t > since]

    def mode_log(self) -> list[ModeChange]:
        with self._lock:
            return list(self.model.mode_log)

    def statustexts(self) -> list[tuple[float, str]]:
        with self._lock:
            return list(self.model.statustexts)

    def received_counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self.model.received)

    # control
    def pilot(self, action: str, arg: str | None = None) -> str:
        """Do a pilot action now (same actions as the script)."""
        with self._lock:
            return self.model.pilot(action, arg)

    def run_script(self, script: str | Iterable[PilotStep]) -> None:
        """Replace the pilot script and start it now (its ``start`` anchor is now; events
        already seen — armed, airborne, offboard — keep their times)."""
        steps = parse_script(script) if isinstance(script, str) else list(script)
        with self._lock:
            m = self.model
            m.script = steps
            m._done_steps = set()
            m.events["start"] = self.clock()

    def set_link(self, up: bool) -> None:
        """Drop (False) or restore (True) the MAVLink link in both directions."""
        with self._lock:
            self.model.link_up = bool(up)

    def set_param(self, name: str, value: float) -> None:
        with self._lock:
            if name not in self.model.params:
                raise ValueError(f"unknown parameter {name!r}")
            self.model.params[name] = float(value)

    def set_pose(self, north: float, east: float, down: float, yaw_deg: float | None = None):
        """Teleport (for SITL resets); velocities are zeroed."""
        with self._lock:
            m = self.model
            m.n, m.e, m.d = float(north), float(east), float(down)
            m.vn = m.ve = m.vd = 0.0
            if yaw_deg is not None:
                m.yaw = _wrap_pi(math.radians(yaw_deg))

    # the thread
    def _send(self, msgs: list) -> None:
        if not msgs or self._sock is None:
            return
        for msg in msgs:
            try:
                self._sock.sendto(msg.pack(self._mav_out), self.target)
                self.sent_count += 1
            except OSError:
                pass  # nobody listening yet (ECONNREFUSED on loopback) — like a radio link

    def _run(self) -> None:
        period = 1.0 / self.physics_hz
        next_tick = self.clock()
        sock = self._sock
        assert sock is not None
        while not self._stop.is_set():
            timeout = max(0.0, next_tick - self.clock())
            try:
                ready, _, _ = select.select([sock], [], [], timeout)
            except (OSError, ValueError):
                break
            if ready:
                self._receive(sock)
            now = self.clock()
            if now >= next_tick:
                next_tick = max(next_tick + period, now - period)
                with self._lock:
                    self.model.step(now)
                    msgs = self.model.due_messages(now)
                    up = self.model.link_up
                if up:
                    self._send(msgs)

    def _receive(self, sock: socket.socket) -> None:
        for _ in range(64):
            try:
                data, _addr = sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            now = self.clock()
            with self._lock:
                if not self.model.link_up:
                    continue
                try:
                    msgs = self._mav_in.parse_buffer(data) or []
                except mavlink.MAVError:
                    continue
                replies: list = []
                for m in msgs:
                    if m.get_type() == "BAD_DATA":
                        continue
                    replies.extend(self.model.handle(m, now))
                replies.extend(self.model._out)
                self.model._out = []
            self._send(replies)


# --- control port (JSON over UDP), for a vehicle in another process -----------------------------
class Px4Control:
    """Client of a ``python -m forestsim.sitl.px4`` process's control port.

    Requests are JSON datagrams; every call returns the decoded JSON reply or raises
    ``TimeoutError``/``RuntimeError`` naming the problem.
    """

    def __init__(self, port: int, host: str = "127.0.0.1", timeout_s: float = 2.0) -> None:
        self.addr = (host, int(port))
        self.timeout_s = timeout_s
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.settimeout(timeout_s)
        self._seq = 0

    def call(self, cmd: str, **kw: object) -> dict:
        self._seq += 1
        req = {"cmd": cmd, "id": self._seq, **kw}
        self._sock.sendto(json.dumps(req).encode(), self.addr)
        deadline = time.monotonic() + self.timeout_s
        while True:
            self._sock.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                data, _ = self._sock.recvfrom(1 << 20)
            except TimeoutError:
                raise TimeoutError(
                    f"virtual PX4 control port {self.addr} did not answer {cmd!r}"
                ) from None
            reply = json.loads(data)
            if reply.get("id") != self._seq:
                continue  # a late answer to an earlier, timed-out request
            if "error" in reply:
                raise RuntimeError(f"virtual PX4 refused {cmd!r}: {reply['error']}")
            return reply

    def snapshot(self) -> dict:
        return self.call("snapshot")["snapshot"]

    def pilot(self, action: str, arg: str | None = None) -> str:
        return self.call("pilot", action=action, arg=arg)["result"]

    def set_link(self, up: bool) -> None:
        self.call("link", up=up)

    def set_param(self, name: str, value: float) -> None:
        self.call("param", name=name, value=value)

    def setpoints(self, since: float | None = None, limit: int = 1000) -> dict:
        """``{"count": total, "now": vehicle clock, "setpoints": [last <= limit as dicts]}``."""
        return self.call("setpoints", since=since, limit=limit)

    def modes(self) -> list[dict]:
        return self.call("modes")["modes"]

    def close(self) -> None:
        self._sock.close()


class Px4Process:
    """A ``python -m forestsim.sitl.px4`` child process (for tests and the SITL runner).

    ``Px4Process(port, script=...)`` starts it and waits for its ``ready`` line; ``.control``
    is a :class:`Px4Control`; :meth:`stop` (also on context exit) terminates and reaps it.
    """

    def __init__(
        self,
        port: int,
        *,
        script: str = "",
        params: dict[str, float] | None = None,
        yaw_deg: float = 0.0,
        tau_s: float = 0.3,
        delay_s: float = 0.0,
        max_acc_m_s2: float = 0.0,
        slow_tau_s: float = 0.0,
        slow_frac: float = 0.0,
        startup_timeout_s: float = 15.0,
        python: str = sys.executable,
    ) -> None:
        import subprocess

        cmd = [
            python,
            "-m",
            "forestsim.sitl.px4",
            "--port",
            str(port),
            "--control-port",
            "0",
            "--yaw-deg",
            repr(float(yaw_deg)),
            "--tau",
            repr(float(tau_s)),
            "--delay",
            repr(float(delay_s)),
            "--max-acc",
            repr(float(max_acc_m_s2)),
            "--slow-tau",
            repr(float(slow_tau_s)),
            "--slow-frac",
            repr(float(slow_frac)),
        ]
        if script:
            cmd += ["--script", script]
        for k, v in (params or {}).items():
            cmd += ["--param", f"{k}={float(v)!r}"]
        self.port = int(port)
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ready: dict = {}
        result: list[str] = []
        reader = threading.Thread(
            target=lambda: result.append(self.proc.stdout.readline()), daemon=True
        )
        reader.start()
        reader.join(startup_timeout_s)
        if result and result[0].strip():
            with contextlib.suppress(json.JSONDecodeError):
                ready = json.loads(result[0])
        if ready.get("event") != "ready":
            err = ""
            self.stop()
            with contextlib.suppress(Exception):
                err = self.proc.stderr.read()[-2000:]
            raise RuntimeError(f"virtual PX4 process did not start: {err or result!r}")
        self.control = Px4Control(int(ready["control_port"]))

    def stop(self) -> int | None:
        """Terminate (SIGTERM, then SIGKILL after 3 s) and reap; returns the exit code."""
        import subprocess

        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(3.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(3.0)
        if hasattr(self, "control"):
            self.control.close()
        for f in (self.proc.stdout, self.proc.stderr):
            with contextlib.suppress(Exception):
                f.close()
        return self.proc.returncode

    def __enter__(self) -> Px4Process:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _serve_control(vehicle: VirtualPX4, sock: socket.socket, stop: threading.Event) -> None:
    while not stop.is_set():
        try:
            ready, _, _ = select.select([sock], [], [], 0.2)
        except (OSError, ValueError):
            return
        if not ready:
            continue
        try:
            data, addr = sock.recvfrom(65536)
        except OSError:
            continue
        try:
            req = json.loads(data)
            reply = {"id": req.get("id"), **_control_reply(vehicle, req, stop)}
        except Exception as exc:  # a bad request must not kill the vehicle
            reply = {"id": None, "error": f"{type(exc).__name__}: {exc}"}
            with contextlib.suppress(Exception):
                reply["id"] = json.loads(data).get("id")
        with contextlib.suppress(OSError):
            sock.sendto(json.dumps(reply).encode(), addr)


def _control_reply(vehicle: VirtualPX4, req: dict, stop: threading.Event) -> dict:
    cmd = req.get("cmd")
    if cmd == "snapshot":
        return {"snapshot": asdict(vehicle.snapshot())}
    if cmd == "pilot":
        return {"result": vehicle.pilot(str(req["action"]), req.get("arg"))}
    if cmd == "link":
        vehicle.set_link(bool(req["up"]))
        return {"result": "ok"}
    if cmd == "param":
        vehicle.set_param(str(req["name"]), float(req["value"]))
        return {"result": "ok"}
    if cmd == "setpoints":
        sps = vehicle.setpoints(req.get("since"))
        limit = int(req.get("limit", 1000))
        return {
            "count": vehicle.snapshot().setpoint_count,
            "now": vehicle.clock(),
            "matched": len(sps),
            "setpoints": [asdict(s) for s in sps[-limit:]] if limit > 0 else [],
        }
    if cmd == "modes":
        return {"modes": [asdict(m) for m in vehicle.mode_log()]}
    if cmd == "statustexts":
        return {"statustexts": vehicle.statustexts()}
    if cmd == "received":
        return {"received": vehicle.received_counts()}
    if cmd == "stop":
        stop.set()
        return {"result": "stopping"}
    return {"error": f"unknown command {cmd!r}"}


def main(argv: list[str] | None = None) -> int:
    """``python -m forestsim.sitl.px4``: run a virtual PX4 until SIGINT/SIGTERM or --duration."""
    ap = argparse.ArgumentParser(
        prog="python -m forestsim.sitl.px4", description="A virtual PX4 multicopter (MAVLink/UDP)."
    )
    ap.add_argument("--port", type=int, default=14540, help="UDP port the client listens on")
    ap.add_argument("--host", default="127.0.0.1", help="host the client listens on")
    ap.add_argument("--script", default="", help='pilot script, e.g. "arm@0.5,takeoff@1"')
    ap.add_argument(
        "--control-port",
        type=int,
        default=None,
        help="JSON control port on 127.0.0.1 (0 = pick a free one)",
    )
    ap.add_argument("--yaw-deg", type=float, default=0.0, help="initial heading, CW from north")
    ap.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set a PX4 parameter (repeatable)",
    )
    ap.add_argument("--tau", type=float, default=0.3, help="velocity lag time constant, s")
    ap.add_argument("--delay", type=float, default=0.0, help="velocity response delay, s")
    ap.add_argument(
        "--max-acc", type=float, default=0.0, help="horizontal acceleration limit, m/s² (0: none)"
    )
    ap.add_argument(
        "--slow-tau", type=float, default=0.0, help="slow part of the horizontal lag, s (0: none)"
    )
    ap.add_argument(
        "--slow-frac", type=float, default=0.0, help="fraction of the response that is slow"
    )
    ap.add_argument(
        "--response",
        choices=("sih", "sih-stock"),
        default=None,
        help="PX4 SITL SIH's fitted response (PX4_SIH_RESPONSE / PX4_SIH_STOCK_RESPONSE) "
        "instead of the above",
    )
    ap.add_argument("--duration", type=float, default=0.0, help="exit after this many s (0 = run)")
    args = ap.parse_args(argv)
    params: dict[str, float] = {}
    for item in args.param:
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            params[name.strip()] = float(value)
        except ValueError:
            print(f"error: --param {item!r}: expected NAME=NUMBER", file=sys.stderr)
            return 2
    try:
        vehicle = VirtualPX4(
            args.port,
            args.host,
            script=args.script,
            yaw_deg=args.yaw_deg,
            params=params,
            **(
                {"sih": PX4_SIH_RESPONSE, "sih-stock": PX4_SIH_STOCK_RESPONSE}[args.response]
                if args.response
                else {
                    "tau_s": args.tau,
                    "delay_s": args.delay,
                    "max_acc_m_s2": args.max_acc,
                    "slow_tau_s": args.slow_tau,
                    "slow_frac": args.slow_frac,
                }
            ),
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    ctl_sock = None
    ctl_thread = None
    vehicle.start()
    try:
        if args.control_port is not None:
            ctl_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            ctl_sock.bind(("127.0.0.1", args.control_port))
            ctl_thread = threading.Thread(
                target=_serve_control, args=(vehicle, ctl_sock, stop), daemon=True
            )
            ctl_thread.start()
        print(
            json.dumps(
                {
                    "event": "ready",
                    "port": args.port,
                    "local_port": vehicle.local_port,
                    "control_port": ctl_sock.getsockname()[1] if ctl_sock else None,
                }
            ),
            flush=True,
        )
        deadline = time.monotonic() + args.duration if args.duration > 0 else math.inf
        while not stop.is_set() and time.monotonic() < deadline:
            stop.wait(0.2)
    finally:
        stop.set()
        vehicle.stop()
        if ctl_thread is not None:
            ctl_thread.join(timeout=1.0)
        if ctl_sock is not None:
            ctl_sock.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
