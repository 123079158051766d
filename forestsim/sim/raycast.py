"""Exact 2D ray–circle casting, vectorised over a batch of worlds.

Brute force would test every beam against every tree in range (≈ 140 trees × 360
beams per world). A tree of radius r at distance d covers only the beams whose angle is
within ``asin(r/d)`` of its bearing, so we first compute each tree's angular interval,
expand (tree, beam) pairs for just those beams, and solve the exact intersection for
each pair — about 50× fewer tests, with the same answer as brute force (tests check it,
including at 0/90/180/270°). The nearest hit per beam is a ``minimum.at`` scatter.

Intersection: ray ``o + t·u`` (|u| = 1) and circle ``|p − c| = r``: with ``w = c − o``,
``b = w·u``, ``q = |w|² − r²``, the first hit is ``t = b − √(b² − q)`` when ``b² ≥ q``
and ``t ≥ 0``; an origin inside a trunk (q < 0) sees it at 0.
"""

from __future__ import annotations

import math

import numpy as np


def ray_circle_t(
    ox: np.ndarray, oy: np.ndarray, ux: np.ndarray, uy: np.ndarray,
    cx: np.ndarray, cy: np.ndarray, r: np.ndarray,
) -> np.ndarray:
    """Distance along each ray to its circle, ``inf`` on a miss (element-wise)."""
    wx, wy = cx - ox, cy - oy
    b = wx * ux + wy * uy
    q = wx * wx + wy * wy - r * r
    disc = b * b - q
    with np.errstate(invalid="ignore"):
        t = b - np.sqrt(disc)
    hit = (disc >= 0) & ((t >= 0) | (q < 0))
    return np.where(hit, np.maximum(t, 0.0), np.inf)


def cast_brute(
    origins: np.ndarray, angles_rad: np.ndarray, tree_xy: np.ndarray, tree_r: np.ndarray
) -> np.ndarray:
    """Reference: every beam against every tree. ``origins`` (S, M, 2) or (S, 2);
    ``angles_rad`` (S, M) body CCW; trees (S, K, 2) and (S, K). Returns (S, M)."""
    o = np.broadcast_to(origins[:, None, :] if origins.ndim == 2 else origins,
                        (*angles_rad.shape, 2))
    ux, uy = np.cos(angles_rad)[..., None], np.sin(angles_rad)[..., None]
    t = ray_circle_t(o[..., 0:1], o[..., 1:2], ux, uy,
                     tree_xy[:, None, :, 0], tree_xy[:, None, :, 1], tree_r[:, None, :])
    return t.min(axis=-1) if t.shape[-1] else np.full(angles_rad.shape, np.inf)


