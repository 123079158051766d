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

# Below this magnitude the rounded quotient a/360 is at most one integer too large,
# ``q·360`` is exact and ``a − q·360`` is the exact remainder rounded once: bit for bit
# ``np.mod``. (The true bound is a little higher; no angle comes anywhere near.)
_EXACT_FLOOR_LIMIT = 2.0**52
# Below this many elements ``np.mod``'s per-call cost is smaller than the extra passes.
_FAST_MOD_MIN_SIZE = 1024


def _mod360(a: np.ndarray) -> np.ndarray:
    """Bit for bit ``np.mod(a, 360.0)`` for a float64 array, several times faster.

    ``np.mod`` goes through ``fmod`` element by element (≈10 ns each, the dominant cost of
    a batch of revolutions); ``a − floor(a/360)·360`` is a handful of vectorised passes.
    Both round the exact remainder once, so they agree, except where the rounded quotient
    ``a/360`` lands on the next integer (``a`` a hair below a multiple of 360): the floor
    is then one too large and the result negative. Those elements, arrays holding NaN,
    inf or magnitudes ≥ 2⁵², and small arrays (a single revolution, where ``np.mod`` is
    the cheaper call) are left to ``np.mod`` itself.
    """
    if a.size < _FAST_MOD_MIN_SIZE:
        return np.mod(a, 360.0)
    lo, hi = a.min(), a.max()  # NaN in a makes both NaN and fails the test
    if not (lo > -_EXACT_FLOOR_LIMIT and hi < _EXACT_FLOOR_LIMIT):
        return np.mod(a, 360.0)
    r = np.divide(a, 360.0)
    np.floor(r, out=r)
    r *= 360.0
    np.subtract(a, r, out=r)
    if r.min() < 0.0:
        bad = r < 0.0
        r[bad] = np.mod(a[bad], 360.0)
    return r


def wrap_deg(angle_deg: np.ndarray | float) -> np.ndarray | float:
    """Wrap to [0, 360). (``np.mod(-1e-60, 360)`` rounds to 360.0, hence the second step.)

    A float64 array takes the fast exact :func:`_mod360` (same bits as ``np.mod``);
    anything else (scalars, other dtypes, subclasses) goes through ``np.mod`` directly.
    """
    if type(angle_deg) is np.ndarray and angle_deg.dtype == np.float64 and angle_deg.ndim:
        w = _mod360(angle_deg)
        if w.size and not w.max() < 360.0:  # (NaN: not < either)
            w[w >= 360.0] = 0.0
        return w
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
    rel = sign * np.asarray(angle_cw_deg, dtype=np.float64)
    if np.ndim(mount_yaw_deg) == 0 and mount_yaw_deg == 0.0:
        # adding ±0 changes nothing that survives the wrap (it only turns −0 into +0,
        # which np.mod does as well): skip a pass over the batch
        return wrap_deg(rel)
    return wrap_deg(mount_yaw_deg + rel)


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


def body_flu_to_ned_velocity(forward: float, left: float, yaw_deg: float) -> tuple[float, float]:
    """Inverse of :func:`ned_velocity_to_body_flu`: body FLU (forward, left) horizontal velocity
    and heading → PX4 local NED (north, east) velocity."""
    c, s = np.cos(np.deg2rad(yaw_deg)), np.sin(np.deg2rad(yaw_deg))
    return (float(forward * c + left * s), float(forward * s - left * c))


def ned_to_enu_xy(north: float, east: float) -> tuple[float, float]:
    """PX4 local NED (north, east) → ENU (east, north) for maps and logs."""
    return (float(east), float(north))
