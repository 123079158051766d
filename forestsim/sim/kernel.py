"""The compiled inner loops of :class:`forestsim.sim.world.BatchWorld`: physics and revolutions.

Why compiled: a batch of 64 worlds is small arrays, so a numpy formulation pays for its
~100 array calls per physics step and ~60 per revolution, not for arithmetic. One loop
over the worlds, compiled by numba (``sim`` extra), does the same arithmetic with no
per-call cost — and lets a revolution's random draws, sample origins, ray cast and range
noise happen in one pass per world instead of in (S, M, 5) temporaries.

What stays numpy, outside: clipping and shielding the actions (``forestsim.sim.shield``), and
the revolution → observation step, which is ``flightd.perception`` — the code the drone
runs — applied once per ``BatchWorld.step`` to every revolution the step produced.

Physics per world and physics step (paper eqs. 1–3, forestsim.sim.config's documented fixes):
vehicle model, swept-disc collision against the world's near trees, the four reward
components, termination, and a revolution every ``steps_per_scan`` steps. Worlds are
independent, so the world loop is a ``prange`` (used in parallel only when the caller asks
for threads).

Random numbers of a revolution are *counter-based* (:mod:`forestsim.sim.rng`: SplitMix64 of
the world's noise key and a per-world counter): draw ``q`` of revolution ``c`` of a world is a
pure function of ``(key, c, q)``, so a world's noise does not depend on which other worlds
are in the batch or on the order in which the compiled loop visits them.

The flight controller's estimate errors (``WorldConfig.estimate``; :class:`Estimate`, passed
only when on): the command is flown rotated by the heading error (the px4 model's
``vcmd``, flightd's limiter state, stays in the command frame) — and, ``flown``, less the
velocity error, as PX4 drives its estimate to the setpoint — and every decision ends with
the velocity input — the command-frame velocity of ``vel_delay`` steps ago, biased and noisy
— its draws counter-based like the revolutions'. Correlated noise (``markov``) is a
Gauss–Markov process stepped exactly with every physics step, part of the estimate's
history (so it is delayed with it); white noise is drawn per decision, for the input alone.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

try:
    import numba
except ImportError as exc:  # pragma: no cover - numba is in the sim extra
    raise ImportError("forestsim needs numba (pip install -e '.[sim]')") from exc

from flightd.control import lag_alpha
from forestsim.sim.forest import PAD_XY
from forestsim.sim.raycast import GRAVITY_M_S2, _cast_world, _ground_hits, _ground_wave_hits
from forestsim.sim.rng import (
    _P_LOW,
    _S24,
    _S40,
    _field,
    _quantile_central,
    _sample_uniforms,
    draw,
    normal,
    normal_quantile,
    uniform,
)

RUNNING, SUCCESS, COLLISION, OUT_OF_BOUNDS, TIMEOUT = 0, 1, 2, 3, 4
K_NEAR = 16  # trees kept per world for the per-step collision test
# With the obstacle shapes on (many small circles: a branch, a shrub's twigs) the list keeps
# the K_NEAR nearest plus every circle within Params.near_keep: at least this long
# (BatchWorld._near_len sizes it to the config)
K_NEAR_SHAPED = 256
# One 64-bit draw per sample, split into four uniforms (see ``_sample_uniforms``)
DRAWS_PER_SAMPLE = 1
# The counters of the terrain's per-episode draws in the revolution stream (the grade's
# direction, the undulation's direction and phase): below every revolution's
# (``first_draw`` ≥ 0), so turning the terrain on changes no other draw
TERRAIN_DRAW = -1
# The return model's draws (one per sample, drawn only where a return is uncertain): from
# this counter on, far above every revolution's, so turning it on changes no other draw
RETURN_DRAW = 1 << 62
GROUND_HIT = -1.0  # the hit radius of a beam that met the ground
QUALITY_MAX = 252  # the RPLIDAR's 6-bit quality on the SDK's 0..255 scale (63 << 2)


class Params(NamedTuple):
    """Every scalar the loops need, from ``WorldConfig`` (``BatchWorld._make_params``)."""

    dt: float
    max_speed: float
    max_acc: float
    drone_radius: float
    px4: bool
    delayed: bool
    action_repeat: int
    sps: int
    max_steps: int
    goal_x: float
    milestone_x: float
    half_width: float
    x_min: float
    near_tree_m: float
    r_near: float
    near_graded: bool  # r_near × (1 − clearance / near_tree_m) inside near_tree_m
    r_collision: float
    r_off_centre: float
    r_speed: float
    r_backward: float
    samples: int
    res_deg: float
    range_max: float
    noise_std: float
    dropout: float
    jitter_deg: float
    random_phase: bool
    per_rev_timing: bool
    mount_yaw_deg: float
    sign: float  # body CCW = mount + sign·sensor CW (−1 upright, +1 upside down)
    x0: float
    y0: float
    cell: float
    nx: int
    ny: int
    ground: bool  # beams return the ground where they meet it before a trunk
    altitude: float  # the LiDAR's height above the ground, m
    tilt: bool  # the scan plane tilts with the latest physics step's acceleration
    undulation: float  # amplitude of the ground's sinusoid, m (0: a plane)
    return_model: bool  # hits return by chance, min range, quality (SensorConfig.return_*)
    range_min: float
    ret_full: float  # return_range_full_m
    ret_at_max: float  # return_prob_at_max
    ret_width_deg: float  # return_width_full_deg
    ret_width_sin: float  # sin(return_width_full_deg / 2): a target narrower returns less
    ret_ground_full: float  # return_ground_full_m
    near_keep: float  # circles whose bark is within this of the drone stay near (−inf: none)


class State(NamedTuple):
    """The batch's arrays (views of ``BatchWorld``'s attributes, updated in place)."""

    pos: np.ndarray  # (n, 2)
    vel: np.ndarray  # (n, 2)
    vcmd: np.ndarray  # (n, 2)
    prev_v_req: np.ndarray  # (n, 2)
    hist: np.ndarray  # (n, sps + 1, 2) poses over the current revolution
    steps: np.ndarray  # (n,) int64
    outcome: np.ndarray  # (n,) int8
    min_clearance: np.ndarray
    path_m: np.ndarray
    crossed_30: np.ndarray  # bool
    t30_s: np.ndarray
    path30_m: np.ndarray
    tau_s: np.ndarray
    delay_steps: np.ndarray  # int64
    near_xy: np.ndarray  # (n, K, 2), K = K_NEAR or K_NEAR_SHAPED
    near_r: np.ndarray  # (n, K)
    tree_xy: np.ndarray  # (n, C, T, 2)
    tree_r: np.ndarray  # (n, C, T)
    mount_err_deg: np.ndarray
    noise_key: np.ndarray  # uint64
    rev_count: np.ndarray  # int64
    rev_angle_cw: np.ndarray  # (n, M) the latest revolution, sensor convention
    rev_dist: np.ndarray  # (n, M), 0 = no return
    ray_cos: np.ndarray  # (M,) cos / sin of sample j's nominal offset sign·j·res (a table:
    ray_sin: np.ndarray  # a revolution's unit vectors are these rotated, not M cos/sin calls)
    accel: np.ndarray  # (n, 2) the acceleration the latest physics step applied
    terrain_grad: np.ndarray  # (n, 2) the ground's rise per metre along x and y
    terrain_wave: np.ndarray  # (n, 3) the sinusoid's wave vector (rad/m along x, y), phase
    rev_quality: np.ndarray  # (n, M) uint8, the latest revolution's quality (return model)


class Estimate(NamedTuple):
    """The flight controller's estimate errors (``forestsim.sim.config.EstimateConfig``): their
    scalars and the batch's arrays. When they are off the physics loop gets ``None``
    instead and is compiled without them (``est is not None`` is decided at compile time),
    so they cost nothing — not even the call's unboxing of these arrays."""

    vel_noise: float  # noise std of the velocity error along the command frame's x, m/s
    vel_noise_y: float  # ... and along its y (left)
    vel_delay: int  # the velocity input's age, physics steps
    heading_walk_deg: float  # heading error random walk: std per physics step, degrees
    flown: bool  # the vehicle's target is the command less the velocity error
    markov: bool  # the noise is Gauss–Markov (vel_err), not white per decision
    vel_phi: float  # its factor per physics step, exp(−dt/τ)
    vel_innov: float  # its innovation std per physics step, vel_noise·√(1 − vel_phi²)
    vel_innov_y: float  # ... along y
    heading_err_deg: np.ndarray  # (n,) estimated − true heading (CCW)
    vel_bias: np.ndarray  # (n, 2) the velocity estimate's per-episode bias
    vel_meas: np.ndarray  # (n, 2) the velocity input of the current decision (command frame)
    vel_hist: np.ndarray  # (n, vel_delay + 1, 2) recent velocities in the command frame
    key: np.ndarray  # (n,) uint64, stream key of the estimate's noise
    vel_err: np.ndarray  # (n, 2) the Gauss–Markov noise now (command frame; 0 if white)