def cast_intervals(
    origin_mid: np.ndarray,
    move_radius: np.ndarray | float,
    sample_origins: np.ndarray | None,
    angles_rad: np.ndarray,
    index_of_angle,
    index_margin: float,
    tree_xy: np.ndarray,
    tree_r: np.ndarray,
    range_max: float,
) -> np.ndarray:
    """Interval-pruned exact cast.

    ``origin_mid`` (S, 2): a point within ``move_radius`` of every sample's origin;
    ``sample_origins`` (S, M, 2) or None (= origin_mid for every sample);
    ``angles_rad`` (S, M): each sample's true body CCW angle;
    ``index_of_angle(angle_rad (P,), world (P,)) -> float index (P,)``: the (fractional)
    sample index whose nominal angle is ``angle`` in that world — linear in angle, unwrapped;
    ``index_margin``: how far (in samples) a true angle may stray from its nominal index
    (the floor/ceil of the interval ends already round outwards).
    Returns ranges (S, M), ``inf`` where nothing within ``range_max`` is hit.
    """
    S, M = angles_rad.shape
    K = tree_r.shape[1]
    out = np.full(S * M, np.inf)
    mr = np.broadcast_to(np.asarray(move_radius, dtype=np.float64).reshape(-1, 1), (S, 1))
    dx = tree_xy[..., 0] - origin_mid[:, 0:1]
    dy = tree_xy[..., 1] - origin_mid[:, 1:2]
    d2 = dx * dx + dy * dy
    reach = tree_r + mr
    lim = range_max + reach
    # compress to the trees that can be seen at all
    s_i, k_i = np.nonzero((tree_r > 0) & (d2 < lim * lim))
    if len(s_i) == 0:
        return out.reshape(S, M)
    dx, dy, reach_c = dx[s_i, k_i], dy[s_i, k_i], reach[s_i, k_i]
    d = np.sqrt(d2[s_i, k_i])
    phi = np.arctan2(dy, dx)
    alpha = np.arcsin(np.minimum(reach_c / np.maximum(d, 1e-12), 1.0))
    enclosing = d <= reach_c  # the origin may be inside/at the tree: every beam
    i_a = index_of_angle(phi - alpha, s_i)
    i_b = index_of_angle(phi + alpha, s_i)
    lo = np.floor(np.minimum(i_a, i_b) - index_margin).astype(np.int64)
    hi = np.ceil(np.maximum(i_a, i_b) + index_margin).astype(np.int64)
    count = np.where(enclosing, M, np.minimum(hi - lo + 1, M))
    lo = np.where(enclosing, 0, lo)
    total = int(count.sum())
    tree_idx = np.repeat(np.arange(len(s_i)), count)
    start = np.cumsum(count) - count
    offs = np.arange(total) - np.repeat(start, count)
    s_idx = s_i[tree_idx]
    j = (lo[tree_idx] + offs) % M
    beam = s_idx * M + j
    ang = angles_rad.ravel()[beam]
    if sample_origins is None:
        bx, by = origin_mid[s_idx, 0], origin_mid[s_idx, 1]
    else:
        so = sample_origins.reshape(S * M, 2)
        bx, by = so[beam, 0], so[beam, 1]
    flat = s_i * K + k_i
    txy = tree_xy.reshape(S * K, 2)[flat]
    t = ray_circle_t(bx, by, np.cos(ang), np.sin(ang),
                     txy[tree_idx, 0], txy[tree_idx, 1], tree_r.ravel()[flat][tree_idx])
    np.minimum.at(out, beam, t)
    out[out > range_max] = np.inf
    return out.reshape(S, M)


# --------------------------------------------------------------------------------------
# The same interval-pruned cast, compiled (numba, part of the ``sim`` extra). Why: the
# numpy version spends most of its time building (tree, beam) pair arrays; a compiled loop
# walks each tree's beams in place. Same answer (tests compare both with brute force); the
# numpy version stays the reference. The simulator's step (forestsim.sim.kernel) needs numba.
try:
    import numba as _numba
except ImportError:  # pragma: no cover - numba is in the sim extra
    _numba = None


ANGLE_SLACK_DEG = 1e-3  # > 10× the bearing approximation's error, plus rounding


def _atan2_approx_py(y: float, x: float) -> float:  # pragma: no cover - compiled
    """atan2 to within 1.7e-6 rad (an odd minimax polynomial on [0, 1], octant-reduced;
    the error was measured on 2 M points). Branch-free (selects), so a loop over trees
    calling it vectorises."""
    ax, ay = abs(x), abs(y)
    z = min(ax, ay) / max(max(ax, ay), 1e-300)
    z2 = z * z
    a = z * (0.99997726 + z2 * (-0.33262347 + z2 * (0.19354346 + z2 * (
        -0.11643287 + z2 * (0.05265332 + z2 * -0.01172120)))))
    a = 0.5 * np.pi - a if ay > ax else a
    a = np.pi - a if x < 0.0 else a
    return -a if y < 0.0 else a


_atan2_approx = (_numba.njit(cache=True, nogil=True)(_atan2_approx_py)
                 if _numba is not None else _atan2_approx_py)


