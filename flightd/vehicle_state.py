"""The vehicle's state as every part of flightd sees it: the MAVSDK link, the dry-run vehicle,
the safety supervisor and telemetry. Pure (no MAVSDK), so simulators may import it."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class VehicleState:
    """One consistent view of the vehicle.

    Positions/velocities are PX4 local NED (metres, m/s; NaN until known). ``yaw_deg`` is the
    NED heading, clockwise from north (NaN until known). ``flight_mode`` is the MAVSDK
    ``FlightMode`` name ("OFFBOARD", "POSCTL", "HOLD", …; "UNKNOWN" before the first heartbeat).
    ``t`` is the monotonic time (s) when this snapshot was made.
    """

    t: float = 0.0
    connected: bool = False
    armed: bool = False
    in_air: bool = False
    flight_mode: str = "UNKNOWN"
    north_m: float = math.nan
    east_m: float = math.nan
    down_m: float = math.nan
    vn: float = math.nan
    ve: float = math.nan
    vd: float = math.nan
    yaw_deg: float = math.nan
    health_ok: bool = False
    #: MAVSDK ``LandedState`` name: ON_GROUND, TAKING_OFF, IN_AIR, LANDING or UNKNOWN. PX4
    #: says TAKING_OFF while AUTO.TAKEOFF climbs, although ``in_air`` is already True then.
    landed_state: str = "UNKNOWN"
    roll_deg: float = math.nan
    pitch_deg: float = math.nan
    battery_v: float = math.nan
    battery_remaining: float = math.nan


def at_origin(t: float = 0.0, **fields: object) -> VehicleState:
    """A connected, healthy vehicle at the local origin, level and at rest, with ``fields``
    changed: where a simulated vehicle starts."""
    base: dict[str, object] = {"connected": True, "health_ok": True, "north_m": 0.0,
                               "east_m": 0.0, "down_m": 0.0, "vn": 0.0, "ve": 0.0, "vd": 0.0,
                               "yaw_deg": 0.0, "roll_deg": 0.0, "pitch_deg": 0.0}
    base.update(fields)
    return VehicleState(t=t, **base)  # type: ignore[arg-type]
