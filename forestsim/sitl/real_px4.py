"""A real PX4 (SITL, SIH quadrotor) as the SITL world's vehicle, behind the virtual PX4's interface.

Why: the virtual PX4 (:mod:`forestsim.sitl.px4`) is fast and exact, and that is what hid the
real autopilot's behaviour — its take-off detector, its estimator, its velocity loop. This
module starts PX4's own flight stack (``bin/px4`` of a ``make px4_sitl_default`` build, the SIH
simulator, headless) as a child process, and gives the world the same handful of calls it uses
on :class:`~forestsim.sitl.world.ForestPX4`: ``pose``, ``snapshot``, ``setpoints``,
``mode_log``, ``received_counts``, ``pilot``, ``run_script``, ``set_link``, ``crash``.

Three links, per PX4 instance *N* (ports as in PX4's ``px4-rc.mavlink``):

* **ground truth** — the ground station asks for ``HIL_STATE_QUATERNION`` (PX4's
  ``*_groundtruth`` topics, i.e. SIH's true state) at 50 Hz. :meth:`RealPX4.pose` is that
  pose, extrapolated with its velocity to the moment asked: the LiDAR is cast and collisions
  are judged on the truth, never on PX4's estimate (which wanders with SIH's GPS noise).
  The forest frame's origin is the true start point; north is forest +x.
* **the pilot** — a ground station (MAVLink, UDP 18570+N): heartbeats, a virtual RC as
  ``MANUAL_CONTROL`` at 20 Hz (PX4 needs manual-control input for POSCTL and for stick
  override, ``COM_RC_IN_MODE`` = 1), commands for arm / take-off / mode switches, the state
  PX4 reports (mode, armed, landed state, estimate) and its status texts.
* **the daemon's link** — PX4 sends its onboard (offboard API) link to UDP 14540+N and
  listens on 14580+N. A relay owns 14540+N and forwards both ways to the port flightd
  listens on, which lets the world log every setpoint flightd sends (receive-stamped, as the
  virtual PX4 does) and drop the link on demand (:meth:`RealPX4.set_link`).

Parameters go in through PX4's ``PX4_PARAM_<NAME>`` environment overrides (read by its
``rcS`` after the airframe), so they hold from the first boot message. :data:`SITL_PARAMS` are
the ones a test without a real radio and pilot needs; :data:`EKF2_MATCHED` sets EKF2's
inertial noise to what SIH's sensors produce (with stock values SIH's velocity estimate is off
by 0.14–0.50 m/s and its heading by up to 21°).
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from flightd.frames import ned_velocity_to_body_flu
from forestsim.sitl.px4 import (
    MODES,
    ModeChange,
    PilotStep,
    Setpoint,
    Snapshot,
    custom_mode,
    mode_from_custom,
    parse_script,
    retry_step,
)

__all__ = [
    "EKF2_MATCHED",
    "PX4_DIR_ENV",
    "SITL_PARAMS",
    "Px4SitlError",
    "RealPX4",
    "die_with_parent",
    "find_px4",
    "instance_ports",
    "stop_process_group",
    "udp_free",
]

#: Environment variable naming a PX4 SITL build: a directory holding ``bin/px4`` and ``etc/``.
PX4_DIR_ENV = "PX4_SITL_DIR"

#: What a SITL flight without a radio or a real pilot needs (see ``px4/sitl_sih.params``).
SITL_PARAMS: dict[str, float] = {
    "COM_RC_IN_MODE": 1,  # manual control from MAVLink only: the ground station's virtual RC
    "NAV_DLL_ACT": 0,  # no failsafe on ground-station loss
    "COM_RCL_EXCEPT": 6,  # ignore manual-control loss in auto and offboard modes
    "COM_RC_OVERRIDE": 3,  # sticks take over from auto modes and from OFFBOARD
    "COM_OF_LOSS_T": 1.0,  # offboard setpoint loss timeout, s
    "COM_OBL_RC_ACT": 0,  # after offboard loss: Position mode
    # The SIH airframe's linear drag (SIH_KDV 1 /s) against PX4's stock velocity gains
    # (P 1.8, I 0.4) leaves a third of a velocity step to a 7 s integral: measured, the
    # first-order fit is a 1.1 s lag. P 3.0 / I 1.5 track it as a 0.4 s lag, 1-3 % overshoot
    # (tools/fit_px4_response.py) — the velocity loop tuning a builder does for an airframe.
    "MPC_XY_VEL_P_ACC": 3.0,
    "MPC_XY_VEL_I_ACC": 1.5,
}
#: EKF2's inertial-sensor noise matched to SIH's simulated IMU.
EKF2_MATCHED: dict[str, float] = {"EKF2_ACC_NOISE": 1.0, "EKF2_GYR_NOISE": 0.1}

_R_EARTH = 6378137.0
_GCS_SYSID = 255
_GCS_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER
_STICK = 600  # MANUAL_CONTROL units of a stick override (PX4's COM_RC_STICK_OV is 30 %)
_LANDED = {
    mavlink.MAV_LANDED_STATE_UNDEFINED: "UNKNOWN",
    mavlink.MAV_LANDED_STATE_ON_GROUND: "ON_GROUND",
    mavlink.MAV_LANDED_STATE_IN_AIR: "IN_AIR",
    mavlink.MAV_LANDED_STATE_TAKEOFF: "TAKING_OFF",
    mavlink.MAV_LANDED_STATE_LANDING: "LANDING",
}


class Px4SitlError(RuntimeError):
    """PX4 SITL missing, failing to boot, or its ports taken; the message says which."""


def find_px4(path: str | os.PathLike | None = None) -> Path:
    """The PX4 SITL directory (``bin/px4`` + ``etc/``): ``path``, else ``$PX4_SITL_DIR``."""
    where = path if path else os.environ.get(PX4_DIR_ENV)
    if not where:
        raise Px4SitlError(f"no PX4 SITL given: set {PX4_DIR_ENV} or pass --px4-dir to the "
                           "directory of a `make px4_sitl_default` build (holding bin/px4 "
                           "and etc/)")
    d = Path(where).expanduser()
    source = "--px4-dir" if path else PX4_DIR_ENV
    if not (d / "bin" / "px4").is_file() or not os.access(d / "bin" / "px4", os.X_OK):
        raise Px4SitlError(f"{source}={d}: no executable bin/px4 there (expected the directory "
                           "of a `make px4_sitl_default` build, holding bin/px4 and etc/)")
    if not (d / "etc" / "init.d-posix" / "rcS").is_file():
        raise Px4SitlError(f"{source}={d}: no etc/init.d-posix/rcS there (PX4's ROMFS is "
                           "missing)")
    return d


def instance_ports(n: int) -> dict[str, int]:
    """The UDP ports PX4 instance ``n`` uses (its ``px4-rc.mavlink``)."""
    return {"offboard_remote": 14540 + n, "offboard_local": 14580 + n, "gcs": 18570 + n,
            "sih_remote": 19410 + n, "sih_local": 19450 + n, "payload": 14280 + n,
            "payload_remote": 14030 + n, "gimbal": 13030 + n, "gimbal_remote": 13280 + n}


def udp_free(port: int) -> bool:
    """Nobody has bound UDP ``port`` (a bind without address reuse succeeds)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


