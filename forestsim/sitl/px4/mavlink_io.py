"""The MAVLink side of :class:`~forestsim.sitl.px4.model.Px4Model`: received messages become
setpoints, commands and mode requests, and the model's state becomes PX4's telemetry."""

from __future__ import annotations

import math
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from forestsim.sitl.px4.protocol import (
    _EARTH_R,
    _SENSORS,
    _TYPE_YAW,
    _TYPE_YAW_RATE,
    custom_mode,
    mode_from_custom,
)
from forestsim.sitl.px4.records import Setpoint


class MavlinkIO:
    """Px4Model's message handling and telemetry, kept apart from its mode logic and physics;
    it reads and changes the model's state and calls its ``status``/``set_mode``/``set_armed``."""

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
        elif name == "OBSTACLE_DISTANCE":
            self.obstacle_distances.append((now, msg))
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
                ms, self.n, self.e, self.d, self.est_vn, self.est_ve, self.vd
            )
        if name == "ATTITUDE":
            return mavlink.MAVLink_attitude_message(ms, 0.0, 0.0, self.est_yaw, 0.0, 0.0,
                                                    self.yaw_rate)
        if name == "ATTITUDE_QUATERNION":
            h = self.est_yaw / 2.0
            return mavlink.MAVLink_attitude_quaternion_message(
                ms, math.cos(h), 0.0, 0.0, math.sin(h), 0.0, 0.0, self.yaw_rate
            )
        if name == "GLOBAL_POSITION_INT":
            lat, lon, alt = self._latlon()
            hdg = int(math.degrees(self.est_yaw) % 360.0 * 100)
            return mavlink.MAVLink_global_position_int_message(
                ms,
                lat,
                lon,
                alt,
                int(-self.d * 1000),
                int(self.est_vn * 100),
                int(self.est_ve * 100),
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
                int(math.hypot(self.est_vn, self.est_ve) * 100),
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