def _jit(fn):
    return numba.njit(cache=True, nogil=True)(fn)


_lag_alpha = _jit(lag_alpha)  # the daemon's first-order lag, compiled


# The estimate's draws of a world, counted by the physics step ``s`` they belong to (the
# step's number after it, 0 at reset): the heading walk's increment after step s, then
# the velocity noise (x, y): white, of the decision that ends there; Gauss–Markov, its
# innovation at step s (at s = 0 its stationary start).
ESTIMATE_DRAWS_PER_STEP = 3


@_jit
def start_velocity_error(i: int, est: Estimate) -> None:
    """World ``i`` at reset (at rest): the Gauss–Markov noise from its stationary law, and
    the velocity history (the truth 0 plus that noise)."""
    if est.markov:
        est.vel_err[i, 0] = est.vel_noise * normal(est.key[i], 1)
        est.vel_err[i, 1] = est.vel_noise_y * normal(est.key[i], 2)
    else:
        est.vel_err[i, 0] = 0.0
        est.vel_err[i, 1] = 0.0
    for h in range(est.vel_delay + 1):
        est.vel_hist[i, h, 0] = est.vel_err[i, 0]
        est.vel_hist[i, h, 1] = est.vel_err[i, 1]


@_jit
def measure_velocity(i: int, s: State, est: Estimate) -> None:
    """World ``i``'s velocity input now: its velocity ``vel_delay`` steps ago in the command
    frame, plus the estimate's bias and this decision's noise → ``est.vel_meas[i]``."""
    n = s.steps[i]
    old = (n + 1) % (est.vel_delay + 1)  # the ring's oldest entry: step n − vel_delay
    vx = est.vel_hist[i, old, 0] + est.vel_bias[i, 0]
    vy = est.vel_hist[i, old, 1] + est.vel_bias[i, 1]
    if (est.vel_noise > 0.0 or est.vel_noise_y > 0.0) and not est.markov:
        c = ESTIMATE_DRAWS_PER_STEP * n
        vx += est.vel_noise * normal(est.key[i], c + 1)
        vy += est.vel_noise_y * normal(est.key[i], c + 2)
    est.vel_meas[i, 0] = vx
    est.vel_meas[i, 1] = vy


