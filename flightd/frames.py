"""Frame and angle conventions of the project — the one place they are written down.

Body frame (everything inside flightd and forestsim): ROS REP 103, **FLU**
    x forward, y left, z up; angles counter-clockwise (CCW) from +x, seen from above.
    A policy's beam ``k`` of ``n`` looks at ``k * 360 / n`` degrees CCW from forward;
    a policy's action ``(vx, vy)`` is a velocity in this frame.

Two edges of the system use other conventions, and are converted here only:

1. The RPLIDAR reports angles **clockwise** (CW) from its 0° mark (the side opposite
   its cable), seen from above (Slamtec datasheet; ``rplidar_driver`` keeps that raw
   convention in its ``Scan`` so a capture can be compared byte-for-byte with other
   tools). Converting to body CCW angles needs the mounting: ``mount_yaw_deg`` is the
   body CCW angle at which the sensor's 0° mark points, and ``upside_down`` flips the
   handedness (a sensor mounted upside-down turns CCW when seen from above).

2. MAVSDK's ``VelocityBodyYawspeed`` is **FRD** (forward, right, down, yaw rate positive
   clockwise seen from above). ``flu_to_frd`` converts a body FLU velocity command.
"""

from __future__ import annotations

import numpy as np


def wrap_deg(angle_deg: np.ndarray | float) -> np.ndarray | float:
    """Wrap to [0, 360). (``np.mod(-1e-60, 360)`` rounds to 360.0, hence the second step.)"""
    w = np.mod(angle_deg, 360.0)
    return np.where(w >= 360.0, 0.0, w) if isinstance(w, np.ndarray) else (0.0 if w >= 360.0 else w)


def lidar_cw_to_body_ccw_deg(
    angle_cw_deg: np.ndarray | float, mount_yaw_deg: float = 0.0, upside_down: bool = False
) -> np.ndarray | float:
    """RPLIDAR clockwise angle → body CCW angle in [0, 360).

    Upright sensor: CW θ is CCW −θ; its 0° points at ``mount_yaw_deg`` in the body.
    Upside-down: the sensor's rotation is seen mirrored from above, so CW θ is CCW +θ.
    """
    sign = 1.0 if upside_down else -1.0
    return wrap_deg(mount_yaw_deg + sign * np.asarray(angle_cw_deg, dtype=np.float64))


def body_ccw_to_lidar_cw_deg(
    angle_ccw_deg: np.ndarray | float, mount_yaw_deg: float = 0.0, upside_down: bool = False
) -> np.ndarray | float:
    """Inverse of :func:`lidar_cw_to_body_ccw_deg` (used by emulators and simulators)."""
    rel = np.asarray(angle_ccw_deg, dtype=np.float64) - mount_yaw_deg
    return wrap_deg(rel if upside_down else -rel)


def flu_to_frd(
    forward: float, left: float, up: float = 0.0, yaw_rate_ccw: float = 0.0
) -> tuple[float, float, float, float]:
    """Body FLU velocity (m/s), CCW yaw rate → MAVSDK body FRD (forward, right, down, yawspeed)."""
    return (float(forward), float(-left), float(-up), float(-yaw_rate_ccw))


def frd_to_flu(
    forward: float, right: float, down: float = 0.0, yaw_rate_cw: float = 0.0
) -> tuple[float, float, float, float]:
    """Inverse of :func:`flu_to_frd`."""
    return (float(forward), float(-right), float(-down), float(-yaw_rate_cw))


def ned_velocity_to_body_flu(vn: float, ve: float, yaw_deg: float) -> tuple[float, float]:
    """PX4 local NED velocity and heading (yaw, degrees clockwise from north) → body FLU
    (forward, left) horizontal velocity."""
    c, s = np.cos(np.deg2rad(yaw_deg)), np.sin(np.deg2rad(yaw_deg))
    forward = vn * c + ve * s
    right = -vn * s + ve * c
    return (float(forward), float(-right))


def ned_to_enu_xy(north: float, east: float) -> tuple[float, float]:
    """PX4 local NED (north, east) → ENU (east, north) for maps and logs."""
    return (float(east), float(north))
