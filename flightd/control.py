"""Pure control helpers of the safety supervisor: limits, altitude hold, engage-frame geometry.

No I/O and no state: the supervisor (:mod:`flightd.safety`) owns the state and calls these
with explicit values, so each rule can be unit-tested on its own.

Frames: velocities are body **FLU** (REP 103, :mod:`flightd.frames`); positions come from
PX4 local **NED**; the *engage frame* has its origin at the engage point, ``forward`` along
the heading at engagement, ``left`` 90° counter-clockwise of it (seen from above).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class Velocity:
    """A body-frame FLU velocity command: m/s and yaw rate in deg/s (CCW positive)."""

    forward: float = 0.0
    left: float = 0.0
    up: float = 0.0
    yaw_rate_ccw_deg_s: float = 0.0

    @property
    def horizontal_speed(self) -> float:
        return math.hypot(self.forward, self.left)

    def is_zero(self) -> bool:
        return self.forward == 0.0 and self.left == 0.0 and self.up == 0.0 and (
            self.yaw_rate_ccw_deg_s == 0.0
        )


ZERO = Velocity()


def lag_alpha(dt: float, tau_s: float) -> float:
    """The per-step gain of a first-order lag, ``v += lag_alpha(dt, tau) * (target - v)``;
    exact for a target held over the step (``tau_s <= 0``: no lag). The one lag of the
    dry-run vehicle, the virtual PX4 and the simulator's kernel (which compiles it)."""
    return 1.0 - math.exp(-dt / tau_s) if tau_s > 0 else 1.0


def limit_speed(forward: float, left: float, max_speed: float) -> tuple[float, float]:
    """Scale a horizontal vector down (keeping its direction) to at most ``max_speed``."""
    speed = math.hypot(forward, left)
    if speed <= max_speed or speed == 0.0:
        return forward, left
    k = max_speed / speed
    return forward * k, left * k


def limit_acceleration(
    desired: tuple[float, float], previous: tuple[float, float], dt: float, max_acc: float
) -> tuple[float, float]:
    """Move from ``previous`` towards ``desired`` by at most ``max_acc·dt`` (vector limit).

    Why a vector limit: limiting each axis separately lets a diagonal change accelerate
    √2 times harder than configured.
    """
    dx, dy = desired[0] - previous[0], desired[1] - previous[1]
    step = max(0.0, dt) * max_acc
    dist = math.hypot(dx, dy)
    if dist <= step:
        return desired
    k = step / dist
    return previous[0] + dx * k, previous[1] + dy * k


def altitude_hold_up(altitude_m: float, target_m: float, gain_per_s: float,
                     max_vertical_speed: float) -> float:
    """Vertical speed (up positive) that drives the local altitude to the target (P control)."""
    if not math.isfinite(altitude_m):
        return 0.0
    vz = gain_per_s * (target_m - altitude_m)
    return max(-max_vertical_speed, min(max_vertical_speed, vz))


def to_engage_frame(north: float, east: float, origin_ne: tuple[float, float],
                    heading_deg: float) -> tuple[float, float]:
    """Local NED (north, east) → engage frame (forward, left).

    ``heading_deg`` is PX4's yaw at engagement (from north, clockwise positive), so the
    forward unit vector is (cos ψ, sin ψ) in (N, E) and left is (sin ψ, −cos ψ).
    """
    dn, de = north - origin_ne[0], east - origin_ne[1]
    psi = math.radians(heading_deg)
    c, s = math.cos(psi), math.sin(psi)
    return dn * c + de * s, dn * s - de * c


def _segment_distance(p: tuple[float, float], a: Sequence[float], b: Sequence[float]) -> float:
    ax, ay = a[0], a[1]
    bx, by = b[0], b[1]
    dx, dy = bx - ax, by - ay
    seg2 = dx * dx + dy * dy
    t = 0.0 if seg2 == 0 else max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / seg2))
    return math.hypot(p[0] - (ax + t * dx), p[1] - (ay + t * dy))


def point_in_polygon(p: tuple[float, float], polygon: Sequence[Sequence[float]],
                     margin: float = 0.0) -> bool:
    """True when ``p`` is inside the polygon and at least ``margin`` from every edge."""
    x, y = p
    inside = False
    n = len(polygon)
    for i in range(n):
        x1, y1 = polygon[i][0], polygon[i][1]
        x2, y2 = polygon[(i + 1) % n][0], polygon[(i + 1) % n][1]
        if (y1 > y) != (y2 > y):
            xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
            if x < xc:
                inside = not inside
    if not inside:
        return False
    if margin <= 0:
        return True
    return all(_segment_distance(p, polygon[i], polygon[(i + 1) % n]) >= margin for i in range(n))


def inside_box(p: tuple[float, float], forward_range: tuple[float, float],
               left_range: tuple[float, float], margin: float = 0.0) -> bool:
    """True when ``p`` (forward, left) is inside the box shrunk by ``margin``."""
    return (forward_range[0] + margin <= p[0] <= forward_range[1] - margin
            and left_range[0] + margin <= p[1] <= left_range[1] - margin)