@_jit
def measure_velocities(idx: np.ndarray, s: State, est: Estimate) -> None:
    for q in range(idx.shape[0]):
        measure_velocity(idx[q], s, est)


@_jit
def first_draw(p: Params, rev_index: int) -> int:
    """The counter of revolution ``rev_index``'s first draw: each revolution owns
    ``DRAWS_PER_SAMPLE · samples`` per-sample draws and one for its phase."""
    return rev_index * (DRAWS_PER_SAMPLE * p.samples + 1)


@_jit
def revolution_phase(p: Params, key: np.uint64, c0: int) -> float:
    """Where (in sensor degrees, within one sample) the revolution starting at draw ``c0``
    takes its first sample."""
    return uniform(key, c0 + DRAWS_PER_SAMPLE * p.samples) * p.res_deg \
        if p.random_phase else 0.0


@_jit
def _wrap360(a: float) -> float:
    """[0, 360) for angles within one turn of it — np.mod's result there, without fmod
    (``x + 360`` and ``x − 360`` are what fmod's adjustment computes)."""
    if a < 0.0:
        a += 360.0
        return 0.0 if a >= 360.0 else a
    if a >= 360.0:
        a -= 360.0
        return a if a < 360.0 else a % 360.0
    return a


@_jit
def _gather_trees(i: int, p: Params, s: State, x: float, y: float, reach: float,
                  cand_xy: np.ndarray, cand_r: np.ndarray) -> int:
    """World ``i``'s trees of the 3×3 cells around ``(x, y)`` whose bark is within
    ``reach`` of it → ``cand_*`` (trees farther away can neither be seen nor be among the
    nearest); returns how many."""
    ix = min(max(math.floor((x - p.x0) / p.cell), 0), p.nx - 1)
    iy = min(max(math.floor((y - p.y0) / p.cell), 0), p.ny - 1)
    T = s.tree_r.shape[2]
    n = 0
    for ddx in range(-1, 2):
        cx = min(max(ix + ddx, 0), p.nx - 1)
        for ddy in range(-1, 2):
            c = cx * p.ny + min(max(iy + ddy, 0), p.ny - 1)
            for t in range(T):
                r = s.tree_r[i, c, t]
                tx, ty = s.tree_xy[i, c, t, 0], s.tree_xy[i, c, t, 1]
                if tx == PAD_XY:  # cells are filled from their first slot: the rest is padding
                    break
                lim = reach + r
                if r > 0.0 and (tx - x) ** 2 + (ty - y) ** 2 < lim * lim:
                    cand_xy[0, n] = tx
                    cand_xy[1, n] = ty
                    cand_r[n] = r
                    n += 1
    return n