def _hit_beams_py(j0, j1, cx, cy, rr, dx, dy, use_origins, ox, oy, ux, uy,
                  out):  # pragma: no cover - compiled
    """Beams ``j0 ≤ j < j1`` against one circle (centre ``cx, cy``, radius² ``rr``; ``dx,
    dy`` = centre − the common origin): keep the nearest hit in ``out``. Branch-free so
    the compiler can vectorise it — a hit or a miss is a coin toss a branch predictor
    loses."""
    if use_origins:
        for j in range(j0, j1):
            wx, wy = cx - ox[j], cy - oy[j]
            b = wx * ux[j] + wy * uy[j]
            qq = wx * wx + wy * wy - rr
            disc = b * b - qq
            t = b - np.sqrt(max(disc, 0.0))
            hit = (disc >= 0.0) & ((t >= 0.0) | (qq < 0.0))
            out[j] = min(out[j], max(t, 0.0) if hit else np.inf)
    else:
        qq = dx * dx + dy * dy - rr
        for j in range(j0, j1):
            b = dx * ux[j] + dy * uy[j]
            disc = b * b - qq
            t = b - np.sqrt(max(disc, 0.0))
            hit = (disc >= 0.0) & ((t >= 0.0) | (qq < 0.0))
            out[j] = min(out[j], max(t, 0.0) if hit else np.inf)


# inlined (numba IR) into the cast: a call per tree would pass its six arrays each time
_hit_beams = (_numba.njit(cache=True, nogil=True, inline="always")(_hit_beams_py)
              if _numba is not None else None)


def _hit_beams_r_py(j0, j1, cx, cy, rr, r, dx, dy, use_origins, ox, oy, ux, uy, out,
                    hit_r):  # pragma: no cover - compiled
    """:func:`_hit_beams` that also keeps the radius ``r`` of the nearest circle hit per
    beam in ``hit_r`` (a separate loop, so the plain cast keeps its own; selects, not
    branches, as there)."""
    if use_origins:
        for j in range(j0, j1):
            wx, wy = cx - ox[j], cy - oy[j]
            b = wx * ux[j] + wy * uy[j]
            qq = wx * wx + wy * wy - rr
            disc = b * b - qq
            t = b - np.sqrt(max(disc, 0.0))
            nearer = (disc >= 0.0) & ((t >= 0.0) | (qq < 0.0)) & (t < out[j])
            out[j] = max(t, 0.0) if nearer else out[j]
            hit_r[j] = r if nearer else hit_r[j]
    else:
        qq = dx * dx + dy * dy - rr
        for j in range(j0, j1):
            b = dx * ux[j] + dy * uy[j]
            disc = b * b - qq
            t = b - np.sqrt(max(disc, 0.0))
            nearer = (disc >= 0.0) & ((t >= 0.0) | (qq < 0.0)) & (t < out[j])
            out[j] = max(t, 0.0) if nearer else out[j]
            hit_r[j] = r if nearer else hit_r[j]


_hit_beams_r = (_numba.njit(cache=True, nogil=True, inline="always")(_hit_beams_r_py)
                if _numba is not None else None)


