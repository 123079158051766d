"""One LiDAR revolution → MAVLink ``OBSTACLE_DISTANCE`` for PX4's collision prevention. Pure.

PX4 limits the stick-commanded velocity towards obstacles in Position mode (``CP_DIST``),
from ``OBSTACLE_DISTANCE`` messages of a companion computer. This module turns a
revolution into that message's fields, with the mounting yaw, the upside-down flag and the
blanked sectors applied by the same code the policy's perception uses
(:func:`flightd.frames.lidar_cw_to_body_ccw_deg`, :func:`flightd.perception.in_sectors`).

The encoding (MAVLink common.xml ``OBSTACLE_DISTANCE``; PX4 ``msg/ObstacleDistance.msg`` and
``CollisionPrevention::_addObstacleSensorData`` in ``src/lib/collision_prevention/``):

* ``frame`` ``MAV_FRAME_BODY_FRD`` (12): sectors are relative to the vehicle's nose;
* element ``i`` looks along ``angle_offset + i · increment`` degrees **clockwise** from
  forward, seen from above (PX4 reads bin ``i`` at ``i · 5° + offset`` and adds the
  vehicle's yaw, which is clockwise in NED); it covers ± increment/2 around that angle;
* ``distances`` in cm, 72 elements: the nearest return of the sector, clipped to
  ``[min_distance, max_distance]``; ``max_distance + 1`` = nothing within range;
  ``UINT16_MAX`` = unknown / not used (PX4 does not move towards it with ``CP_GO_NO_DATA`` 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightd.errors import SettingError
from flightd.frames import lidar_cw_to_body_ccw_deg, wrap_deg
from flightd.perception import PerceptionConfig, in_sectors

#: Elements of ``OBSTACLE_DISTANCE.distances`` (MAVLink's fixed array length).
N_SECTORS = 72
UINT16_MAX = 65535
MAV_FRAME_BODY_FRD = 12
MAV_DISTANCE_SENSOR_LASER = 0
#: Sub-sector resolution (degrees) used to find sectors that overlap a blanked sector.
_BLANK_PROBE_DEG = 0.5


class ObstacleConfigError(SettingError):
    """A bad ``collision_prevention`` setting; ``field_name`` names it."""


@dataclass(frozen=True)
class CollisionPreventionConfig:
    """``collision_prevention``: the ``OBSTACLE_DISTANCE`` feed to PX4."""

    enabled: bool = True  # send while the LiDAR runs, engaged or not
    sector_deg: float = 5.0  # width of one element; 360 / sector_deg elements are used

    def __post_init__(self) -> None:
        n = 360.0 / self.sector_deg if self.sector_deg > 0 else math.inf
        if not (360.0 / N_SECTORS <= self.sector_deg <= 90.0 and abs(n - round(n)) < 1e-9):
            raise ObstacleConfigError(
                f"must divide 360 into at most {N_SECTORS} sectors (5 to 90 degrees, e.g. 5, 6, "
                f"10), got {self.sector_deg}", "sector_deg")

    @property
    def n_used(self) -> int:
        """Elements that carry data; the rest of the 72 are ``UINT16_MAX``."""
        return round(360.0 / self.sector_deg)


@dataclass(frozen=True)
class ObstacleDistance:
    """The fields of one ``OBSTACLE_DISTANCE`` message (MAVLink names and units)."""

    time_usec: int
    distances: tuple[int, ...]
    increment: int
    min_distance: int
    max_distance: int
    increment_f: float
    angle_offset: float = 0.0
    frame: int = MAV_FRAME_BODY_FRD
    sensor_type: int = MAV_DISTANCE_SENSOR_LASER

    def as_fields(self) -> dict:
        """The fields as MAVSDK's ``mavlink_direct`` JSON wants them."""
        return {"time_usec": self.time_usec, "sensor_type": self.sensor_type,
                "distances": list(self.distances), "increment": self.increment,
                "min_distance": self.min_distance, "max_distance": self.max_distance,
                "increment_f": self.increment_f, "angle_offset": self.angle_offset,
                "frame": self.frame}

    def sector_ranges_m(self) -> np.ndarray:
        """The used elements in metres: ``inf`` = free, ``nan`` = unknown (for display)."""
        d = np.asarray(self.distances[: round(360.0 / self.increment_f)], dtype=np.float64)
        out = d / 100.0
        out[d > self.max_distance] = np.inf
        out[d == UINT16_MAX] = np.nan
        return out


def sector_angles_cw_deg(cp: CollisionPreventionConfig) -> np.ndarray:
    """Centre of each used element, degrees clockwise from the nose (FRD)."""
    return np.arange(cp.n_used) * cp.sector_deg


def _blanked_sectors(cp: CollisionPreventionConfig, pcfg: PerceptionConfig) -> np.ndarray:
    """Elements that overlap a blanked (body CCW) sector anywhere."""
    if not pcfg.blanked_sectors_deg:
        return np.zeros(cp.n_used, dtype=bool)
    steps = max(2, math.ceil(cp.sector_deg / _BLANK_PROBE_DEG))
    probe = np.linspace(-cp.sector_deg / 2, cp.sector_deg / 2, steps + 1)
    cw = sector_angles_cw_deg(cp)[:, None] + probe[None, :]
    return in_sectors(wrap_deg(-cw), pcfg.blanked_sectors_deg).any(axis=1)


def revolution_to_obstacle_distance(
    angle_cw_deg: np.ndarray, distance_m: np.ndarray, pcfg: PerceptionConfig,
    cp: CollisionPreventionConfig, time_usec: int = 0,
) -> ObstacleDistance:
    """A raw revolution (sensor CW angles, metres, 0 = no return) → ``OBSTACLE_DISTANCE``.

    Range limits are the sensor's (``pcfg.range_min_m`` / ``range_max_m``). A sector that
    overlaps a blanked sector and has no return there is unknown, never free.
    """
    dist = np.asarray(distance_m, dtype=np.float64).reshape(-1)
    body_ccw = np.asarray(lidar_cw_to_body_ccw_deg(
        np.asarray(angle_cw_deg, dtype=np.float64).reshape(-1), pcfg.mount_yaw_deg,
        pcfg.upside_down))
    valid = np.isfinite(dist) & (dist > 0.0)
    if pcfg.blanked_sectors_deg:
        valid &= ~in_sectors(body_ccw, pcfg.blanked_sectors_deg)
    n = cp.n_used
    # body CCW → FRD clockwise, then the element whose ± sector/2 window holds it
    idx = np.floor(wrap_deg(-body_ccw + cp.sector_deg / 2.0) / cp.sector_deg).astype(np.int64) % n
    nearest = np.full(n, np.inf)
    np.minimum.at(nearest, idx[valid], dist[valid])
    min_cm = round(pcfg.range_min_m * 100.0)
    max_cm = round(pcfg.range_max_m * 100.0)
    out = np.full(N_SECTORS, UINT16_MAX, dtype=np.int64)
    seen = np.isfinite(nearest)
    cm = np.clip(np.round(np.where(seen, nearest, 0.0) * 100.0), min_cm, max_cm)
    beyond = nearest > pcfg.range_max_m  # a return past the sensor's limit: nothing in range
    out[:n] = np.where(seen & ~beyond, cm, max_cm + 1)
    out[:n][~seen & _blanked_sectors(cp, pcfg)] = UINT16_MAX
    inc = cp.sector_deg
    return ObstacleDistance(
        time_usec=int(time_usec), distances=tuple(int(v) for v in out),
        increment=math.ceil(inc), min_distance=min_cm, max_distance=max_cm,
        increment_f=float(inc))