@_jit
def _keep_near_trees(i: int, p: Params, s: State, x: float, y: float, cand_xy: np.ndarray,
                     cand_r: np.ndarray, n: int) -> None:
    """World ``i``'s near-tree list, sorted by bark distance from ``(x, y)``: the K_NEAR
    nearest candidates and, up to the list's length K, every one within ``p.near_keep``
    (padded with far, zero-radius trees). With K = K_NEAR that is the K_NEAR nearest."""
    K = s.near_r.shape[1]
    top = min(K, K_NEAR)
    keep = p.near_keep
    best = np.full(K, np.inf)
    best_k = np.full(K, -1)
    m = 0  # entries filled
    for k in range(n):
        thr = best[K - 1] if m >= K else max(best[top - 1], keep)  # what gets in
        ex, ey = cand_xy[0, k] - x, cand_xy[1, k] - y
        e2 = ex * ex + ey * ey
        worst = thr + cand_r[k]  # clearance < worst ⟺ distance < worst
        if worst <= 0.0 or e2 >= worst * worst:  # most candidates: no square root
            continue
        cl = math.sqrt(e2) - cand_r[k]
        if cl < thr:  # insertion into the sorted list
            q = min(m, K - 1)
            while q > 0 and best[q - 1] > cl:
                best[q] = best[q - 1]
                best_k[q] = best_k[q - 1]
                q -= 1
            best[q] = cl
            best_k[q] = k
            m = min(m + 1, K)
            while m > top and best[m - 1] > keep:  # past the nearest: only the close ones
                m -= 1
                best[m] = np.inf
                best_k[m] = -1
    for q in range(K):
        k = best_k[q]
        if k >= 0:
            s.near_xy[i, q, 0] = cand_xy[0, k]
            s.near_xy[i, q, 1] = cand_xy[1, k]
            s.near_r[i, q] = cand_r[k]
        else:
            s.near_xy[i, q, 0] = 1.0e6
            s.near_xy[i, q, 1] = 1.0e6
            s.near_r[i, q] = 0.0


@_jit
def _sample_rays(i: int, p: Params, s: State, z: np.ndarray, phase: float,
                 mount_true: float, angle_out: np.ndarray, ux: np.ndarray, uy: np.ndarray,
                 ox: np.ndarray, oy: np.ndarray) -> None:
    """Each sample's true direction (unit vector), its origin at the sample's own time
    (``per_rev_timing``; else left as given), and its reported angle (→ ``angle_out``)."""
    M, res, sps = p.samples, p.res_deg, p.sps
    to_rad = math.pi / 180.0
    base = (mount_true + p.sign * phase) * to_rad
    cb, sb = math.cos(base), math.sin(base)
    # a sample's angle error δ (≤ jitter/2) turns its unit vector by δ; for |δ| < 0.01 rad
    # the series below is exact to double precision (next terms < 1e-14·δ²)
    series = 0.5 * p.jitter_deg * to_rad < 0.01
    for j in range(M):
        cw = phase + j * res
        c = cb * s.ray_cos[j] - sb * s.ray_sin[j]  # nominal body angle mount + sign·cw
        sn = sb * s.ray_cos[j] + cb * s.ray_sin[j]
        if p.jitter_deg > 0.0:
            u_true, u_rep, _, _ = _sample_uniforms(z[j])
            jit = (u_true - 0.5) * p.jitter_deg
            cw += jit
            rep = cw + (u_rep - 0.5) * p.jitter_deg
            d = p.sign * jit * to_rad
            if series:
                d2 = d * d
                cd = 1.0 - d2 * (0.5 - d2 * (1.0 / 24.0 - d2 / 720.0))
                sd = d * (1.0 - d2 * (1.0 / 6.0 - d2 * (1.0 / 120.0 - d2 / 5040.0)))
            else:
                cd, sd = math.cos(d), math.sin(d)
            c, sn = c * cd - sn * sd, sn * cd + c * sd
        else:
            rep = cw
        angle_out[j] = _wrap360(rep)
        ux[j] = c
        uy[j] = sn
        if p.per_rev_timing:
            # the revolution sweeps clockwise from 0° over the last scan period
            f = min(max(_wrap360(cw) / 360.0, 0.0), 1.0) * sps
            i0 = min(math.floor(f), sps - 1)
            w = f - i0
            ox[j] = s.hist[i, i0, 0] * (1 - w) + s.hist[i, i0 + 1, 0] * w
            oy[j] = s.hist[i, i0, 1] * (1 - w) + s.hist[i, i0 + 1, 1] * w


@_jit
def _sample_draws(p: Params, key: np.uint64, c0: int) -> np.ndarray:
    """The revolution's per-sample draws (one each), made once for the angle and the
    range model; empty when the sensor draws nothing per sample."""
    if p.jitter_deg <= 0.0 and p.noise_std <= 0.0 and p.dropout <= 0.0:
        return np.empty(0, dtype=np.uint64)
    z = np.empty(p.samples, dtype=np.uint64)
    for j in range(p.samples):
        z[j] = draw(key, c0 + DRAWS_PER_SAMPLE * j)
    return z


