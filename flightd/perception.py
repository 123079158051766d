"""One LiDAR revolution → the policy's observation. Pure numpy, no I/O.

This module is the single implementation of the scan → observation step. The daemon
runs it on real RPLIDAR revolutions; ``forestsim`` runs it on simulated ones, so a
policy is trained on exactly the observation it will see in flight.

Steps (each documented where it is implemented):

1. sensor angles (RPLIDAR clockwise) → body CCW angles, with the mounting yaw and the
   upside-down flag (:mod:`flightd.frames`);
2. samples in *blanked sectors* (the drone's own arms and legs) are dropped;
3. **min-per-bin** binning into the policy's ``n_beams`` beams: beam ``k`` covers body
   angles ``[k·w − w/2, k·w + w/2)`` with ``w = 360/n``, and keeps the nearest return —
   the conservative choice for obstacle avoidance;
4. invalid filling: a bin with no valid return takes the nearer of its two valid
   neighbours when the gap is short (≤ ``max_fill_gap_beams``: a dropout on a trunk)
   or lies in a blanked sector; a longer run of empty bins is open space → range max;
5. normalisation ``(r − h) / h`` with ``h = range_max / 2`` (the paper's eq. 4), so
   16 m → +1 and 0 m → −1.

All functions accept a leading batch dimension: ``(..., samples)`` → ``(..., n_beams)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from flightd.frames import lidar_cw_to_body_ccw_deg


class PerceptionError(ValueError):
    """A scan or a perception setting that cannot be turned into an observation."""


@dataclass(frozen=True)
class PerceptionConfig:
    """How a revolution becomes an observation. Defaults: the RPLIDAR A2 and the paper."""

    n_beams: int = 360
    range_min_m: float = 0.15
    range_max_m: float = 16.0
    mount_yaw_deg: float = 0.0
    upside_down: bool = False
    # (start, end) body CCW degrees, inclusive, may wrap through 0 (e.g. (350, 10)).
    blanked_sectors_deg: tuple[tuple[float, float], ...] = field(default_factory=tuple)
    max_fill_gap_beams: int = 2

    def __post_init__(self) -> None:
        if self.n_beams < 4:
            raise PerceptionError(f"n_beams must be >= 4, got {self.n_beams}")
        if not (0.0 <= self.range_min_m < self.range_max_m):
            raise PerceptionError(
                f"need 0 <= range_min_m < range_max_m, got {self.range_min_m}, {self.range_max_m}"
            )
        if self.max_fill_gap_beams < 0:
            raise PerceptionError("max_fill_gap_beams must be >= 0")
        for sector in self.blanked_sectors_deg:
            if len(sector) != 2:
                raise PerceptionError(f"blanked sector {sector!r} must be (start_deg, end_deg)")

    @property
    def beam_width_deg(self) -> float:
        return 360.0 / self.n_beams

    @property
    def half_range_m(self) -> float:
        return self.range_max_m / 2.0

    def beam_angles_deg(self) -> np.ndarray:
        """Body CCW angle of each beam's centre."""
        return np.arange(self.n_beams) * self.beam_width_deg

    def blanked_beams(self) -> np.ndarray:
        """Boolean mask of beams whose centre lies in a blanked sector."""
        return in_sectors(self.beam_angles_deg(), self.blanked_sectors_deg)


def in_sectors(angle_deg: np.ndarray, sectors: Sequence[tuple[float, float]]) -> np.ndarray:
    """True where ``angle_deg`` (body CCW) lies in any (start, end) sector, wrapping at 360."""
    a = np.mod(np.asarray(angle_deg, dtype=np.float64), 360.0)
    mask = np.zeros(a.shape, dtype=bool)
    for start, end in sectors:
        s, e = float(start) % 360.0, float(end) % 360.0
        if s <= e:
            mask |= (a >= s) & (a <= e)
        else:  # wraps through 0
            mask |= (a >= s) | (a <= e)
    return mask