def _busy_ports(n: int) -> list[int]:
    return [p for p in instance_ports(n).values() if not udp_free(p)]


@dataclass
class _Truth:
    t: float = 0.0
    n: float = 0.0
    e: float = 0.0
    d: float = 0.0
    vn: float = 0.0
    ve: float = 0.0
    vd: float = 0.0
    yaw_deg: float = 0.0


class RealPX4:
    """PX4 SITL (SIH) as a child process, plus its ground station and the daemon-link relay.

    ``port``: the UDP port flightd listens on (``udpin://0.0.0.0:PORT``); the relay sends
    PX4's onboard link there. ``instance``: PX4's ``-i`` (None = the first of 0–9 whose ports
    are all free). ``params``: PX4 parameters set at boot, over :data:`SITL_PARAMS` and (with
    ``ekf2_matched``, else PX4's stock EKF2) :data:`EKF2_MATCHED`. ``yaw_deg`` must be 0: SIH starts
    facing north, which is the forest's +x.
    """

    def __init__(self, port: int, *, px4_dir: str | os.PathLike | None = None,
                 instance: int | None = None, params: dict[str, float] | None = None,
                 ekf2_matched: bool = True, script: str = "", yaw_deg: float = 0.0,
                 boot_timeout_s: float = 30.0, clock=time.monotonic) -> None:
        if yaw_deg:
            raise ValueError("the real PX4 (SIH) starts facing north; start_heading_deg must "
                             "be 0")
        self.px4_dir = find_px4(px4_dir)
        self.port = int(port)
        self.instance = instance
        self.params = {**SITL_PARAMS, **(EKF2_MATCHED if ekf2_matched else {}), **(params or {})}
        self.boot_timeout_s = float(boot_timeout_s)
        self.clock = clock
        self._script = parse_script(script) if script else []
        self._done: set[int] = set()
        self.events: dict[str, float] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.proc: subprocess.Popen | None = None
        self.workdir: Path | None = None
        self.log_path: Path | None = None
        self.sysid: int | None = None
        # what PX4 reports (ground station)
        self._mode = "UNKNOWN"
        self._armed = False
        self._landed = "UNKNOWN"
        self._est = (math.nan,) * 7  # n, e, d, vn, ve, vd, yaw (PX4's estimate)
        # in OFFBOARD: time, velocity error forward / left (PX4's heading), heading error (°)
        self._est_err: list[tuple[float, float, float, float]] = []
        self._truth: _Truth | None = None
        self._origin: tuple[float, float, float] | None = None  # lat, lon rad, alt m
        self._modes: list[ModeChange] = []
        self._texts: deque[tuple[float, str]] = deque(maxlen=500)
        self._acks: dict[int, tuple[float, int]] = {}
        self._param_values: dict[str, tuple[float, int]] = {}
        self._sticks_until = 0.0
        self._held_stick = (0, 0)  # (pitch, roll) MANUAL_CONTROL units the pilot holds
        self._rc_override = False
        # the daemon's link (relay)
        self.link_up = True
        self.drop_setpoints = False  # a fault: flightd's setpoints never reach PX4
        self._commands: list[tuple[float, int]] = []  # COMMAND_LONG/INT ids flightd sent
        self._px4_acks: list[tuple[float, int, int]] = []  # PX4's COMMAND_ACKs to flightd
        self._setpoints: list[Setpoint] = []
        self._obstacles: list[tuple[float, object]] = []  # OBSTACLE_DISTANCE flightd sent
        self._gcs_obstacles: deque[tuple[float, object]] = deque(maxlen=10_000)
        self._counts: Counter[str] = Counter()
        self._daemon_addr: tuple[str, int] = ("127.0.0.1", self.port)
        self._mav_gcs = mavlink.MAVLink(None, srcSystem=_GCS_SYSID, srcComponent=_GCS_COMPID)
        self._mav_rx = mavlink.MAVLink(None)
        self._mav_relay = mavlink.MAVLink(None)
        self._mav_px4 = mavlink.MAVLink(None)
        self._gcs: socket.socket | None = None
        self._relay_px4: socket.socket | None = None
        self._relay_fd: socket.socket | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> RealPX4:
        try:
            self._boot()
        except BaseException:
            self.stop()
            raise
        return self

    def _pick_instance(self) -> int:
        if self.instance is not None:
            busy = _busy_ports(self.instance)
            if busy:
                raise Px4SitlError(f"PX4 instance {self.instance}: UDP port(s) "
                                   f"{', '.join(map(str, busy))} already in use by another "
                                   "process; pick another instance")
            return self.instance
        for n in range(10):  # PX4 shares the offboard port from instance 10 on
            if not _busy_ports(n):
                return n
        raise Px4SitlError("no free PX4 instance: the UDP ports of instances 0–9 are all in "
                           "use (other PX4 SITLs or ground stations running?)")

    def _boot(self) -> None:
        self.instance = n = self._pick_instance()
        ports = instance_ports(n)
        self._relay_px4 = _bound(("127.0.0.1", ports["offboard_remote"]))
        self._relay_fd = _bound(("127.0.0.1", 0))
        self._gcs = _bound(("127.0.0.1", 0))
        self._gcs_target = ("127.0.0.1", ports["gcs"])
        self._px4_in = ("127.0.0.1", ports["offboard_local"])
        self.workdir = Path(tempfile.mkdtemp(prefix=f"px4-sitl-{n}-"))
        self.log_path = self.workdir / "px4.log"
        env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim")
        for k, v in self.params.items():
            env[f"PX4_PARAM_{k}"] = f"{v:g}" if isinstance(v, float) else str(v)
        d = self.px4_dir
        with open(self.log_path, "wb") as log:
            self.proc = subprocess.Popen(
                [str(d / "bin" / "px4"), "-d", str(d / "etc"), "-w", str(self.workdir),
                 "-i", str(n)], stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                env=env, cwd=self.workdir, start_new_session=True)
        for name, fn in (("gcs", self._gcs_loop), ("relay", self._relay_loop)):
            th = threading.Thread(target=fn, name=f"px4-{name}", daemon=True)
            th.start()
            self._threads.append(th)
        t_end = time.monotonic() + self.boot_timeout_s
        while time.monotonic() < t_end:
            if self.proc.poll() is not None:
                raise Px4SitlError(f"PX4 SITL exited with status {self.proc.returncode} while "
                                   f"booting; its log ends:\n{self.log_tail()}")
            with self._lock:
                ready = self.sysid is not None and self._truth is not None
            if ready:
                return
            time.sleep(0.05)
        raise Px4SitlError(f"PX4 SITL did not boot within {self.boot_timeout_s:g} s (no "
                           f"heartbeat and ground truth on UDP {ports['gcs']}); its log "
                           f"ends:\n{self.log_tail()}")

    def log_tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace") if self.log_path else ""
        except OSError:
            return "(no log)"
        return "\n".join(text.strip().splitlines()[-lines:]) or "(empty log)"

    def stop(self) -> None:
        """Stop PX4 (SIGTERM, then SIGKILL, to its process group), the threads, the sockets;
        delete the working directory. Idempotent."""
        self._stop.set()
        if self.proc is not None:
            stop_process_group(self.proc)
        for th in self._threads:
            th.join(timeout=2.0)
        self._threads = []
        for s in (self._gcs, self._relay_px4, self._relay_fd):
            if s is not None:
                s.close()
        self._gcs = self._relay_px4 = self._relay_fd = None
        if self.workdir is not None:
            shutil.rmtree(self.workdir, ignore_errors=True)
            self.workdir = None

    def __enter__(self) -> RealPX4:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ the world's view
    def pose(self) -> tuple[float, float, float, float]:
        """True (north, east, down, yaw °CW) in the start-point frame, extrapolated to now."""
        with self._lock:
            g = self._truth
        if g is None:
            return 0.0, 0.0, 0.0, 0.0
        dt = min(max(self.clock() - g.t, 0.0), 0.1)
        return g.n + g.vn * dt, g.e + g.ve * dt, min(0.0, g.d + g.vd * dt), g.yaw_deg

    def velocity(self) -> tuple[float, float, float]:
        with self._lock:
            g = self._truth or _Truth()
        return g.vn, g.ve, g.vd

    def estimate(self) -> tuple[float, ...]:
        """PX4's own estimate (north, east, down, vn, ve, vd, yaw °) from LOCAL_POSITION_NED."""
        with self._lock:
            return self._est

    def estimate_errors(self) -> dict[str, float] | None:
        """PX4's estimate against the truth while in OFFBOARD: horizontal velocity error (m/s)
        and heading error (°), median and p95, and per axis of the command frame
        (:func:`forestsim.sitl.estimate_fit.error_stats`, what ``tools/fit_px4_estimate.py``
        fits the simulator's estimate to); None before any OFFBOARD sample."""
        with self._lock:
            errs = list(self._est_err)
        if not errs:
            return None
        import numpy as np

        from forestsim.sitl.estimate_fit import error_stats

        t, f, le, y = np.array(errs).T
        v, ya = np.hypot(f, le), np.abs(y)
        return {"velocity_m_s_p50": float(np.median(v)), "velocity_m_s_p95":
                float(np.percentile(v, 95)), "yaw_deg_p50": float(np.median(ya)),
                "yaw_deg_p95": float(np.percentile(ya, 95)), "samples": len(v),
                **(error_stats(t, f, le, y) or {})}

    def snapshot(self) -> Snapshot:
        n, e, d, yaw = self.pose()
        vn, ve, vd = self.velocity()
        with self._lock:
            last = self._setpoints[-1].t if self._setpoints else None
            return Snapshot(
                t=self.clock(), mode=self._mode, armed=self._armed,
                in_air=self._landed not in ("ON_GROUND", "UNKNOWN"),
                landed_state=_landed_code(self._landed), north=n, east=e, down=d, vn=vn,
                ve=ve, vd=vd, yaw_deg=yaw, link_up=self.link_up,
                setpoint_count=len(self._setpoints), last_setpoint_t=last,
                rc_override=self._rc_override)

    @property
    def mode(self) -> str:
        with self._lock:
            return self._mode

    @property
    def landed_state(self) -> str:
        with self._lock:
            return self._landed

    def setpoints(self, since: float | None = None) -> list[Setpoint]:
        """Every SET_POSITION_TARGET_LOCAL_NED flightd sent through the relay (receive time)."""
        with self._lock:
            sps = list(self._setpoints)
        return sps if since is None else [s for s in sps if s.t >= since]

    def mode_log(self) -> list[ModeChange]:
        with self._lock:
            return list(self._modes)

    def statustexts(self) -> list[tuple[float, str]]:
        with self._lock:
            return list(self._texts)

    def received_counts(self) -> dict[str, int]:
        """Messages from flightd by type (what the relay forwarded to PX4)."""
        with self._lock:
            return dict(self._counts)

    # ------------------------------------------------------------------ faults and the pilot
    def set_link(self, up: bool) -> None:
        """Drop or restore flightd's MAVLink link (both directions)."""
        with self._lock:
            self.link_up = bool(up)

    def set_param(self, name: str, value: float, timeout_s: float = 2.0) -> None:
        """Set a PX4 parameter in flight (PARAM_SET with the type PX4 reports for it). Not
        from the pilot's own thread, which receives the answer."""
        import struct

        if threading.current_thread().name == "px4-gcs":
            raise RuntimeError("set_param would wait on its own thread")
        with self._lock:
            self._param_values.pop(name, None)
        self._send_gcs(self._mav_gcs.param_request_read_encode(self._sys(), 1, name.encode(), -1))
        t_end = time.monotonic() + timeout_s
        while True:
            with self._lock:
                known = self._param_values.get(name)
            if known is not None:
                break
            if time.monotonic() > t_end:
                raise Px4SitlError(f"PX4 has no parameter {name!r} (no PARAM_VALUE within "
                                   f"{timeout_s:g} s)")
            time.sleep(0.02)
        ptype = known[1]
        raw = float(value)
        if ptype == mavlink.MAV_PARAM_TYPE_INT32:  # PX4 sends INT32 as its bytes in the float
            raw = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        self._send_gcs(self._mav_gcs.param_set_encode(self._sys(), 1, name.encode(), raw, ptype))

    def crash(self, reason: str = "collision") -> None:
        """A tree strike: force-disarm in the air (PX4's flight termination path)."""
        with self._lock:
            self._texts.append((self.clock(), f"Crash: {reason}"))
        self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)

    def pilot(self, action: str, arg: str | None = None) -> str:
        """One pilot action now (the virtual PX4's action names); returns what was sent."""
        if action == "arm":
            self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            return "arm requested"
        if action == "disarm":
            self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            return "disarm requested"
        if action == "takeoff":
            # to MIS_TAKEOFF_ALT (NaN altitude); another altitude is set as that parameter
            # first, from a thread of its own (the answer comes in on the pilot's thread)
            if arg and float(arg) != float(self.params.get("MIS_TAKEOFF_ALT", math.nan)):
                self.params["MIS_TAKEOFF_ALT"] = float(arg)

                def go() -> None:
                    self.set_param("MIS_TAKEOFF_ALT", float(arg))
                    self._command(mavlink.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))

                threading.Thread(target=go, daemon=True).start()
                return "takeoff requested (after setting MIS_TAKEOFF_ALT)"
            self._command(mavlink.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
            return "takeoff requested"
        if action in ("offboard", "mode", "hold"):
            name = "OFFBOARD" if action == "offboard" else (
                "HOLD" if action == "hold" else (arg or "").upper())
            if name not in MODES:
                return f"refused: unknown mode {arg!r}"
            cm = custom_mode(name)
            self._command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                          (cm >> 16) & 0xFF, (cm >> 24) & 0xFF)
            return f"mode {name} requested"
        if action == "sticks":
            with self._lock:
                self._sticks_until = self.clock() + (float(arg) if arg else 1.0)
            return "sticks deflected"
        if action == "land":
            self._command(mavlink.MAV_CMD_NAV_LAND, *([math.nan] * 7))
            return "land requested"
        if action == "rtl":
            self._command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)
            return "return requested"
        if action in ("link_down", "link_up"):
            self.set_link(action == "link_up")
            return action
        return f"refused: unknown action {action!r}"

    def hold_stick(self, forward: float, right: float = 0.0) -> None:
        """The pilot holds the right stick (fractions of full deflection, −1…1: forward
        = pitch, right = roll) until the next call; (0, 0) centres it."""
        with self._lock:
            self._held_stick = (round(1000 * max(-1.0, min(1.0, forward))),
                                round(1000 * max(-1.0, min(1.0, right))))

    def obstacle_distances(self, since: float | None = None) -> list[tuple[float, object]]:
        """(relay receive time, pymavlink message) of every OBSTACLE_DISTANCE flightd sent."""
        with self._lock:
            msgs = list(self._obstacles)
        return msgs if since is None else [m for m in msgs if m[0] > since]

    def gcs_obstacle_distances(self) -> list[tuple[float, object]]:
        """(receive time, message) of every OBSTACLE_DISTANCE PX4 sent the ground station."""
        with self._lock:
            return list(self._gcs_obstacles)

    def run_script(self, script: str | list[PilotStep]) -> None:
        """Start a pilot script now (``forestsim.sitl.px4.parse_script``'s language). ``arm``
        is repeated every second until PX4 accepts it (its pre-flight checks take a few s)."""
        steps = parse_script(script) if isinstance(script, str) else list(script)
        with self._lock:
            self._script = steps
            self._done = set()
            self.events["start"] = self.clock()
            if self._armed:
                self.events.setdefault("armed", self.clock())

    def last_ack(self, command: int) -> tuple[float, int] | None:
        """(time, MAV_RESULT) of PX4's last COMMAND_ACK for ``command``."""
        with self._lock:
            return self._acks.get(command)

    # ------------------------------------------------------------------ internals
    def _sys(self) -> int:
        return self.sysid or 1

    def _send_gcs(self, msg) -> None:
        s = self._gcs
        if s is not None:
            with contextlib.suppress(OSError):
                s.sendto(msg.pack(self._mav_gcs), self._gcs_target)

    def _command(self, cmd: int, *params: float) -> None:
        p = [*params, *([0.0] * 7)][:7]
        self._send_gcs(self._mav_gcs.command_long_encode(self._sys(), 1, cmd, 0, *p))

    def _gcs_loop(self) -> None:
        sock = self._gcs
        assert sock is not None
        next_hb = next_rc = next_script = 0.0
        asked_truth = 0.0
        while not self._stop.is_set():
            now = self.clock()
            if now >= next_hb:
                next_hb = now + 1.0
                self._send_gcs(self._mav_gcs.heartbeat_encode(
                    mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                    mavlink.MAV_STATE_ACTIVE))
                with self._lock:
                    need_truth = self.sysid is not None and self._truth is None
                if need_truth and now - asked_truth > 1.0:
                    asked_truth = now
                    self._command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                  mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 20_000)
            if now >= next_rc:
                next_rc = now + 0.05
                with self._lock:
                    x, y = self._held_stick
                    if now < self._sticks_until:
                        x = _STICK
                if self.sysid is not None:
                    self._send_gcs(self._mav_gcs.manual_control_encode(self._sys(), x, y, 500, 0,
                                                                       0))
            if now >= next_script:
                next_script = now + 0.05
                self._run_script(now)
            try:
                ready, _, _ = select.select([sock], [], [], 0.01)
            except (OSError, ValueError):
                return
            if ready:
                self._gcs_receive(sock)

    def _gcs_receive(self, sock: socket.socket) -> None:
        for _ in range(64):
            try:
                data, _addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError, OSError):
                return
            try:
                msgs = self._mav_rx.parse_buffer(data) or []
            except mavlink.MAVError:
                continue
            now = self.clock()
            for m in msgs:
                self._on_gcs_message(m, now)

    def _on_gcs_message(self, m, now: float) -> None:
        ty = m.get_type()
        if ty == "OBSTACLE_DISTANCE":  # PX4's own fused map, as a ground station sees it
            with self._lock:
                self._gcs_obstacles.append((now, m))
            return
        if ty == "HEARTBEAT":
            if m.get_srcComponent() != 1 or m.type == mavlink.MAV_TYPE_GCS:
                return
            mode = mode_from_custom(m.custom_mode) or f"custom {m.custom_mode:#x}"
            armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            with self._lock:
                self.sysid = m.get_srcSystem()
                if (mode, armed) != (self._mode, self._armed):
                    reason = "PX4"
                    if self._mode == "OFFBOARD" and mode == "POSCTL" and now < self._sticks_until:
                        reason = "RC stick override"
                        self._rc_override = True
                    elif mode == "OFFBOARD":
                        self._rc_override = False
                    self._modes.append(ModeChange(now, mode, armed, reason))
                    self._mode, self._armed = mode, armed
                if armed:
                    self.events.setdefault("armed", now)
                if mode == "OFFBOARD":
                    self.events.setdefault("offboard", now)
        elif ty == "EXTENDED_SYS_STATE":
            with self._lock:
                self._landed = _LANDED.get(m.landed_state, "UNKNOWN")
                # "airborne" for the pilot script: the take-off has finished (PX4 says
                # TAKING_OFF for the whole climb), so a pilot's OFFBOARD flip comes at height
                if self._landed == "IN_AIR" and self._armed:
                    self.events.setdefault("airborne", now)
        elif ty == "HIL_STATE_QUATERNION":
            self._on_truth(m, now)
        elif ty == "LOCAL_POSITION_NED":
            with self._lock:
                yaw = self._est[6]
                self._est = (m.x, m.y, m.z, m.vx, m.vy, m.vz, yaw)
                g = self._truth
                if g is not None and self._mode == "OFFBOARD" and math.isfinite(yaw):
                    dyaw = (yaw - g.yaw_deg + 180.0) % 360.0 - 180.0
                    fwd, left = ned_velocity_to_body_flu(m.vx - g.vn, m.vy - g.ve, yaw)
                    self._est_err.append((now, fwd, left, dyaw))
        elif ty == "ATTITUDE":
            with self._lock:
                self._est = (*self._est[:6], math.degrees(m.yaw))
        elif ty == "STATUSTEXT":
            with self._lock:
                self._texts.append((now, m.text.rstrip("\x00").strip()))
        elif ty == "PARAM_VALUE":
            with self._lock:
                self._param_values[m.param_id.rstrip("\x00")] = (m.param_value, m.param_type)
        elif ty == "COMMAND_ACK":
            with self._lock:
                self._acks[m.command] = (now, m.result)

    def _on_truth(self, m, now: float) -> None:
        lat, lon = math.radians(m.lat * 1e-7), math.radians(m.lon * 1e-7)
        alt = m.alt * 1e-3
        w, x, y, z = m.attitude_quaternion
        yaw = math.degrees(math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))
        with self._lock:
            if self._origin is None:
                self._origin = (lat, lon, alt)
            lat0, lon0, alt0 = self._origin
            self._truth = _Truth(now, (lat - lat0) * _R_EARTH,
                                 (lon - lon0) * _R_EARTH * math.cos(lat0), -(alt - alt0),
                                 m.vx * 0.01, m.vy * 0.01, m.vz * 0.01, yaw)

    def _run_script(self, now: float) -> None:
        with self._lock:
            todo = [(i, s) for i, s in enumerate(self._script)
                    if i not in self._done and s.anchor in self.events
                    and now >= self.events[s.anchor] + s.delay_s]
            armed = self._armed
            seen = set(self.events)
        for i, step in todo:
            # a pilot flips to OFFBOARD once: after a takeover it is not flipped back
            done = (step.action == "arm" and "armed" in seen) or (
                step.action == "offboard" and "offboard" in seen)
            if not done and step.action == "takeoff" and not armed:
                continue  # after the arm went through
            if not done:
                self.pilot(step.action, step.arg)
            with self._lock:
                if done or step.action not in ("arm", "offboard"):
                    self._done.add(i)
                else:  # repeated every second until PX4 takes it (pre-flight checks)
                    anchor, self._script[i] = retry_step(i, step)
                    self.events[anchor] = now

    def _relay_loop(self) -> None:
        px4, fd = self._relay_px4, self._relay_fd
        assert px4 is not None and fd is not None
        px4.setblocking(False)
        fd.setblocking(False)
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([px4, fd], [], [], 0.05)
            except (OSError, ValueError):
                return
            for s in ready:
                for _ in range(64):
                    try:
                        data, _addr = s.recvfrom(65536)
                    except (BlockingIOError, InterruptedError, OSError):
                        break
                    with self._lock:
                        up = self.link_up
                    if not up:
                        continue
                    if s is px4:
                        self._log_from_px4(data)
                        with contextlib.suppress(OSError):
                            fd.sendto(data, self._daemon_addr)
                    elif self._log_from_daemon(data):
                        with contextlib.suppress(OSError):
                            px4.sendto(data, self._px4_in)

    def _log_from_daemon(self, data: bytes) -> bool:
        """Log what flightd sent; False if this datagram is to be dropped (a fault)."""
        try:
            msgs = self._mav_relay.parse_buffer(data) or []
        except mavlink.MAVError:
            return True
        now = self.clock()
        forward = True
        with self._lock:
            for m in msgs:
                ty = m.get_type()
                self._counts[ty] += 1
                if ty == "SET_POSITION_TARGET_LOCAL_NED":
                    if self.drop_setpoints:
                        forward = False
                        continue
                    self._setpoints.append(Setpoint(now, m.coordinate_frame, m.type_mask, m.x,
                                                    m.y, m.z, m.vx, m.vy, m.vz, m.yaw,
                                                    m.yaw_rate, m.get_srcSystem()))
                elif ty in ("COMMAND_LONG", "COMMAND_INT"):
                    self._commands.append((now, m.command))
                elif ty == "OBSTACLE_DISTANCE":
                    self._obstacles.append((now, m))
        return forward

    def _log_from_px4(self, data: bytes) -> None:
        try:
            msgs = self._mav_px4.parse_buffer(data) or []
        except mavlink.MAVError:
            return
        now = self.clock()
        with self._lock:
            for m in msgs:
                if m.get_type() == "COMMAND_ACK":
                    self._px4_acks.append((now, m.command, m.result))

    def daemon_commands(self) -> list[tuple[float, int]]:
        """(time, MAV_CMD) of every command flightd sent PX4."""
        with self._lock:
            return list(self._commands)

    def acks_to_daemon(self) -> list[tuple[float, int, int]]:
        """(time, MAV_CMD, MAV_RESULT) of every COMMAND_ACK PX4 sent flightd."""
        with self._lock:
            return list(self._px4_acks)


def stop_process_group(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """SIGTERM to the child's process group, SIGKILL if it is still there after
    ``timeout_s``; reaped either way (PX4 runs its modules as threads of its own group)."""
    if proc.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout_s)


def die_with_parent() -> None:
    """In the child before exec: PX4 gets SIGTERM when the process that started it dies
    (killed without the chance to stop it), instead of flying on as an orphan."""
    import ctypes

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _bound(addr: tuple[str, int]) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(addr)
    except OSError as e:
        s.close()
        raise Px4SitlError(f"UDP port {addr[1]} is already in use ({e.strerror})") from None
    s.setblocking(False)
    return s


def _landed_code(name: str) -> int:
    for code, n in _LANDED.items():
        if n == name:
            return code
    return mavlink.MAV_LANDED_STATE_UNDEFINED
