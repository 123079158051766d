"""LiDAR velocity: the drone's true body velocity from two revolutions, and the trim that
makes the autopilot fly it. Pure numpy, no I/O, no clock: the caller passes scans and times.

Why: PX4 flies a body velocity setpoint with its *estimated* velocity and heading. With
SIH's GPS and inertial noise the estimate is off the truth by about 0.06 m/s along the
flight and 0.14 m/s across it (PX4 SITL, 60 flights), drifting over about a second, and the
heading by a few degrees. The drone then drifts towards a trunk while the command and the
velocity it reports say it does not; the policy sees the drift only in its ranges, late.
The trees do not move, so two revolutions a tenth of a second apart say how far the LiDAR
moved in its own frame, which is the airframe's. The trim is the difference between the
velocity the autopilot reports and that one, low-passed. The daemon adds it to the command
(so the autopilot's estimate meets the setpoint where the truth meets the policy's) and
subtracts it from the velocity the policy is given (so the policy sees the truth, as in
training).

Registration: point-to-line ICP (Censi 2008's error metric, Gauss–Newton on x, y, yaw),
current revolution onto the previous one, started from the reported velocity. Each previous
point's line is through its neighbours in scan order; pairs farther apart than a gate that
shrinks over the iterations are dropped, and the rest weighted by a Huber kernel, so a twig
or a ground return that moved with the airframe's tilt does not pull the fit. A fit whose
geometry constrains a direction weakly (one trunk, a wall) or with too few pairs gives no
measurement; the trim then holds, and fades after ``hold_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightd.errors import SettingError
from flightd.frames import lidar_cw_to_body_ccw_deg

#: scan-order offsets of the previous points each current point is matched among after
#: the first iteration's full search
NEIGHBOURS = np.arange(-2, 3)
#: the revolution period's low-pass gain per revolution
PERIOD_GAIN = 0.1


class OdometryError(SettingError):
    """A setting of :class:`OdometryConfig` out of range; ``field_name`` names it."""


@dataclass(frozen=True)
class OdometryConfig:
    """The LiDAR velocity and the trim. Defaults: an RPLIDAR A2 at 10 Hz among trees."""

    enabled: bool = True  # trim the command and the policy's velocity with the LiDAR's
    max_range_m: float = 8.0  # farther returns are sparse and noisy, and the ground's
    neighbour_m: float = 0.3  # a point's line runs through scan neighbours this close
    gate_m: tuple[float, float] = (0.3, 0.08)  # pair gate at the first and last iteration
    iterations: int = 6
    huber_m: float = 0.03  # residuals beyond weigh as |r| (range noise ≈ 1–2 cm)
    min_pairs: int = 40  # fewer matched points: no measurement
    min_information: float = 8.0  # least eigenvalue of the xy normal matrix (pairs of unit normals)
    time_constant_s: float = 0.3  # the trim's low-pass: the estimate drifts over ≈ 1 s
    outlier_m_s: float = 0.4  # a measurement this far from the trim is not believed
    max_trim_m_s: float = 0.4  # the trim's magnitude, at most
    hold_s: float = 1.0  # without measurements the trim holds this long, then fades
    fade_s: float = 1.0  # ... to zero over this time

    def __post_init__(self) -> None:
        if not 0.5 <= self.max_range_m <= 40.0:
            raise OdometryError(f"max_range_m must be in [0.5, 40], got {self.max_range_m}",
                                "max_range_m")
        if self.iterations < 1:
            raise OdometryError(f"iterations must be >= 1, got {self.iterations}", "iterations")
        if len(self.gate_m) != 2 or not 0.0 < self.gate_m[1] <= self.gate_m[0]:
            raise OdometryError(f"gate_m must be [first, last] with 0 < last <= first, "
                                f"got {list(self.gate_m)!r}", "gate_m")
        for name in ("neighbour_m", "huber_m", "time_constant_s", "outlier_m_s"):
            if not getattr(self, name) > 0.0:
                raise OdometryError(f"{name} must be > 0, got {getattr(self, name)}", name)
        for name in ("max_trim_m_s", "hold_s", "fade_s", "min_information"):
            if not getattr(self, name) >= 0.0:
                raise OdometryError(f"{name} must be >= 0, got {getattr(self, name)}", name)
        if self.min_pairs < 3:
            raise OdometryError(f"min_pairs must be >= 3, got {self.min_pairs}", "min_pairs")


def scan_points(angle_cw_deg: np.ndarray, distance_m: np.ndarray, cfg: OdometryConfig,
                mount_yaw_deg: float = 0.0, upside_down: bool = False,
                range_min_m: float = 0.15) -> np.ndarray:
    """A revolution's valid returns within ``max_range_m`` as (n, 2) body FLU points, in
    scan order (the order the neighbours' lines are drawn in)."""
    d = np.asarray(distance_m, dtype=np.float64)
    a = lidar_cw_to_body_ccw_deg(np.asarray(angle_cw_deg, dtype=np.float64), mount_yaw_deg,
                                 upside_down)
    ok = np.isfinite(d) & np.isfinite(a) & (d >= range_min_m) & (d <= cfg.max_range_m)
    a, d = np.radians(a[ok]), d[ok]
    order = np.argsort(a, kind="stable")
    a, d = a[order], d[order]
    return np.stack([d * np.cos(a), d * np.sin(a)], axis=1)


def _normals(p: np.ndarray, near: float) -> np.ndarray:
    """Unit normals of the scan's surface at each point (NaN where no neighbour is within
    ``near``): perpendicular to the chord through its two neighbours, or to the one there is."""
    prev = np.roll(p, 1, axis=0)
    nxt = np.roll(p, -1, axis=0)
    ok_p = np.hypot(*(prev - p).T) <= near
    ok_n = np.hypot(*(nxt - p).T) <= near
    a = np.where(ok_p[:, None], prev, p)
    b = np.where(ok_n[:, None], nxt, p)
    t = b - a
    L = np.hypot(t[:, 0], t[:, 1])
    n = np.stack([-t[:, 1], t[:, 0]], axis=1) / np.where(L > 0, L, np.nan)[:, None]
    n[~(ok_p | ok_n)] = np.nan
    return n


@dataclass(frozen=True)
class Registration:
    """The current revolution's pose in the previous one's frame: it moved by ``(x, y)``
    metres (body FLU of the previous revolution) and turned by ``yaw_rad`` (CCW);
    ``pairs`` matched points; ``information`` the least eigenvalue of the translation's
    normal matrix. ``ok``: good enough to measure with."""

    x: float
    y: float
    yaw_rad: float
    pairs: int
    information: float
    ok: bool


def register(prev: np.ndarray, cur: np.ndarray, guess_xy: tuple[float, float],
             cfg: OdometryConfig) -> Registration:
    """Point-to-line ICP of ``cur`` onto ``prev`` (both (n, 2) body points, scan order),
    started at a translation ``guess_xy`` and no turn."""
    x, y, th = float(guess_xy[0]), float(guess_xy[1]), 0.0
    if len(prev) < cfg.min_pairs or len(cur) < cfg.min_pairs:
        return Registration(x, y, th, 0, 0.0, False)
    nrm = _normals(prev, cfg.neighbour_m)
    has_n = np.isfinite(nrm[:, 0])
    P, N = prev[has_n], nrm[has_n]
    if len(P) < cfg.min_pairs:
        return Registration(x, y, th, 0, 0.0, False)
    g0, g1 = cfg.gate_m
    pairs, info = 0, 0.0
    cand = None  # (n_cur, len(NEIGHBOURS)) indices into P: about each one's first nearest
    for it in range(cfg.iterations):
        gate = g0 * (g1 / g0) ** (it / max(cfg.iterations - 1, 1))
        c, s = math.cos(th), math.sin(th)
        qx = c * cur[:, 0] - s * cur[:, 1] + x
        qy = s * cur[:, 0] + c * cur[:, 1] + y
        if cand is None:
            # brute force once (a few hundred points each): |q|² − 2 q·p + |p|². Later
            # iterations move the points by millimetres, so each one's nearest stays the
            # first one found or one of its neighbours along the previous scan
            d2 = (qx * qx + qy * qy)[:, None] - 2.0 * (np.stack([qx, qy], axis=1) @ P.T)
            d2 += (P * P).sum(axis=1)[None, :]
            j0 = np.argmin(d2, axis=1)
            cand = (j0[:, None] + NEIGHBOURS[None, :]) % len(P)
        d2 = (qx[:, None] - P[cand, 0]) ** 2 + (qy[:, None] - P[cand, 1]) ** 2
        best = np.argmin(d2, axis=1)
        rows = np.arange(len(best))
        j = cand[rows, best]
        keep = d2[rows, best] < gate * gate
        pairs = int(keep.sum())
        if pairs < cfg.min_pairs:
            return Registration(x, y, th, pairs, 0.0, False)
        j = j[keep]
        n = N[j]
        ex, ey = qx[keep] - P[j, 0], qy[keep] - P[j, 1]
        r = n[:, 0] * ex + n[:, 1] * ey
        # d(q)/d(yaw) = perp(q − t): the rotated current point
        rx, ry = qx[keep] - x, qy[keep] - y
        J = np.stack([n[:, 0], n[:, 1], n[:, 1] * rx - n[:, 0] * ry], axis=1)
        a = np.abs(r)
        w = np.where(a <= cfg.huber_m, 1.0, cfg.huber_m / np.maximum(a, 1e-12))
        H = (J * w[:, None]).T @ J
        info = float(np.linalg.eigvalsh(H[:2, :2])[0])
        try:
            delta = np.linalg.solve(H + 1e-9 * np.eye(3), -(J * w[:, None]).T @ r)
        except np.linalg.LinAlgError:
            return Registration(x, y, th, pairs, 0.0, False)
        x, y, th = x + float(delta[0]), y + float(delta[1]), th + float(delta[2])
    return Registration(x, y, th, pairs, info, info >= cfg.min_information)


class VelocityTrim:
    """The trim: (reported − LiDAR) body velocity, low-passed, held and faded without news.

    Feed it each revolution with :meth:`update` (its body points, its completion time and
    the body velocity the autopilot reported over the interval); read :attr:`trim`
    (m/s, body FLU). The command to send is the policy's plus the trim; the velocity to
    give the policy is the reported one minus it.
    """

    def __init__(self, cfg: OdometryConfig) -> None:
        self.cfg = cfg
        self.trim = (0.0, 0.0)
        self.lidar_velocity: tuple[float, float] | None = None  # the last measurement
        self._prev: np.ndarray | None = None
        self._prev_t: float | None = None
        self._last_good: float | None = None
        self._held = (0.0, 0.0)
        self._period: float | None = None
        self._prev_reported: tuple[float, float] | None = None

    def reset(self) -> None:
        """Forget everything (a new flight, or the LiDAR came back after a gap)."""
        self.__init__(self.cfg)

    def update(self, points: np.ndarray, t: float,
               reported: tuple[float, float] | None) -> tuple[float, float]:
        """One revolution: ``points`` (n, 2) body FLU, completed at ``t`` (s), when the
        autopilot reported body velocity ``reported`` (None: not known). Returns the trim."""
        cfg = self.cfg
        prev, prev_t = self._prev, self._prev_t
        # the LiDAR's velocity is the mean over the two revolutions' samples, one turn
        # apart: a window centred one period before this revolution's end, when the
        # previous revolution ended. The reported velocity of that moment is the one to
        # compare (this one's leads by a period: 0.1 m/s at 1 m/s², in every manoeuvre)
        then = self._prev_reported
        self._prev, self._prev_t = points, t
        self._prev_reported = (None if reported is None or not all(map(math.isfinite, reported))
                               else (float(reported[0]), float(reported[1])))
        self.lidar_velocity = None
        dt = None if prev_t is None else t - prev_t
        if dt is not None and 0.02 < dt < 0.5:
            # the scanner's period: two points at one angle are one turn apart, and a
            # host's stamps of a revolution jitter by milliseconds, so they are averaged
            p = self._period
            self._period = dt = dt if p is None else p + PERIOD_GAIN * (dt - p)
        else:
            dt = None
        if prev is not None and then is not None and dt is not None:
            vx, vy = then
            tx, ty = self.trim
            # the LiDAR's motion over dt, guessed from the velocity the trim says is true
            reg = register(prev, points, ((vx - tx) * dt, (vy - ty) * dt), cfg)
            if reg.ok:
                lx, ly = reg.x / dt, reg.y / dt
                self.lidar_velocity = (lx, ly)
                ex, ey = vx - lx, vy - ly
                if math.hypot(ex - tx, ey - ty) <= cfg.outlier_m_s:
                    k = min(1.0, dt / cfg.time_constant_s)
                    tx, ty = tx + k * (ex - tx), ty + k * (ey - ty)
                    m = math.hypot(tx, ty)
                    if m > cfg.max_trim_m_s:
                        tx, ty = tx * cfg.max_trim_m_s / m, ty * cfg.max_trim_m_s / m
                    self.trim = self._held = (tx, ty)
                    self._last_good = t
                    return self.trim
        # no measurement: hold, then fade to zero
        if self._last_good is None:
            self.trim = (0.0, 0.0)
        else:
            age = t - self._last_good - cfg.hold_s
            f = 1.0 if age <= 0.0 else max(0.0, 1.0 - age / max(cfg.fade_s, 1e-9))
            self.trim = (self._held[0] * f, self._held[1] * f)
        return self.trim