def bin_min(
    angle_ccw_deg: np.ndarray, distance_m: np.ndarray, valid: np.ndarray, n_beams: int
) -> np.ndarray:
    """Min-per-bin binning. Returns ``(..., n_beams)`` metres, ``inf`` where a bin got no sample."""
    angle = np.asarray(angle_ccw_deg, dtype=np.float64)
    dist = np.asarray(distance_m, dtype=np.float64)
    if angle.shape != dist.shape or np.shape(valid) != dist.shape:
        raise PerceptionError(
            f"angle, distance and valid arrays differ in shape: {angle.shape}, {dist.shape}, "
            f"{np.shape(valid)}"
        )
    lead = dist.shape[:-1]
    rows = int(np.prod(lead)) if lead else 1
    width = 360.0 / n_beams
    idx = np.floor(np.mod(angle + width / 2.0, 360.0) / width).astype(np.int64) % n_beams
    flat_idx = (np.arange(rows).reshape(-1, 1) * n_beams + idx.reshape(rows, -1))[
        np.asarray(valid).reshape(rows, -1)
    ]
    out = np.full(rows * n_beams, np.inf)
    np.minimum.at(out, flat_idx, dist.reshape(rows, -1)[np.asarray(valid).reshape(rows, -1)])
    return out.reshape(*lead, n_beams)


def fill_invalid(
    ranges: np.ndarray, range_max_m: float, max_gap: int, always_fill: np.ndarray | None = None
) -> np.ndarray:
    """Fill ``inf`` bins (circularly): short gaps and ``always_fill`` bins take the nearer
    valid neighbour; long gaps are open space (``range_max_m``). A scan with no valid bin
    at all becomes all ``range_max_m`` — the caller decides whether that is a fault."""
    r = np.asarray(ranges, dtype=np.float64)
    n = r.shape[-1]
    lead = r.shape[:-1]
    r2 = r.reshape(-1, n)
    valid = np.isfinite(r2)
    out = r2.copy()
    if valid.all():
        return out.reshape(r.shape)
    ext_valid = np.concatenate([valid, valid], axis=1)
    pos = np.arange(2 * n)
    prev = np.maximum.accumulate(np.where(ext_valid, pos, -1), axis=1)[:, n:]  # for p = j + n
    nxt = np.minimum.accumulate(np.where(ext_valid, pos, 4 * n)[:, ::-1], axis=1)[:, ::-1][:, :n]
    any_valid = valid.any(axis=1, keepdims=True)
    prev_c = np.clip(prev, 0, 2 * n - 1) % n
    nxt_c = np.clip(nxt, 0, 2 * n - 1) % n
    rows = np.arange(r2.shape[0]).reshape(-1, 1)
    neighbour = np.minimum(r2[rows, prev_c], r2[rows, nxt_c])
    gap = (nxt + n) - prev - 1  # length of the run of empty bins containing j
    short = gap <= max_gap
    if always_fill is not None:
        short = short | np.broadcast_to(np.asarray(always_fill, dtype=bool), short.shape)
    fill = np.where(short & any_valid, neighbour, range_max_m)
    out = np.where(valid, r2, fill)
    return out.reshape(*lead, n)


def normalise(ranges_m: np.ndarray, range_max_m: float) -> np.ndarray:
    """The paper's eq. (4): ``(r − h) / h`` with ``h = range_max/2``, clipped to [−1, 1]."""
    h = range_max_m / 2.0
    return np.clip((np.asarray(ranges_m, dtype=np.float64) - h) / h, -1.0, 1.0).astype(np.float32)


def scan_to_ranges(
    angle_cw_deg: np.ndarray, distance_m: np.ndarray, cfg: PerceptionConfig
) -> np.ndarray:
    """Steps 1–4: raw revolution (sensor CW angles, metres, 0 = invalid) → beam ranges (m)."""
    dist = np.asarray(distance_m, dtype=np.float64)
    angle_body = lidar_cw_to_body_ccw_deg(angle_cw_deg, cfg.mount_yaw_deg, cfg.upside_down)
    valid = np.isfinite(dist) & (dist > 0.0)
    if cfg.blanked_sectors_deg:
        valid &= ~in_sectors(angle_body, cfg.blanked_sectors_deg)
    clipped = np.clip(np.where(valid, dist, 0.0), cfg.range_min_m, cfg.range_max_m)
    binned = bin_min(angle_body, clipped, valid, cfg.n_beams)
    always = cfg.blanked_beams() if cfg.blanked_sectors_deg else None
    return fill_invalid(binned, cfg.range_max_m, cfg.max_fill_gap_beams, always)


def scan_to_observation(
    angle_cw_deg: np.ndarray, distance_m: np.ndarray, cfg: PerceptionConfig
) -> np.ndarray:
    """The whole pipeline: raw revolution → float32 observation in [−1, 1]."""
    return normalise(scan_to_ranges(angle_cw_deg, distance_m, cfg), cfg.range_max_m)


def valid_fraction(distance_m: np.ndarray) -> float:
    """Share of samples that carry a range (for health monitoring)."""
    d = np.asarray(distance_m)
    return float(np.count_nonzero(np.isfinite(d) & (d > 0))) / max(1, d.size)
