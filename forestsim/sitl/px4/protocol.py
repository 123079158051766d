"""PX4's vocabulary as the virtual vehicle speaks it: custom modes, failsafe actions, parameters
and the MAVLink bit masks it reads."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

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