@_jit
def _sensor_ranges(p: Params, z: np.ndarray, dist: np.ndarray) -> None:
    """Exact ranges (``inf`` = no hit) → what the sensor reports: Gaussian noise, 0 beyond
    range or on a dropout."""
    M = dist.shape[0]
    if p.noise_std <= 0.0 and p.dropout <= 0.0:
        for j in range(M):
            if not math.isfinite(dist[j]):
                dist[j] = 0.0
        return
    g = np.zeros(M)
    if p.noise_std > 0.0:
        # normal_quantile in two passes: its central formula for every sample in a
        # branch-free loop the compiler vectorises, then the tails (< 5 %) one by one
        for j in range(M):
            g[j] = _quantile_central(_field(z[j], _S40, 24))
        for j in range(M):
            u = _field(z[j], _S40, 24)
            if u < _P_LOW or u > 1.0 - _P_LOW:
                g[j] = normal_quantile(u)
    for j in range(M):
        d = dist[j]
        if not math.isfinite(d) or _field(z[j], _S24, 16) < p.dropout:
            d = 0.0
        elif p.noise_std > 0.0:
            d = max(d + p.noise_std * g[j], 0.01)
            if d > p.range_max:
                d = 0.0
        dist[j] = d


@_jit
def _revolution(i: int, p: Params, s: State, c0: int, angle_out: np.ndarray,
                exact_out: np.ndarray):
    """A revolution's geometry: reported angles → ``angle_out``, exact ranges (``inf`` = no
    hit) → ``exact_out``. Returns the trees in range, the rays and the per-sample draws,
    for the caller's use."""
    M, sps = p.samples, p.sps
    key = s.noise_key[i]
    nowx, nowy = s.hist[i, sps, 0], s.hist[i, sps, 1]
    if p.per_rev_timing:
        # every sample's origin lies on the polyline of the revolution's poses, so within
        # the farthest pose's distance of ``mid`` (the path may bend: not half the chord)
        midx = 0.5 * (s.hist[i, 0, 0] + nowx)
        midy = 0.5 * (s.hist[i, 0, 1] + nowy)
        move2 = 0.0
        for h in range(sps + 1):
            ex, ey = s.hist[i, h, 0] - midx, s.hist[i, h, 1] - midy
            move2 = max(move2, ex * ex + ey * ey)
        move = math.sqrt(move2) + 1e-6
    else:
        midx, midy, move = nowx, nowy, 0.0
    T = s.tree_r.shape[2]
    cand_xy = np.empty((2, 9 * T))  # x row, y row
    cand_r = np.empty(9 * T)
    n = _gather_trees(i, p, s, midx, midy, p.range_max + move, cand_xy, cand_r)
    phase = revolution_phase(p, key, c0)
    mount_true = p.mount_yaw_deg + s.mount_err_deg[i]
    ux = np.empty(M)
    uy = np.empty(M)
    ox = np.full(M, nowx)
    oy = np.full(M, nowy)
    z = _sample_draws(p, key, c0)
    _sample_rays(i, p, s, z, phase, mount_true, angle_out, ux, uy, ox, oy)
    # nominal sample j sits at body mount + sign·(phase + j·res); true angles stray at most
    # jitter/2 from it
    margin = 0.5 * p.jitter_deg / p.res_deg + 1e-9
    hit_r = np.empty(M if p.return_model else 0)  # the radius each beam hit (return model)
    _cast_world(midx, midy, move, ox, oy, p.per_rev_timing, ux, uy, mount_true, phase,
                p.sign, p.res_deg, margin, cand_xy[0], cand_xy[1], cand_r, n, p.range_max,
                exact_out, hit_r)
    if p.ground:
        trunk = exact_out.copy() if p.return_model else exact_out
        # the ground's rise towards a beam per metre: the terrain's, plus the descent of
        # the plane tilted by the airframe (tan(tilt) = a / g along the acceleration)
        kx, ky = s.terrain_grad[i, 0], s.terrain_grad[i, 1]
        if p.tilt:
            kx += s.accel[i, 0] / GRAVITY_M_S2
            ky += s.accel[i, 1] / GRAVITY_M_S2
        if p.undulation > 0.0:
            wv = s.terrain_wave[i]
            _ground_wave_hits(p.altitude, kx, ky, p.undulation, wv[0], wv[1], wv[2], ox, oy,
                              ux, uy, p.range_max, exact_out)
        else:
            _ground_hits(p.altitude, kx, ky, ux, uy, p.range_max, exact_out)
        if p.return_model:
            for j in range(M):
                if exact_out[j] < trunk[j]:
                    hit_r[j] = GROUND_HIT
    return cand_xy, cand_r, n, ux, uy, ox, oy, midx, midy, move, z, hit_r


