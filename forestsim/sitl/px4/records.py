"""The records the virtual PX4 logs and reports: received setpoints, mode changes, snapshots."""

from __future__ import annotations

from dataclasses import dataclass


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