def _cast_body_py(mx, my, move, ox, oy, use_origins, ux, uy, mount_deg, phase_deg, sign,
                  res_deg, margin, tx, ty, tr, n_trees, range_max, out,
                  hit_r):  # pragma: no cover
    """One world: ``n_trees`` trees (centres ``tx``, ``ty``, radii ``tr``) against its
    ``M`` samples (unit vectors ``ux``/``uy``, origins ``ox``/``oy`` when ``use_origins``
    else the point ``mx, my``). Writes ranges into ``out`` (M,), ``inf`` where nothing
    within ``range_max`` is hit, and — when ``hit_r`` is not empty — the radius of the
    circle each beam hit into ``hit_r`` (M,) (0 where none). Shared by :func:`cast_linear`
    and the simulator's compiled step (forestsim.sim.kernel).

    Two passes: every tree's beam interval in a branch-free loop the compiler vectorises
    (most trees are out of range, and atan2 / asin are replaced by cheap bounds), then the
    exact test for each beam of each visible tree."""
    M = out.shape[0]
    # nominal index of body angle a (rad): (a·to_deg − mount)·sign − phase) / res = a·k + k0
    k_ang = 180.0 / np.pi * sign / res_deg
    k0 = (-mount_deg * sign - phase_deg) / res_deg
    widen = margin + ANGLE_SLACK_DEG / res_deg
    # kept as floats: a float → int64 conversion would stop the loop vectorising
    lo_a = np.empty(n_trees)
    cnt_a = np.empty(n_trees)
    for k in range(n_trees):
        r = tr[k]
        dx, dy = tx[k] - mx, ty[k] - my
        d2 = dx * dx + dy * dy
        reach = r + move
        lim = range_max + reach
        # the beams that can reach the trunk: bearing ± (an upper bound of) its angular
        # radius. Both only ever widen the interval: the bearing's error (< 2e-6 rad) is
        # covered by the slack, and tan α = reach/√(d² − reach²) ≥ α. The exact test per
        # beam decides the hit.
        phi = _atan2_approx(dy, dx)
        alpha = min(reach / np.sqrt(max(d2 - reach * reach, 1e-300)), np.pi)
        ia = (phi - alpha) * k_ang + k0
        ib = (phi + alpha) * k_ang + k0
        lo = np.ceil(min(ia, ib) - widen)
        cnt = min(np.floor(max(ia, ib) + widen) - lo + 1.0, M)
        inside = d2 <= reach * reach  # the origin may be inside/at the tree: every beam
        lo = 0.0 if inside else lo
        cnt = M if inside else cnt
        visible = (r > 0.0) & (d2 < lim * lim)
        lo_a[k] = lo
        cnt_a[k] = cnt if visible else 0.0
    for j in range(M):
        out[j] = np.inf
    radii = hit_r.shape[0] > 0
    if radii:
        for j in range(M):
            hit_r[j] = 0.0
    for k in range(n_trees):
        if cnt_a[k] <= 0.0:
            continue
        cnt = int(cnt_a[k])
        cx, cy = tx[k], ty[k]
        dx, dy = cx - mx, cy - my
        rr = tr[k] * tr[k]
        # the beams lo .. lo+cnt−1, wrapping at M: at most two contiguous runs
        lo = int(lo_a[k])
        while lo < 0:
            lo += M
        while lo >= M:
            lo -= M
        end = min(lo + cnt, M)
        if radii:
            _hit_beams_r(lo, end, cx, cy, rr, tr[k], dx, dy, use_origins, ox, oy, ux, uy, out,
                         hit_r)
            if lo + cnt > M:
                _hit_beams_r(0, lo + cnt - M, cx, cy, rr, tr[k], dx, dy, use_origins, ox, oy,
                             ux, uy, out, hit_r)
            continue
        _hit_beams(lo, end, cx, cy, rr, dx, dy, use_origins, ox, oy, ux, uy, out)
        if lo + cnt > M:
            _hit_beams(0, lo + cnt - M, cx, cy, rr, dx, dy, use_origins, ox, oy, ux, uy, out)
    for j in range(M):
        if out[j] > range_max:
            out[j] = np.inf


# inlined (numba IR) into one function per value of ``use_origins``, where it is a constant
_cast_body = (_numba.njit(cache=True, nogil=True, inline="always")(_cast_body_py)
              if _numba is not None else None)


def _cast_from_origins_py(mx, my, move, ox, oy, ux, uy, mount_deg, phase_deg, sign, res_deg,
                          margin, tx, ty, tr, n_trees, range_max, out,
                          hit_r):  # pragma: no cover - compiled
    _cast_body(mx, my, move, ox, oy, True, ux, uy, mount_deg, phase_deg, sign, res_deg, margin,
               tx, ty, tr, n_trees, range_max, out, hit_r)


def _cast_from_point_py(mx, my, move, ox, oy, ux, uy, mount_deg, phase_deg, sign, res_deg,
                        margin, tx, ty, tr, n_trees, range_max, out,
                        hit_r):  # pragma: no cover - compiled
    _cast_body(mx, my, move, ox, oy, False, ux, uy, mount_deg, phase_deg, sign, res_deg, margin,
               tx, ty, tr, n_trees, range_max, out, hit_r)


_cast_from_origins = (_numba.njit(cache=True, nogil=True)(_cast_from_origins_py)
                      if _numba is not None else None)
_cast_from_point = (_numba.njit(cache=True, nogil=True)(_cast_from_point_py)
                    if _numba is not None else None)


