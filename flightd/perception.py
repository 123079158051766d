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
5. gap closing (``close_gaps_m`` > 0, the policy's contract sets it): a gap narrower than
   the drone can fly, between two returns, reads as the wall joining them
   (:func:`close_gaps`) — so a shrub's scattered twigs read as one bush, and two trunks
   too close to pass between as one obstacle;
6. normalisation ``(r − h) / h`` with ``h = range_max / 2`` (the paper's eq. 4), so
   16 m → +1 and 0 m → −1.

All functions accept a leading batch dimension: ``(..., samples)`` → ``(..., n_beams)``.

Speed: the simulator calls this on batches of revolutions thousands of times a second, so
the batch path avoids per-row Python work, ``np.mod`` and large temporaries, while giving
the same bits as the plain reference in ``tests/perception_reference.py`` (policies were trained
on those bits).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from flightd.frames import _mod360, lidar_cw_to_body_ccw_deg

#: The widest angle between two returns whose gap :func:`close_gaps` closes, by default:
#: a 0.6 m gap subtends 45° at 0.78 m, inside the velocity shield's stopping distance.
CLOSE_GAPS_WINDOW_DEG = 45.0


class PerceptionError(ValueError):
    """A scan or a perception setting that cannot be turned into an observation;
    ``field_name`` names the setting, where one is at fault."""

    def __init__(self, message: str, field_name: str | None = None) -> None:
        super().__init__(message)
        self.field_name = field_name


@dataclass(frozen=True)
class PerceptionConfig:
    """How a revolution becomes an observation. Defaults: the RPLIDAR A2 and the paper."""

    n_beams: int = 360
    range_min_m: float = 0.15
    range_max_m: float = 16.0
    mount_yaw_deg: float = 0.0
    upside_down: bool = False
    # (start, end) body CCW degrees, inclusive, may wrap through 0 (e.g. (350, 10)).
    blanked_sectors_deg: tuple[tuple[float, float], ...] = ()
    max_fill_gap_beams: int = 2
    # Gap closing (step 5): gaps narrower than close_gaps_m between two returns at most
    # close_gaps_window_deg apart read as closed. None: as the policy's contract says (the
    # daemon resolves it when it loads the policy); here, None and 0 leave the scan as is.
    close_gaps_m: float | None = None
    close_gaps_window_deg: float | None = None

    def __post_init__(self) -> None:
        if self.n_beams < 4:
            raise PerceptionError(f"n_beams must be >= 4, got {self.n_beams}", "n_beams")
        if self.range_min_m < 0:
            raise PerceptionError(f"range_min_m must be >= 0, got {self.range_min_m}",
                                  "range_min_m")
        if not self.range_min_m < self.range_max_m:
            raise PerceptionError(f"need range_min_m < range_max_m, got {self.range_min_m}, "
                                  f"{self.range_max_m}", "range_max_m")
        if self.max_fill_gap_beams < 0:
            raise PerceptionError(f"max_fill_gap_beams must be >= 0, got "
                                  f"{self.max_fill_gap_beams}", "max_fill_gap_beams")
        if self.close_gaps_m is not None and not 0.0 <= self.close_gaps_m <= 2.0:
            raise PerceptionError(f"close_gaps_m must be in [0, 2] m, got {self.close_gaps_m}",
                                  "close_gaps_m")
        w = self.close_gaps_window_deg
        if w is not None and not 0.0 < w <= 90.0:
            raise PerceptionError(f"close_gaps_window_deg must be in (0, 90], got {w}",
                                  "close_gaps_window_deg")
        for sector in self.blanked_sectors_deg:
            if len(sector) != 2:
                raise PerceptionError(f"blanked sector {sector!r} must be (start_deg, end_deg)",
                                      "blanked_sectors_deg")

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

    @property
    def close_gaps_window_beams(self) -> int:
        """The gap closing's window in beams (:data:`CLOSE_GAPS_WINDOW_DEG` when unset)."""
        w = CLOSE_GAPS_WINDOW_DEG if self.close_gaps_window_deg is None \
            else self.close_gaps_window_deg
        return math.floor(w / self.beam_width_deg + 1e-9)


def in_sectors(angle_deg: np.ndarray, sectors: Sequence[tuple[float, float]]) -> np.ndarray:
    """True where ``angle_deg`` (body CCW) lies in any (start, end) sector, wrapping at 360."""
    a = np.asarray(angle_deg, dtype=np.float64)
    return _in_sectors_wrapped(_mod360(a) if a.ndim else np.mod(a, 360.0), sectors)


def _in_sectors_wrapped(a: np.ndarray, sectors: Sequence[tuple[float, float]]) -> np.ndarray:
    """:func:`in_sectors` for angles already in [0, 360) (``np.mod`` would return them as is)."""
    mask = np.zeros(a.shape, dtype=bool)
    for start, end in sectors:
        s, e = float(start) % 360.0, float(end) % 360.0
        if s <= e:
            mask |= (a >= s) & (a <= e)
        else:  # wraps through 0
            mask |= (a >= s) | (a <= e)
    return mask


@lru_cache(maxsize=64)
def _blanked_beams(n_beams: int, sectors: tuple[tuple[float, float], ...]) -> np.ndarray:
    """:meth:`PerceptionConfig.blanked_beams`, computed once per setting (read-only)."""
    mask = in_sectors(np.arange(n_beams) * (360.0 / n_beams), sectors)
    mask.flags.writeable = False
    return mask


@lru_cache(maxsize=64)
def _bin_offsets(rows: int, n_beams: int, dtype: type) -> np.ndarray:
    """``[[−T], [n − T], [2n − T], …]`` with ``T = rows·n``: each row's first flat bin,
    less ``T`` (see :func:`_bin_min_rows`). Read-only, shared between calls."""
    off = (np.arange(rows, dtype=dtype) * n_beams - rows * n_beams).reshape(rows, 1)
    off.flags.writeable = False
    return off


def _check_shapes(angle: np.ndarray, dist: np.ndarray, valid_shape: tuple[int, ...]) -> None:
    if angle.shape != dist.shape or valid_shape != dist.shape:
        raise PerceptionError(
            f"angle, distance and valid arrays differ in shape: {angle.shape}, {dist.shape}, "
            f"{valid_shape}"
        )


def _rows(a: np.ndarray) -> tuple[int, int]:
    """(rows, samples per row) of a ``(..., samples)`` array; a scalar is one sample."""
    return (math.prod(a.shape[:-1]), a.shape[-1]) if a.ndim else (1, 1)


def bin_min(
    angle_ccw_deg: np.ndarray, distance_m: np.ndarray, valid: np.ndarray, n_beams: int
) -> np.ndarray:
    """Min-per-bin binning. Returns ``(..., n_beams)`` metres, ``inf`` where a bin got no sample."""
    angle = np.asarray(angle_ccw_deg, dtype=np.float64)
    dist = np.asarray(distance_m, dtype=np.float64)
    _check_shapes(angle, dist, np.shape(valid))
    rows, samples = _rows(dist)
    x = angle.reshape(rows, samples) + (360.0 / n_beams) / 2.0
    ok = np.asarray(valid, dtype=bool).reshape(rows, samples)
    # invalid samples may hold anything (NaN: np.minimum.at would warn about it)
    d2 = np.where(ok, dist.reshape(rows, samples), np.inf)
    out = _bin_min_rows(_mod360(x), d2, ok, n_beams)
    return out.reshape(*dist.shape[:-1], n_beams)


def _bin_min_rows(
    shifted_deg: np.ndarray, dist: np.ndarray, valid: np.ndarray, n_beams: int
) -> np.ndarray:
    """:func:`bin_min` on ``(rows, samples)`` arrays, ``shifted_deg = mod(angle + w/2, 360)``
    (a scratch array, overwritten). Returns ``(rows, n_beams)``.

    The bin is ``floor(shifted / w) mod n``; the integer ``mod n`` is needed only where
    rounding gives ``n`` or the angle is NaN. Invalid samples go to one extra, dropped bin,
    so a single ``np.minimum.at`` over contiguous arrays does the whole batch.
    """
    rows = shifted_deg.shape[0]
    x = shifted_deg
    x /= 360.0 / n_beams
    np.floor(x, out=x)
    total = rows * n_beams
    itype, utype = (np.int32, np.uint32) if 2 * total < 2**31 else (np.int64, np.uint64)
    idx = x.astype(itype)
    if idx.size and idx.view(utype).max() >= n_beams:  # negative (NaN) or n
        bad = (idx < 0) | (idx >= n_beams)
        idx[bad] = x[bad].astype(np.int64) % n_beams
    idx += _bin_offsets(rows, n_beams, itype)  # flat bin − total
    np.multiply(idx, valid, out=idx)  # invalid: 0
    idx += total  # valid: flat bin; invalid: the extra bin
    out = np.full(total + 1, np.inf)
    np.minimum.at(out, idx.reshape(-1), dist.reshape(-1))
    return out[:total].reshape(rows, n_beams)


def fill_invalid(
    ranges: np.ndarray, range_max_m: float, max_gap: int, always_fill: np.ndarray | None = None
) -> np.ndarray:
    """Fill ``inf`` bins (circularly): short gaps and ``always_fill`` bins take the nearer
    valid neighbour; long gaps are open space (``range_max_m``). A scan with no valid bin
    at all becomes all ``range_max_m`` — the caller decides whether that is a fault."""
    r = np.asarray(ranges, dtype=np.float64)
    n = r.shape[-1]
    out = r.reshape(-1, n).copy()
    return _fill_rows(out, range_max_m, max_gap, always_fill).reshape(r.shape)


def _fill_rows(
    r2: np.ndarray, range_max_m: float, max_gap: int, always_fill: np.ndarray | None
) -> np.ndarray:
    """:func:`fill_invalid` on ``(rows, n)``, in place, run by run instead of bin by bin:
    each circular run of empty bins takes one fill value, decided by its two valid
    neighbours and its length (a "valid" sentinel before every row keeps runs in one row).
    """
    rows, n = r2.shape
    w = n + 1
    g = np.ones(rows * w + 1, dtype=bool)  # [sentinel, row 0, sentinel, row 1, …, sentinel]
    valid = g[:-1].reshape(rows, w)[:, 1:]
    np.isfinite(r2, out=valid)
    change = np.flatnonzero(g[1:] != g[:-1])  # g[c] != g[c + 1]
    if not change.size:
        return r2
    row = change[0::2] // w
    start = change[0::2] - row  # flat bin: g index row·w + 1 + col → row·n + col
    end = change[1::2] - row - 1  # last empty bin of the run
    row0 = row * n
    first = valid.argmax(axis=1)  # first valid bin of each row (0 when none)
    last = (n - 1) - valid[:, ::-1].argmax(axis=1)
    left = np.where(start > row0, start - 1, row0 + last[row])
    right = np.where(end < row0 + (n - 1), end + 1, row0 + first[row])
    gap = right - left - 1  # empty bins between the neighbours, circularly
    gap[gap < 0] += n
    flat = r2.reshape(-1)
    neighbour = np.minimum(flat[left], flat[right])
    lengths = end - start + 1
    any_valid = lengths < n  # a run as long as the row: no valid bin at all
    per_bin = np.repeat(np.where((gap <= max_gap) & any_valid, neighbour, range_max_m), lengths)
    empty = ~valid
    if always_fill is not None:
        always = np.broadcast_to(np.asarray(always_fill, dtype=bool), r2.shape)[empty]
        if always.any():
            nearer = np.repeat(np.where(any_valid, neighbour, range_max_m), lengths)
            per_bin = np.where(always, nearer, per_bin)
    r2[empty] = per_bin
    return r2


def close_gaps(ranges: np.ndarray, width_m: float, window_beams: int,
               range_max_m: float) -> np.ndarray:
    """Close the gaps a drone cannot fly through. Beams ``(..., n)`` in metres, beam ``k``
    at ``k·360/n`` degrees; a beam at ``range_max_m`` or beyond has no return.

    For every two returns ``p``, ``q`` at most ``window_beams`` beams apart (CCW from ``p``)
    and less than ``width_m`` apart in the plane, every beam between them reads at most the
    range at which it crosses the segment ``pq``. Why: the nearest-return scan shows a gap
    between two twigs of a shrub, or between two close trunks, as deep as whatever lies
    behind it; a policy and the velocity shield then steer into it, and the drone sticks
    there. Closed, the gap reads as the wall it is to a drone that needs ``width_m``. A
    surface seen by consecutive beams is unchanged: the chord of two of its points lies
    behind it. Pairs are judged on the ranges as given, not on ranges already closed.
    """
    r = np.asarray(ranges, dtype=np.float64)
    n = r.shape[-1]
    out = r.reshape(-1, n).copy()
    return _close_rows(out, width_m, window_beams, range_max_m).reshape(r.shape)


def gap_window(r2: np.ndarray, width_m: float, window_beams: int) -> int:
    """The widest CCW pair offset K that :func:`close_gaps` tests on rows ``r2`` (``(rows, n)``),
    or 0 when nothing can close (offsets below 2 have no beam between them)."""
    K = min(window_beams, r2.shape[1] // 2 - 1)
    return K if K >= 2 and width_m > 0 and r2.size else 0


@lru_cache(maxsize=8)
def beam_trig(n: int, K: int) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of beam ``k``'s angle ``k·2π/n`` for ``k < n + K`` (read-only): every
    implementation of the gap closing takes the same numbers."""
    th = np.arange(n + K) * (2.0 * np.pi / n)
    cos, sin = np.cos(th), np.sin(th)
    cos.flags.writeable = sin.flags.writeable = False
    return cos, sin


def _close_rows(r2: np.ndarray, width_m: float, window_beams: int,
                range_max_m: float) -> np.ndarray:
    """:func:`close_gaps` on ``(rows, n)``, in place, all pairs at once (the reference; the
    simulator flies a compiled loop with the same answer, forestsim.sim.close_gaps). Each
    return is paired only up to the widest CCW offset at which a partner can be nearer than
    ``width_m`` — ``4·r·r'·sin²(α/2) ≤ width²`` with ``r' ≥ r − width`` — so far returns,
    the most, cost a few pairs each; a pair is kept only where a beam between reads beyond
    the line joining it (a range-maximum table over the row), and only those fill their
    beams."""
    K = gap_window(r2, width_m, window_beams)
    if not K:
        return r2
    n = r2.shape[1]
    dth = 2.0 * np.pi / n
    cos, sin = beam_trig(n, K)
    L = n + K  # each row continued by its first K beams, so offsets never wrap
    ext = np.concatenate([r2, r2[:, :K]], axis=1)
    R = ext.reshape(-1)
    X = (ext * cos).reshape(-1)
    Y = (ext * sin).reshape(-1)
    reff = np.sqrt(r2 * np.maximum(r2 - width_m, 0.0))
    half = np.full(r2.shape, np.pi / 2)
    far = reff > width_m / 2
    half[far] = np.arcsin(width_m / (2.0 * reff[far]))
    kmax = np.minimum(np.floor(2.0 * half / dth + 1e-9), K).astype(np.int64)
    kmax[r2 >= range_max_m] = 0
    kflat = kmax.reshape(-1)
    j0 = np.flatnonzero(kflat >= 2)
    if not len(j0):
        return r2
    cnt = kflat[j0] - 1  # its partners at offsets 2 … kmax
    e = (j0 // n) * L + j0 % n
    ends = np.cumsum(cnt)
    ep = np.repeat(e, cnt)
    kp = np.arange(ends[-1]) - np.repeat(ends - cnt, cnt) + 2
    q = ep + kp
    ex = X[q] - X[ep]
    ey = Y[q] - Y[ep]
    d2 = ex * ex + ey * ey
    near = np.flatnonzero((d2 < width_m * width_m) & (R[q] < range_max_m))
    if not len(near):
        return r2
    ep, kp, ex, ey, d2 = ep[near], kp[near], ex[near], ey[near], d2[near]
    # the farthest beam strictly between each pair: a sparse table of maxima over R
    levels = [R]
    while 2 ** len(levels) <= K - 1:
        h = 2 ** (len(levels) - 1)
        prev = levels[-1]
        nxt = prev.copy()
        np.maximum(prev[:-h], prev[h:], out=nxt[:-h])
        levels.append(nxt)
    span = kp - 1
    lev = np.floor(np.log2(span)).astype(np.int64)
    table = np.stack(levels)
    deepest = np.maximum(table[lev, ep + 1], table[lev, ep + 1 + span - (1 << lev)])
    cross = X[ep] * ey - Y[ep] * ex  # |cross| / |pq|: the line's distance from the sensor
    hit = np.flatnonzero(deepest * np.sqrt(d2) > np.abs(cross))
    if not len(hit):
        return r2
    ep, kp, ex, ey, cross = ep[hit], kp[hit], ex[hit], ey[hit], cross[hit]
    m = kp - 1
    ends = np.cumsum(m)
    rep = np.repeat(np.arange(len(ep)), m)
    off = np.arange(ends[-1]) - np.repeat(ends - m, m) + 1
    row, j = np.divmod(ep[rep], L)
    beam = j + off
    den = cos[beam] * ey[rep] - sin[beam] * ex[rep]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = cross[rep] / den  # where each beam's ray meets the line through p and q
    s[~(s > 0.0)] = np.inf
    beam[beam >= n] -= n
    np.minimum.at(r2.reshape(-1), row * n + beam, s)
    return r2


def normalise(ranges_m: np.ndarray, range_max_m: float) -> np.ndarray:
    """The paper's eq. (4): ``(r − h) / h`` with ``h = range_max/2``, clipped to [−1, 1]."""
    x = np.subtract(np.asarray(ranges_m, dtype=np.float64), range_max_m / 2.0)
    return _normalise_inplace(x, range_max_m)


def _normalise_inplace(x: np.ndarray, range_max_m: float, centred: bool = True,
                       bounded: bool = False) -> np.ndarray:
    """:func:`normalise` on a float64 scratch array, which is overwritten; ``centred``:
    ``h`` was already subtracted. Dividing by a power of two ``h`` (16 m → 8) is a
    multiplication by its exact reciprocal: the same correctly rounded result, cheaper.
    ``bounded``: ``x`` already lies in [0, range_max] (not centred), so the result lies in
    [−1, 1] without the clip — rounding is monotonic, and ``range_max − h`` is ``h``."""
    h = range_max_m / 2.0
    if not centred:
        x -= h
    if math.frexp(h)[0] == 0.5:
        x *= 1.0 / h
    else:
        x /= h
    if not bounded:
        x.clip(-1.0, 1.0, out=x)
    return x.astype(np.float32)


def _bin_fill_rows(
    angle_cw_deg: np.ndarray, distance_m: np.ndarray, cfg: PerceptionConfig
) -> tuple[np.ndarray, tuple[int, ...]]:
    """Steps 1–4 on ``(..., samples)`` arrays → ``(ranges, lead)``: the filled beam ranges
    (rows, n_beams) in metres, a fresh array with no ``inf`` left, and the leading shape."""
    dist = np.asarray(distance_m, dtype=np.float64)
    angle_body = np.asarray(
        lidar_cw_to_body_ccw_deg(angle_cw_deg, cfg.mount_yaw_deg, cfg.upside_down)
    )
    _check_shapes(angle_body, dist, dist.shape)
    rows, samples = _rows(dist)
    d2 = dist.reshape(rows, samples)
    body = angle_body.reshape(rows, samples)  # a fresh array: used as scratch below
    # valid: finite and > 0. A +inf sample that passes ``> 0`` changes no minimum, so it
    # is as good as invalid; only NaN must not reach np.minimum.at (it would warn)
    valid = d2 > 0.0
    if d2.size and not d2.max() < np.inf:  # rare: +inf or NaN present
        d2 = np.where(valid, d2, np.inf)
    if cfg.blanked_sectors_deg:
        valid &= ~_in_sectors_wrapped(body, cfg.blanked_sectors_deg)
    # body angles are in [0, 360): mod(a + w/2, 360) is one exact subtraction where needed
    body += cfg.beam_width_deg / 2.0
    np.subtract(body, 360.0, out=body, where=body >= 360.0)
    # clipping after binning gives the same bits as clipping each sample (it is monotonic)
    ranges = _bin_min_rows(body, d2, valid, cfg.n_beams)
    always = (
        _blanked_beams(cfg.n_beams, tuple(map(tuple, cfg.blanked_sectors_deg)))
        if cfg.blanked_sectors_deg
        else None
    )
    _fill_rows(ranges, cfg.range_max_m, cfg.max_fill_gap_beams, always)
    return ranges, dist.shape[:-1]


def scan_to_ranges(
    angle_cw_deg: np.ndarray, distance_m: np.ndarray, cfg: PerceptionConfig,
    close_rows=_close_rows, bin_fill_rows=_bin_fill_rows,
) -> np.ndarray:
    """Steps 1–5: raw revolution (sensor CW angles, metres, 0 = invalid) → beam ranges (m).
    ``close_rows`` and ``bin_fill_rows``: the implementations of step 5 and of steps 1–4
    (the simulator's are compiled, with the same answer)."""
    ranges, lead = bin_fill_rows(angle_cw_deg, distance_m, cfg)
    if cfg.close_gaps_m:
        close_rows(ranges, cfg.close_gaps_m, cfg.close_gaps_window_beams, cfg.range_max_m)
    ranges.clip(cfg.range_min_m, cfg.range_max_m, out=ranges)
    return ranges.reshape(*lead, cfg.n_beams)


def scan_to_observation(
    angle_cw_deg: np.ndarray, distance_m: np.ndarray, cfg: PerceptionConfig,
    close_rows=_close_rows, bin_fill_rows=_bin_fill_rows,
) -> np.ndarray:
    """The whole pipeline: raw revolution → float32 observation in [−1, 1]."""
    # scan_to_ranges returns a fresh array, clipped to [range_min ≥ 0, range_max]:
    # normalise it in place
    return _normalise_inplace(
        scan_to_ranges(angle_cw_deg, distance_m, cfg, close_rows, bin_fill_rows),
        cfg.range_max_m, centred=False, bounded=True)


def valid_fraction(distance_m: np.ndarray) -> float:
    """Share of samples that carry a range (for health monitoring)."""
    d = np.asarray(distance_m)
    return float(np.count_nonzero(np.isfinite(d) & (d > 0))) / max(1, d.size)