@_jit
def return_probability(p: Params, d: float, r: float) -> float:
    """The chance that a beam whose exact range is ``d`` (finite, ≤ range_max) returns from a
    circle of radius ``r`` (:data:`GROUND_HIT`: the ground): p_range(d)·p_width(w), or
    p_range(d)·p_ground(d) for the ground (SensorConfig.return_*)."""
    pr = 1.0
    if d > p.ret_full:
        pr = 1.0 - (1.0 - p.ret_at_max) * (d - p.ret_full) / (p.range_max - p.ret_full)
    if r == GROUND_HIT:
        return pr * min(1.0, p.ret_ground_full / d)
    # the circle's angular width seen from its centre's distance on a central hit, d + r;
    # wider than return_width_full_deg (most trunks) needs no arcsine
    x = r / (d + r)
    if x < p.ret_width_sin:
        return pr * 2.0 * math.asin(x) * (180.0 / math.pi) / p.ret_width_deg
    return pr


@_jit
def return_quality(p: Params, d: float, prob: float) -> int:
    """The quality reported for a return at exact range ``d`` of probability ``prob``:
    the 6-bit strength 63·prob·(1 − d / (2·range_max)), at least 1, on the SDK's scale."""
    q = round(63.0 * prob * (1.0 - 0.5 * d / p.range_max))
    return 4 * min(max(q, 1), 63)


@_jit
def _returns(p: Params, key: np.uint64, rev_index: int, dist: np.ndarray, hit_r: np.ndarray,
             qual: np.ndarray) -> None:
    """The return model on exact ranges: a beam that does not return becomes ``inf`` (no
    hit), one that does gets its quality → ``qual``."""
    c = RETURN_DRAW + rev_index * p.samples
    for j in range(dist.shape[0]):
        d = dist[j]
        if not math.isfinite(d):
            qual[j] = 0
            continue
        prob = return_probability(p, d, hit_r[j])
        if prob < 1.0 and uniform(key, c + j) >= prob:
            dist[j] = np.inf
            qual[j] = 0
        else:
            qual[j] = return_quality(p, d, prob)


@_jit
def _min_range(p: Params, dist: np.ndarray, qual: np.ndarray) -> None:
    """The A2 reports 0 (and quality 0) below its minimum range."""
    for j in range(dist.shape[0]):
        if dist[j] < p.range_min:
            dist[j] = 0.0
        if dist[j] == 0.0:
            qual[j] = 0


@_jit
def scan_world(i: int, p: Params, s: State) -> None:
    """Take world ``i``'s revolution at the end of its pose history: refresh its near-tree
    list and write the revolution (reported CW angles, metres, 0 = invalid) to
    ``s.rev_angle_cw[i]`` / ``s.rev_dist[i]``. (Small functions on purpose: LLVM
    optimised one big body markedly worse — 2.5× slower, measured.)"""
    rev_index = s.rev_count[i]
    c0 = first_draw(p, rev_index)
    s.rev_count[i] += 1
    geometry = _revolution(i, p, s, c0, s.rev_angle_cw[i], s.rev_dist[i])
    cand_xy, cand_r, n = geometry[0], geometry[1], geometry[2]
    sps = p.sps
    _keep_near_trees(i, p, s, s.hist[i, sps, 0], s.hist[i, sps, 1], cand_xy, cand_r, n)
    if p.return_model:
        _returns(p, s.noise_key[i], rev_index, s.rev_dist[i], geometry[11], s.rev_quality[i])
    _sensor_ranges(p, geometry[10], s.rev_dist[i])
    if p.return_model:
        _min_range(p, s.rev_dist[i], s.rev_quality[i])


@_jit
def exact_revolution(i: int, p: Params, s: State, rev_index: int):
    """For tests: revolution ``rev_index`` of world ``i`` taken from its state now, before
    the sensor model — ``(reported_angle_cw, exact_ranges, ux, uy, ox, oy, mid_x, mid_y,
    move_radius, trees_xy, trees_r)``. Changes nothing."""
    M = p.samples
    angle = np.empty(M)
    exact = np.empty(M)
    c0 = first_draw(p, rev_index)
    cand_xy, cand_r, n, ux, uy, ox, oy, mx, my, move, _, _ = _revolution(i, p, s, c0, angle,
                                                                         exact)
    return angle, exact, ux, uy, ox, oy, mx, my, move, cand_xy[:, :n].T.copy(), cand_r[:n].copy()


@_jit
def sensor_ranges(p: Params, key: np.uint64, rev_index: int, exact: np.ndarray) -> np.ndarray:
    """For tests: the sensor model of :func:`scan_world` applied to a copy of ``exact``."""
    out = exact.copy()
    z = _sample_draws(p, key, first_draw(p, rev_index))
    _sensor_ranges(p, z, out)
    return out