def _cast_world_py(mx, my, move, ox, oy, use_origins, ux, uy, mount_deg, phase_deg, sign,
                   res_deg, margin, tx, ty, tr, n_trees, range_max, out,
                   hit_r):  # pragma: no cover - compiled
    """:func:`_cast_body`, compiled once per value of ``use_origins``. Why: with the flag a
    run-time value, a ``field`` revolution of the simulator took 1.3–1.7× as long."""
    if use_origins:
        _cast_from_origins(mx, my, move, ox, oy, ux, uy, mount_deg, phase_deg, sign, res_deg,
                           margin, tx, ty, tr, n_trees, range_max, out, hit_r)
    else:
        _cast_from_point(mx, my, move, ox, oy, ux, uy, mount_deg, phase_deg, sign, res_deg,
                         margin, tx, ty, tr, n_trees, range_max, out, hit_r)


_cast_world = (_numba.njit(cache=True, nogil=True)(_cast_world_py)
               if _numba is not None else None)


def _cast_linear_py(mid, move, origins, use_origins, angles, mount_deg, phase_deg, sign,
                    res_deg, margin, txy, tr, range_max, out):  # pragma: no cover - compiled
    S, M = angles.shape
    ux = np.empty(M)
    uy = np.empty(M)
    ox = np.zeros(M)
    oy = np.zeros(M)
    for s in range(S):
        for j in range(M):
            ux[j] = np.cos(angles[s, j])
            uy[j] = np.sin(angles[s, j])
            if use_origins:
                ox[j] = origins[s, j, 0]
                oy[j] = origins[s, j, 1]
        _cast_world(mid[s, 0], mid[s, 1], move[s], ox, oy, use_origins, ux, uy, mount_deg[s],
                    phase_deg[s], sign, res_deg, margin, txy[s, :, 0], txy[s, :, 1], tr[s],
                    tr.shape[1], range_max, out[s], np.empty(0))


_cast_linear = (_numba.njit(cache=True, nogil=True)(_cast_linear_py)
                if _numba is not None else None)
HAVE_COMPILED_CAST = _cast_linear is not None


def cast_linear(
    origin_mid: np.ndarray,
    move_radius: np.ndarray,
    sample_origins: np.ndarray | None,
    angles_rad: np.ndarray,
    mount_deg: np.ndarray,
    phase_deg: np.ndarray,
    sign: float,
    res_deg: float,
    index_margin: float,
    tree_xy: np.ndarray,
    tree_r: np.ndarray,
    range_max: float,
) -> np.ndarray:
    """:func:`cast_intervals` for the sensor's linear angle layout — sample ``j`` of world
    ``s`` nominally at body angle ``mount_deg[s] + sign·(phase_deg[s] + j·res_deg)`` —
    compiled when numba is installed, else through :func:`cast_intervals`."""
    S, M = angles_rad.shape
    if _cast_linear is None:
        def index_of_angle(a_rad: np.ndarray, world: np.ndarray) -> np.ndarray:
            cw = (np.rad2deg(a_rad) - mount_deg[world]) * sign
            return (cw - phase_deg[world]) / res_deg

        return cast_intervals(origin_mid, move_radius, sample_origins, angles_rad,
                              index_of_angle, index_margin, tree_xy, tree_r, range_max)
    out = np.empty((S, M))
    move = np.broadcast_to(np.asarray(move_radius, dtype=np.float64), (S,)).copy()
    use = sample_origins is not None
    origins = np.ascontiguousarray(sample_origins, dtype=np.float64) if use \
        else np.zeros((1, 1, 2))
    _cast_linear(np.ascontiguousarray(origin_mid, dtype=np.float64), move, origins, use,
                 np.ascontiguousarray(angles_rad, dtype=np.float64),
                 np.ascontiguousarray(mount_deg, dtype=np.float64),
                 np.ascontiguousarray(phase_deg, dtype=np.float64), float(sign),
                 float(res_deg), float(index_margin),
                 np.ascontiguousarray(tree_xy, dtype=np.float64),
                 np.ascontiguousarray(tree_r, dtype=np.float64), float(range_max), out)
    return out


# --------------------------------------------------------------------------------------
# Ground returns. Small-angle geometry: the scan plane, tilted nose-down by ``pitch`` and
# right-down by ``roll``, is taken as the horizontal directions at their body angle, each
# descending at slope s(θ) = tan(pitch)·cos θ − tan(roll)·sin θ (θ CCW from forward, so
# θ = −90° is the right side); the ground under a beam rises at the terrain grade's
# component along it, g·cos(θ − θ_grade). From height h the beam meets the ground at the
# horizontal range h / (s + g·cos(θ − θ_grade)) when that slope is > 0, else never; a
# multicopter's thrust tilts with its horizontal acceleration a, tan(tilt) = a / g₀.
GRAVITY_M_S2 = 9.80665


