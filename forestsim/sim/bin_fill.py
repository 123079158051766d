"""flightd's perception steps 1–4 (:func:`flightd.perception._bin_fill_rows`: body angles,
min-per-bin binning, invalid filling), compiled for the simulator.

Why: the numpy version spends a batch's time in a dozen whole-array passes and in
``np.minimum.at``, and the filling builds its runs as arrays; at 64 revolutions of 360
samples that was most of a simulator step's serial time. This loop does each row in one
pass. Same answer, bit for bit: every angle and range goes through the same floating-point
operations in the same order (``%`` on floats is ``np.mod``'s floored remainder, the bin is
``floor((a + w/2) / w)`` as there), and each run of empty bins takes the value the numpy
version gives it (tests compare the two on random and simulated revolutions). Blanked
sectors are left to the numpy version, which stays the reference and the daemon's.
"""

from __future__ import annotations

import numba
import numpy as np

from flightd.perception import PerceptionConfig, _bin_fill_rows, _check_shapes


@numba.njit(cache=True, nogil=True)
def _bin_fill_loop(angle, dist, sign, mount, n, max_gap, range_max,
                   out):  # pragma: no cover - compiled
    """Rows of ``angle`` (sensor CW degrees, finite) and ``dist`` (m, ≤ 0 or NaN: no
    return) → ``out`` (rows, n) filled beam ranges."""
    rows, S = dist.shape
    w = 360.0 / n
    half = w / 2.0
    left = np.empty(n, dtype=np.int64)  # each bin's nearest valid bin at or before it
    right = np.empty(n, dtype=np.int64)  # ... at or after it
    for row in range(rows):
        o = out[row]
        for k in range(n):
            o[k] = np.inf
        for j in range(S):
            d = dist[row, j]
            if not d > 0.0:  # no return (≤ 0, NaN)
                continue
            # mount + rel always: adding ±0 changes nothing that survives the wrap (the
            # numpy version skips it), and a branch here keeps the loop from being optimised
            rel = mount + sign * angle[row, j]
            # np.mod(rel, 360): for |rel| < 360 the remainder is rel itself (+0 for ±0),
            # or rel + 360 rounded once when negative; ``%`` elsewhere
            if -360.0 < rel < 360.0:
                a = rel + 360.0 if rel < 0.0 else (rel if rel > 0.0 else 0.0)
            else:
                a = rel % 360.0
            if a >= 360.0:
                a = 0.0
            x = a + half
            if x >= 360.0:
                x -= 360.0
            b = int(x / w)  # x ≥ 0: truncation is the floor
            if b >= n:
                b -= n
            o[b] = min(o[b], d)
        # an empty bin (inf) takes its valid neighbours' nearer range when the circular gap
        # between them is short, else range max; a row with no return is all range max.
        # Neighbours come from one pass each way, indices unwrapped (−n … 2n), so the
        # gap is their difference
        first = -1
        last = -1
        empty = 0
        for k in range(n):
            if o[k] < np.inf:
                last = k
                if first < 0:
                    first = k
            else:
                empty += 1
        if empty == 0:
            continue
        if first < 0:
            for k in range(n):
                o[k] = range_max
            continue
        carry = last - n
        for k in range(n):
            carry = k if o[k] < np.inf else carry
            left[k] = carry
        carry = first + n
        for k in range(n - 1, -1, -1):
            carry = k if o[k] < np.inf else carry
            right[k] = carry
        for k in range(n):
            if o[k] < np.inf:
                continue
            lk, rk = left[k], right[k]
            near = min(o[lk + n if lk < 0 else lk], o[rk - n if rk >= n else rk])
            o[k] = near if rk - lk - 1 <= max_gap else range_max


def bin_fill_rows(angle_cw_deg: np.ndarray, distance_m: np.ndarray,
                  cfg: PerceptionConfig) -> tuple[np.ndarray, tuple[int, ...]]:
    """:func:`flightd.perception._bin_fill_rows`, compiled (the numpy version where blanked
    sectors are configured, a revolution is empty or an angle is not finite)."""
    angle = np.asarray(angle_cw_deg, dtype=np.float64)
    dist = np.asarray(distance_m, dtype=np.float64)
    if (cfg.blanked_sectors_deg or dist.ndim == 0 or dist.size == 0
            or not np.isfinite(angle).all()):
        return _bin_fill_rows(angle, dist, cfg)
    _check_shapes(angle, dist, dist.shape)
    S = dist.shape[-1]
    a2 = np.ascontiguousarray(angle.reshape(-1, S))
    d2 = np.ascontiguousarray(dist.reshape(-1, S))
    out = np.empty((d2.shape[0], cfg.n_beams))
    _bin_fill_loop(a2, d2, 1.0 if cfg.upside_down else -1.0, float(cfg.mount_yaw_deg),
                   cfg.n_beams, int(cfg.max_fill_gap_beams), float(cfg.range_max_m), out)
    return out, dist.shape[:-1]
