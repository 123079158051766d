"""The virtual PX4's mode logic and kinematics, driven by explicit times (no sockets, no
threads): the pilot, PX4's offboard and failsafe rules, and the velocity response."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable

from pymavlink.dialects.v20 import common as mavlink

from flightd.control import lag_alpha
from forestsim.sim.config import EstimateConfig
from forestsim.sitl.px4.estimate import FlownEstimate
from forestsim.sitl.px4.mavlink_io import MavlinkIO
from forestsim.sitl.px4.protocol import (
    _AUTO_MODES,
    _BODY_FRAMES,
    _DLL_ACTION,
    _GF_ACTION,
    _MANUAL_MODES,
    _OBL_ACTION,
    _TYPE_POS,
    _TYPE_VEL,
    _TYPE_YAW,
    _TYPE_YAW_RATE,
    DEFAULT_PARAMS,
    MODES,
)
from forestsim.sitl.px4.records import ModeChange, Setpoint, Snapshot
from forestsim.sitl.px4.script import PilotStep, retry_step

_YAW_RATE_TAU_S = 0.15  # the yaw rate's lag


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _clip(v: float, lim: float) -> float:
    return max(-lim, min(lim, v))


def _clip_xy(vn: float, ve: float, lim: float) -> tuple[float, float]:
    s = math.hypot(vn, ve)
    if s > lim > 0:
        return vn * lim / s, ve * lim / s
    return vn, ve


#: PX4 SITL SIH's horizontal velocity response to flightd's body-velocity commands (velocity-loop
#: gains of ``px4/sitl_sih.params``) as ``tools/fit_px4_response.py`` fits it: a 0.35 s lag seen
#: 0.17 s late, its change limited to 2.1 m/s² (the mean of the forward and left fits of three
#: runs). Pass it as ``**PX4_SIH_RESPONSE``; the models' own default is a plain 0.3 s lag.
PX4_SIH_RESPONSE: dict[str, float] = {
    "tau_s": 0.35,
    "delay_s": 0.17,
    "max_acc_m_s2": 2.1,
    "slow_tau_s": 0.0,
    "slow_frac": 0.0,
}
#: The same fit with PX4's stock velocity-loop gains against SIH's linear drag: 0.24 s late,
#: 64 % of it a 0.25 s lag and 36 % a 7.6 s lag (a PI loop against drag).
PX4_SIH_STOCK_RESPONSE: dict[str, float] = {
    "tau_s": 0.25,
    "delay_s": 0.24,
    "max_acc_m_s2": 0.0,
    "slow_tau_s": 7.6,
    "slow_frac": 0.36,
}


class Px4Model(MavlinkIO):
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
        estimate: EstimateConfig | None = None,
        estimate_seed: int = 0,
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
        # PX4's estimate where it differs from the truth (None: exact); telemetry reports it,
        # body setpoints are turned with its heading and the velocity loop flies it
        self.estimate = (FlownEstimate(estimate, estimate_seed)
                         if estimate is not None and estimate.enabled else None)
        self.est_vn = self.est_ve = 0.0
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
        #: (receive time, OBSTACLE_DISTANCE) as decoded by pymavlink, the newest last
        self.obstacle_distances: deque[tuple[float, object]] = deque(maxlen=max_log)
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

    @property
    def est_yaw(self) -> float:
        """PX4's estimated heading (radians clockwise from north): the truth less the
        estimate's counter-clockwise heading error."""
        return self.yaw if self.estimate is None else _wrap_pi(self.yaw - self.estimate.heading_err)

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
                result = self.pilot(step.action, step.arg)
                self.statustexts.append((self.t, f"pilot {step.action}: {result}"))
                if (step.action == "offboard" and result.startswith("refused")
                        and "offboard" not in self.events):
                    # refused before the daemon streams: the pilot flips the switch again a
                    # second later, as the real-PX4 backend's pilot does
                    anchor, self.script[i] = retry_step(i, step)
                    self.events[anchor] = self.t
                else:
                    self._done_steps.add(i)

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
                c, s = math.cos(self.est_yaw), math.sin(self.est_yaw)
                vn, ve, vd = sp.vx * c - sp.vy * s, sp.vx * s + sp.vy * c, sp.vz
            else:
                vn, ve, vd = sp.vx, sp.vy, sp.vz
        elif not sp.type_mask & _TYPE_POS:
            tgt = (sp.x, sp.y, sp.z)
            if sp.frame in _BODY_FRAMES:
                c, s = math.cos(self.est_yaw), math.sin(self.est_yaw)
                tgt = (self.n + sp.x * c - sp.y * s, self.e + sp.x * s + sp.y * c, self.d + sp.z)
            vn, ve, vd = self._hold_velocity(tgt, lim=5.0)
        yaw_rate = 0.0
        if not sp.type_mask & _TYPE_YAW_RATE:
            yaw_rate = sp.yaw_rate
        elif not sp.type_mask & _TYPE_YAW:
            yaw_rate = _clip(2.0 * _wrap_pi(sp.yaw - self.est_yaw), math.radians(90))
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
                return 2.0 * math.cos(self.est_yaw), 2.0 * math.sin(self.est_yaw), 0.0, 0.0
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
        est = self.estimate
        if est is not None and est.cfg.flown:  # the loop drives the estimate to the target
            en, ee = est.velocity_error_ned(self.est_yaw)
            vn_t, ve_t = vn_t - en, ve_t - ee
        vd_t = max(-p["MPC_Z_VEL_MAX_UP"], min(p["MPC_Z_VEL_MAX_DN"], vd_t))
        a = lag_alpha(dt, self.tau_s)
        self._horizontal(vn_t, ve_t, a, dt)
        self.vd += a * (vd_t - self.vd)
        self.yaw_rate += lag_alpha(dt, _YAW_RATE_TAU_S) * (yr_t - self.yaw_rate)
        self.n += self.vn * dt
        self.e += self.ve * dt
        self.d += self.vd * dt
        self.yaw = _wrap_pi(self.yaw + self.yaw_rate * dt)
        self.est_vn, self.est_ve = self.vn, self.ve
        if est is not None:
            est.step(dt)
            en, ee = est.velocity_error_ned(self.est_yaw)
            self.est_vn, self.est_ve = self.vn + en, self.ve + ee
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
            b = lag_alpha(dt, self.slow_tau_s)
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