def ground_ranges(theta_rad: np.ndarray, height_m: float, pitch_rad: float = 0.0,
                  roll_rad: float = 0.0, grade: float = 0.0,
                  grade_dir_rad: float = 0.0) -> np.ndarray:
    """Horizontal range at which each beam (body angle ``theta_rad``, CCW from forward)
    meets the ground, ``inf`` where it never does (the reference of the compiled step)."""
    th = np.asarray(theta_rad, dtype=np.float64)
    slope = math.tan(pitch_rad) * np.cos(th) - math.tan(roll_rad) * np.sin(th) \
        + grade * np.cos(th - grade_dir_rad)
    with np.errstate(divide="ignore"):
        return np.where(slope > 0.0, height_m / np.where(slope > 0.0, slope, 1.0), np.inf)


def _ground_hits_py(height, kx, ky, ux, uy, range_max, out):  # pragma: no cover - compiled
    """The ground's returns into ``out`` (M,): beam ``j`` (unit vector ``ux[j], uy[j]``)
    meets ground rising towards it at slope ``kx·ux + ky·uy`` (``k`` = the tilt's
    tan(pitch), −tan(roll) plus the terrain's gradient) at ``height / slope``; kept when
    nearer than the trunk already there and within ``range_max``."""
    for j in range(out.shape[0]):
        slope = kx * ux[j] + ky * uy[j]
        if slope > 0.0:
            t = height / slope
            if t < out[j] and t <= range_max:
                out[j] = t


_ground_hits = (_numba.njit(cache=True, nogil=True)(_ground_hits_py)
                if _numba is not None else _ground_hits_py)


WAVE_MIN_STEP_M = 0.01  # the march's least step: a crest grazed by less is not seen
WAVE_SKIP_SLACK_M = 1e-9  # >> the rounding of the clearance (≈ 1e-15 m): a skip is exact


def _ground_wave_hits_py(height, kx, ky, amp, wx, wy, phase, ox, oy, ux, uy, range_max,
                         out):  # pragma: no cover - compiled
    """:func:`_ground_hits` over undulating ground: ``amp``·sin(w·p + phase) (``w`` =
    ``wx, wy``, 2π/wavelength along the wave) on top of the slope ``k``, the LiDAR held
    ``height`` above the ground under each sample's origin ``ox[j], oy[j]``. The beam's
    clearance above the ground, f(r) = height − k·u·r − amp·(sin(w₀ + w·u·r) − sin w₀),
    falls by at most L = |k·u| + amp·|w·u| per metre, so steps of f/L never pass its
    first zero; a sign change is then bisected to 1 µm. A beam whose clearance stays above
    height − max(k·u, 0)·lim − amp·(1 − sin w₀) > 0 up to its limit is not marched (the
    march would find nothing)."""
    for j in range(out.shape[0]):
        s = kx * ux[j] + ky * uy[j]
        wk = wx * ux[j] + wy * uy[j]
        w0 = wx * ox[j] + wy * oy[j] + phase
        z0 = amp * np.sin(w0)
        lip = abs(s) + amp * abs(wk) + 1e-12
        lim = min(out[j], range_max)
        if height - max(s, 0.0) * lim - amp + z0 > WAVE_SKIP_SLACK_M:
            continue
        r, f = 0.0, height
        while r < lim:
            r2 = min(r + max(f / lip, WAVE_MIN_STEP_M), lim)
            f2 = height - s * r2 - amp * np.sin(w0 + wk * r2) + z0
            if f2 <= 0.0:
                lo, hi = r, r2
                while hi - lo > 1e-6:
                    mid = 0.5 * (lo + hi)
                    if height - s * mid - amp * np.sin(w0 + wk * mid) + z0 <= 0.0:
                        hi = mid
                    else:
                        lo = mid
                out[j] = hi
                break
            r, f = r2, f2


_ground_wave_hits = (_numba.njit(cache=True, nogil=True)(_ground_wave_hits_py)
                     if _numba is not None else _ground_wave_hits_py)
