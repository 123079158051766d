"""flightd's gap closing (:func:`flightd.perception.close_gaps`), compiled for the simulator.

Why: the numpy version builds every (return, partner) pair and every filled beam as arrays
— at the policy's 0.6 m over 45°, about a hundred thousand entries per 64 revolutions, which
made gap closing most of a batch's cost. This loop walks the same pairs in place. Same
answer, bit for bit: the window and the beams' ``cos``/``sin`` come from the numpy code
(``gap_window``, ``beam_trig``), every pair and filled beam is computed with the same
floating-point operations in the same order, and each return's partners are bounded without
the reference's arcsine by a bound 1e-9 looser, whose extra pairs all fail the distance test
(tests compare the two on random and simulated scans). The numpy version stays the reference
and the daemon's; the simulator hands this one to
:func:`flightd.perception.scan_to_observation` as its ``close_rows``.
"""

from __future__ import annotations

from functools import lru_cache

import numba
import numpy as np

from flightd.perception import beam_trig, gap_window


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _close_loop(r2, cos, sin, sin_half, K, width, range_max):  # pragma: no cover - compiled
    """Rows ``r2`` (rows, n), in place; ``cos``/``sin`` of the ``n + K`` beam angles,
    ``sin_half[k]`` = sin(k·Δθ/2)."""
    rows, n = r2.shape
    L = n + K
    w2 = width * width
    R = np.empty(L)  # the row as given, continued by its first K beams (offsets never wrap)
    X = np.empty(L)
    Y = np.empty(L)
    out = np.empty(L)  # the closed row, continued the same way (folded back at the end)
    for row in range(rows):
        for j in range(L):
            R[j] = r2[row, j if j < n else j - n]
            X[j] = R[j] * cos[j]
            Y[j] = R[j] * sin[j]
            out[j] = R[j]
        for j in range(n):
            r = R[j]
            if r >= range_max:
                continue
            # partners only up to sin(k·Δθ/2) ≤ width / (2·reff) (the reference's bound,
            # without its arcsin, and looser by 1e-9: the pairs past it fail d < width)
            reff = np.sqrt(r * max(r - width, 0.0))
            c = width / (2.0 * reff) + 1e-9 if reff > width / 2 else 2.0
            xe, ye = X[j], Y[j]
            deepest = R[j + 1]  # the farthest beam strictly between j and j + k
            for k in range(2, K + 1):
                if sin_half[k] > c:
                    break
                if k > 2:
                    deepest = max(deepest, R[j + k - 1])
                q = j + k  # < L
                ex = X[q] - xe
                ey = Y[q] - ye
                d2 = ex * ex + ey * ey
                if not (d2 < w2 and R[q] < range_max):
                    continue
                cross = xe * ey - ye * ex  # |cross| / |pq|: the line's distance from the sensor
                if not deepest * np.sqrt(d2) > abs(cross):
                    continue
                for beam in range(j + 1, q):  # branch-free, so it vectorises
                    s = cross / (cos[beam] * ey - sin[beam] * ex)  # the ray meets the line
                    out[beam] = min(out[beam], s if s > 0.0 else np.inf)
        for j in range(n):
            r2[row, j] = min(out[j], out[j + n]) if j < K else out[j]


@lru_cache(maxsize=8)
def _sin_half(n: int, K: int) -> np.ndarray:
    return np.sin(np.arange(K + 1) * (np.pi / n))


def close_rows(r2: np.ndarray, width_m: float, window_beams: int,
               range_max_m: float) -> np.ndarray:
    """:func:`flightd.perception._close_rows`, compiled: ``r2`` (rows, n) float64, in place."""
    K = gap_window(r2, width_m, window_beams)
    if not K:
        return r2
    n = r2.shape[1]
    cos, sin = beam_trig(n, K)
    _close_loop(r2, cos, sin, _sin_half(n, K), K, float(width_m), float(range_max_m))
    return r2