@_jit
def _advance_world(i: int, p: Params, s: State, actions: np.ndarray, reward: np.ndarray,
                   scanned: np.ndarray, est: Estimate | None) -> None:
    """``action_repeat`` physics steps of world ``i`` (if running): ``reward[i]`` is their
    sum, ``scanned[i]`` whether it took a revolution."""
    dt = p.dt
    step_dv = p.max_acc * dt * p.action_repeat  # the daemon's limit per decision
    reward[i] = 0.0
    scanned[i] = False
    # the action, clipped to the box, × max_speed, its norm limited to max_speed
    rqx = min(max(actions[i, 0], -1.0), 1.0) * p.max_speed
    rqy = min(max(actions[i, 1], -1.0), 1.0) * p.max_speed
    nrm = math.hypot(rqx, rqy)
    if nrm > p.max_speed:
        rqx *= p.max_speed / nrm
        rqy *= p.max_speed / nrm
    tau = s.tau_s[i]
    alpha = _lag_alpha(dt, tau)
    ch, sh = 1.0, 0.0  # the heading error's rotation: command frame → true body frame
    for k in range(p.action_repeat):
        if s.outcome[i] != RUNNING:
            break
        px, py = s.pos[i, 0], s.pos[i, 1]
        vx, vy = s.vel[i, 0], s.vel[i, 1]
        if est is not None:
            e = est.heading_err_deg[i] * (math.pi / 180.0)
            ch, sh = math.cos(e), math.sin(e)
        if p.px4:
            # the daemon rate-limits the command once, when the decision takes effect;
            # PX4 then tracks it with its lag and no further limit
            if min(s.delay_steps[i], p.action_repeat - 1) == k:
                dx, dy = rqx - s.vcmd[i, 0], rqy - s.vcmd[i, 1]
                sc = min(1.0, step_dv / max(math.hypot(dx, dy), 1e-12))
                s.vcmd[i, 0] += dx * sc
                s.vcmd[i, 1] += dy * sc
            tx, ty = s.vcmd[i, 0], s.vcmd[i, 1]
            if est is not None:  # PX4 flies the body setpoint in its estimated heading
                if est.flown:  # ... with its estimate, not the truth, at the setpoint
                    tx -= est.vel_bias[i, 0] + est.vel_err[i, 0]
                    ty -= est.vel_bias[i, 1] + est.vel_err[i, 1]
                tx, ty = ch * tx - sh * ty, sh * tx + ch * ty
            ax = alpha * (tx - vx) / dt
            ay = alpha * (ty - vy) / dt
        else:
            if p.delayed and s.delay_steps[i] > k:
                tx, ty = s.prev_v_req[i, 0], s.prev_v_req[i, 1]
            else:
                tx, ty = rqx, rqy
            if est is not None:
                if est.flown:
                    tx -= est.vel_bias[i, 0] + est.vel_err[i, 0]
                    ty -= est.vel_bias[i, 1] + est.vel_err[i, 1]
                tx, ty = ch * tx - sh * ty, sh * tx + ch * ty
            s.vcmd[i, 0] = s.vcmd[i, 0] + alpha * (tx - s.vcmd[i, 0])
            s.vcmd[i, 1] = s.vcmd[i, 1] + alpha * (ty - s.vcmd[i, 1])
            ax = (s.vcmd[i, 0] - vx) / dt  # eq. (1), clamped on the norm
            ay = (s.vcmd[i, 1] - vy) / dt
            an = math.hypot(ax, ay)
            if an > p.max_acc:
                ax *= p.max_acc / an
                ay *= p.max_acc / an
        nvx, nvy = vx + ax * dt, vy + ay * dt  # eq. (2)
        s.accel[i, 0], s.accel[i, 1] = ax, ay
        nx = px + nvx * dt + 0.5 * ax * dt * dt  # eq. (3), with the new v
        ny = py + nvy * dt + 0.5 * ay * dt * dt
        # swept collision against the near trees; clearance at the new pose
        sx, sy = nx - px, ny - py
        seg2 = max(sx * sx + sy * sy, 1e-18)
        collided = False
        clearance = np.inf
        for q in range(s.near_r.shape[1]):
            r = s.near_r[i, q]
            if r <= 0.0:
                if q >= K_NEAR:  # a longer list is sorted: past the nearest, padding to its end
                    break
                continue
            wx, wy = s.near_xy[i, q, 0] - px, s.near_xy[i, q, 1] - py
            tt = min(max((wx * sx + wy * sy) / seg2, 0.0), 1.0)
            hx, hy = wx - tt * sx, wy - tt * sy
            if math.sqrt(hx * hx + hy * hy) - r - p.drone_radius <= 0.0:
                collided = True
            ex, ey = s.near_xy[i, q, 0] - nx, s.near_xy[i, q, 1] - ny
            cl = math.sqrt(ex * ex + ey * ey) - r - p.drone_radius
            clearance = min(clearance, cl)
        if seg2 > 1e-17:
            s.path_m[i] += math.sqrt(seg2)
        s.pos[i, 0], s.pos[i, 1] = nx, ny
        s.vel[i, 0], s.vel[i, 1] = nvx, nvy
        s.steps[i] += 1
        s.min_clearance[i] = min(s.min_clearance[i], clearance)
        # the paper's four reward components, per physics step
        rw = p.r_speed * nvx * (p.r_backward if nvx < 0 else 1.0)
        rw += p.r_off_centre * abs(ny)
        if clearance < p.near_tree_m:
            rw += p.r_near * (1.0 - clearance / p.near_tree_m if p.near_graded else 1.0)
        if collided:
            rw += p.r_collision
        reward[i] += rw
        # termination, most serious first
        if not collided and not s.crossed_30[i] and nx >= p.milestone_x:
            s.crossed_30[i] = True
            s.t30_s[i] = s.steps[i] * dt
            s.path30_m[i] = s.path_m[i]
        if collided:
            s.outcome[i] = COLLISION
        elif nx >= p.goal_x:
            s.outcome[i] = SUCCESS
        elif abs(ny) > p.half_width or nx < p.x_min:
            s.outcome[i] = OUT_OF_BOUNDS
        elif s.steps[i] >= p.max_steps:
            s.outcome[i] = TIMEOUT
        # revolution bookkeeping
        for h in range(p.sps):
            s.hist[i, h, 0] = s.hist[i, h + 1, 0]
            s.hist[i, h, 1] = s.hist[i, h + 1, 1]
        s.hist[i, p.sps, 0], s.hist[i, p.sps, 1] = nx, ny
        if s.steps[i] % p.sps == 0:
            scan_world(i, p, s)
            scanned[i] = True
        if est is not None:
            _estimate_step(i, s, est, nvx, nvy, ch, sh)
    s.prev_v_req[i, 0], s.prev_v_req[i, 1] = rqx, rqy
    if est is not None:
        measure_velocity(i, s, est)


@_jit
def _estimate_step(i: int, s: State, est: Estimate, vx: float, vy: float, ch: float,
                   sh: float) -> None:
    """After a physics step: the Gauss–Markov noise takes its step, the velocity in the
    command frame (rotated by −e, plus that noise) joins the velocity history, and the
    heading error takes its random-walk step."""
    n = s.steps[i]
    h = n % (est.vel_delay + 1)
    hx, hy = ch * vx + sh * vy, -sh * vx + ch * vy
    if est.markov:
        c = ESTIMATE_DRAWS_PER_STEP * n
        ex = est.vel_phi * est.vel_err[i, 0] + est.vel_innov * normal(est.key[i], c + 1)
        ey = est.vel_phi * est.vel_err[i, 1] + est.vel_innov_y * normal(est.key[i], c + 2)
        est.vel_err[i, 0] = ex
        est.vel_err[i, 1] = ey
        hx += ex
        hy += ey
    est.vel_hist[i, h, 0] = hx
    est.vel_hist[i, h, 1] = hy
    if est.heading_walk_deg > 0.0:
        est.heading_err_deg[i] += est.heading_walk_deg * normal(
            est.key[i], ESTIMATE_DRAWS_PER_STEP * n)


# Two builds of each batch loop: serial (the default: no threads competing with a learner)
# and spread over numba's threads. Separate functions, not one function jitted twice: numba's
# cache keys on the function, so a second build of the same one would load the first.
@_jit
def scan_worlds(idx: np.ndarray, p: Params, s: State) -> None:
    for q in range(idx.shape[0]):
        scan_world(idx[q], p, s)


@numba.njit(cache=True, nogil=True, parallel=True)
def scan_worlds_parallel(idx: np.ndarray, p: Params, s: State) -> None:
    for q in numba.prange(idx.shape[0]):
        scan_world(idx[q], p, s)


@_jit
def advance(p: Params, s: State, actions: np.ndarray, reward: np.ndarray,
            scanned: np.ndarray, est: Estimate | None = None) -> None:
    """``action_repeat`` physics steps of every world; ``reward`` (n,) is summed over them,
    ``scanned`` (n,) marks worlds that took a revolution; ``est``: the estimate errors, if
    on."""
    for i in range(actions.shape[0]):
        _advance_world(i, p, s, actions, reward, scanned, est)


@numba.njit(cache=True, nogil=True, parallel=True)
def advance_parallel(p: Params, s: State, actions: np.ndarray, reward: np.ndarray,
                     scanned: np.ndarray, est: Estimate | None = None) -> None:
    """:func:`advance` with the worlds spread over numba's threads."""
    for i in numba.prange(actions.shape[0]):
        _advance_world(i, p, s, actions, reward, scanned, est)
