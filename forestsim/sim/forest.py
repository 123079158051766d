"""Forest generation (paper §3.1): a grid of 16 m cells, 30–60 trees per cell.

Trees are placed by rejection sampling, cell by cell: each cell draws up to
``max_tries`` candidates (uniform position, uniform radius); a candidate is kept when its
bark is at least ``tree_min_gap_m`` from every tree kept before it — in its own cell
*and* the neighbouring cells — and outside the clear zone around the start, until the
cell has its count. Cells are filled in four passes of non-adjacent cells
(``(ix % 2, iy % 2)``).

Two implementations of the same process, fed by the same two draws (the count, then one
``(cells, candidates, 3)`` block of uniforms), so a seed gives the same forest either way:

* :func:`generate_forest_reference` — vectorised numpy: conflict pairs from a k-d tree
  and the lexicographically-first maximal independent set in rounds (:func:`_first_fit`),
  truncated to the count. A few milliseconds a world (the original loop took 130 ms).
* :func:`generate_forest` — the plain sequential loop, compiled (numba, part of the
  ``sim`` extra), with a bucket grid for the neighbour search. Why: the simulator resets a
  world every episode and the numpy version spent its time building pair arrays; the loop
  examines only the candidates it needs (it stops when a cell is full) and is ~20× faster.
  It reproduces the reference bit for bit (same formulas, same ``np.hypot``/libm
  ``hypot``, same comparisons — the tests compare both over hundreds of seeds and
  configs). Without numba it *is* the reference.

Layout: cell ``(ix, iy)`` spans ``x0 + ix·s ≤ x < x0 + (ix+1)·s`` and likewise in y.
The grid covers the corridor plus one cell of sensing margin on every side, so the
drone's cell always has all eight neighbours while it is in bounds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from forestsim.sim.config import WorldConfig

PAD_XY = 1.0e6  # padding trees sit far away with zero radius: never hit, never near


@dataclass(frozen=True)
class GridSpec:
    x0: float
    y0: float
    cell: float
    nx: int
    ny: int

    @classmethod
    def for_config(cls, cfg: WorldConfig) -> GridSpec:
        s = cfg.forest.cell_size_m
        t = cfg.task
        # one cell of margin beyond the bounds, aligned to multiples of s
        x0 = s * (np.floor(t.x_min_m / s) - 1)
        x1 = s * (np.ceil(t.goal_x_m / s) + 1)
        yh = s * (np.ceil(t.corridor_half_width_m / s) + 1)
        return cls(float(x0), float(-yh), s, round((x1 - x0) / s), round(2 * yh / s))

    @property
    def n_cells(self) -> int:
        return self.nx * self.ny

    def cell_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ix = np.clip(np.floor((x - self.x0) / self.cell).astype(np.int64), 0, self.nx - 1)
        iy = np.clip(np.floor((y - self.y0) / self.cell).astype(np.int64), 0, self.ny - 1)
        return ix, iy


TRUNK, BRANCH, SHRUB = 0, 1, 2  # the kind of an obstacle circle (Forest.kind)


@dataclass
class Forest:
    """One world's obstacle circles, bucketed per cell (by each circle's own centre) and
    padded to ``T`` slots: the trees per cell, or more when the obstacle shapes are on."""

    grid: GridSpec
    xy: np.ndarray  # (n_cells, T, 2), cell index = ix * ny + iy
    r: np.ndarray  # (n_cells, T)
    count: np.ndarray  # (n_cells,) trees actually placed (their bases)
    trees_per_cell: int  # the count drawn for this episode
    kind: np.ndarray | None = None  # (n_cells, T) int8 TRUNK / BRANCH / SHRUB; None: trunks

    def __post_init__(self) -> None:
        if self.kind is None:
            self.kind = np.zeros(self.r.shape, dtype=np.int8)

    def flat(self) -> tuple[np.ndarray, np.ndarray]:
        m = self.r > 0
        return self.xy[m], self.r[m]


def _first_fit(n: int, lo_ix: np.ndarray, hi_ix: np.ndarray, alive: np.ndarray) -> np.ndarray:
    """Lexicographically-first maximal independent set of a conflict graph (pairs
    ``lo_ix < hi_ix``) among ``alive`` candidates, in vectorised rounds: a candidate is
    kept when no undecided conflicting candidate precedes it; its successors in conflict
    are then rejected. Equal to the sequential "keep it if it fits" loop."""
    state = np.where(alive, 0, -1)  # 0 undecided, 1 kept, -1 rejected
    while True:
        und = state == 0
        if not und.any():
            return state == 1
        blocked = np.zeros(n, dtype=bool)
        blocked[hi_ix[(state[lo_ix] == 0) & und[hi_ix]]] = True
        winners = und & ~blocked
        state[winners] = 1
        state[hi_ix[winners[lo_ix] & (state[hi_ix] == 0)]] = -1
        state[lo_ix[winners[hi_ix] & (state[lo_ix] == 0)]] = -1


def _draw(cfg: WorldConfig, rng: np.random.Generator) -> tuple[GridSpec, int, np.ndarray]:
    """The only random draws of a forest, in this order: the episode's count per cell,
    then ``u`` of shape ``(cells, candidates, 3)`` (x, y, radius in [0, 1)). Everything
    after is deterministic, so both placements below give the same forest for a seed."""
    fc = cfg.forest
    grid = GridSpec.for_config(cfg)
    lo, hi = fc.trees_per_cell
    target = int(rng.integers(lo, hi + 1))
    n_cand = int(min(fc.max_tries, max(4 * target, 60)))
    u = rng.random((grid.n_cells, n_cand, 3))
    return grid, target, u


def generate_forest_reference(cfg: WorldConfig, rng: np.random.Generator) -> Forest:
    """The vectorised numpy placement (the reference, and the fallback without numba).

    Cells are filled in four passes of non-adjacent cells (``(ix % 2, iy % 2)``), so
    within a pass no two cells interact, and each candidate is tested against the trees
    already placed in neighbouring cells by earlier passes — exactly what a cell-by-cell
    rejection-sampling loop does, without the loop. Within a cell, the first-fit set
    truncated to the cell's count *is* the sequential process (a candidate's fate depends
    only on earlier candidates)."""
    fc = cfg.forest
    grid, target, u = _draw(cfg, rng)
    hi = fc.trees_per_cell[1]
    n_cand = u.shape[1]
    C = grid.n_cells
    ix = np.repeat(np.arange(grid.nx), grid.ny)
    iy = np.tile(np.arange(grid.ny), grid.nx)
    cx = grid.x0 + (ix[:, None] + u[..., 0]) * grid.cell
    cy = grid.y0 + (iy[:, None] + u[..., 1]) * grid.cell
    cr = fc.tree_radius_m[0] + u[..., 2] * (fc.tree_radius_m[1] - fc.tree_radius_m[0])
    reach = 2 * fc.tree_radius_m[1] + fc.tree_min_gap_m
    T = hi
    xy = np.full((C, T, 2), PAD_XY)
    r = np.zeros((C, T))
    count = np.zeros(C, dtype=np.int64)
    placed_xy = np.zeros((0, 2))
    placed_r = np.zeros(0)
    colour = (ix % 2) * 2 + (iy % 2)
    for c in range(4):
        cells = np.nonzero(colour == c)[0]
        if len(cells) == 0:
            continue
        pts = np.stack([cx[cells].ravel(), cy[cells].ravel()], axis=1)
        rad = cr[cells].ravel()
        n = len(rad)
        alive = np.hypot(pts[:, 0], pts[:, 1]) - rad >= fc.clear_zone_m
        m = len(placed_r)
        both = np.concatenate([placed_xy, pts])
        pairs = cKDTree(both).query_pairs(reach, output_type="ndarray")
        if len(pairs):
            i, j = pairs[:, 0], pairs[:, 1]
            both_r = np.concatenate([placed_r, rad])
            d = np.hypot(*(both[i] - both[j]).T)
            bad = d < both_r[i] + both_r[j] + fc.tree_min_gap_m
            i, j = np.minimum(i[bad], j[bad]), np.maximum(i[bad], j[bad])
            # blocked by an already placed tree (i < m <= j)
            alive[j[(i < m) & (j >= m)] - m] = False
            cand = (i >= m)
            lo_ix, hi_ix = i[cand] - m, j[cand] - m
            keep = alive[lo_ix] & alive[hi_ix]
            lo_ix, hi_ix = lo_ix[keep], hi_ix[keep]
        else:
            lo_ix = hi_ix = np.zeros(0, dtype=np.int64)
        kept = _first_fit(n, lo_ix, hi_ix, alive).reshape(len(cells), n_cand)
        rank = np.cumsum(kept, axis=1) * kept
        sel = (rank >= 1) & (rank <= target)
        rows, slots = np.nonzero(sel)
        cell_ids = cells[rows]
        col = rank[rows, slots] - 1
        xy[cell_ids, col, 0] = cx[cell_ids, slots]
        xy[cell_ids, col, 1] = cy[cell_ids, slots]
        r[cell_ids, col] = cr[cell_ids, slots]
        count[cells] = sel.sum(axis=1)
        placed_xy = np.concatenate([placed_xy, np.stack([cx[cell_ids, slots],
                                                         cy[cell_ids, slots]], axis=1)])
        placed_r = np.concatenate([placed_r, cr[cell_ids, slots]])
    return shape_forest(cfg, Forest(grid=grid, xy=xy, r=r, count=count,
                                    trees_per_cell=target), rng)


# --------------------------------------------------------------------------------------
# The sequential rejection sampler, compiled. Same arithmetic as the reference, term for
# term: x = x0 + (ix + u0)·s, r = r0 + u2·(r1 − r0), the clear zone as
# ``hypot(x, y) − r >= clear``, a conflict as ``d <= |reach|`` (the k-d tree's query
# radius — a cKDTree query with a negative radius acts as its absolute value) and
# ``d < (r_a + r_b) + gap`` with ``d = hypot(dx, dy)`` — numba's math.hypot is libm's
# hypot, as np.hypot is (Python's own math.hypot is not, which is why the tests' scalar
# loops use np.hypot). The bucket grid and the squared-distance skip only decide which
# pairs get the exact test; their margins are generous, so they never drop a conflict.
#
# Within a pass the reference takes the first-fit set over *all* candidates and then
# truncates each cell to its count. When same-pass cells cannot interact (|reach| below
# the one-cell gap between them, always in practice) a cell's surplus candidates affect
# nothing, so the loop stops when the cell is full. Otherwise (a gap or radius of a cell's
# size) the surplus first-fit trees still block candidates of other cells of the pass, as
# in the reference: the loop runs every candidate and retires the surplus at pass end.
try:
    import numba as _numba
except ImportError:  # pragma: no cover - numba is in the sim extra
    _numba = None


def _place_py(u, nx, ny, x0, y0, s, r0, dr, gap, clear, areach, target, stop_early,
              xy, r, count):  # pragma: no cover - compiled
    C, n_cand = u.shape[0], u.shape[1]
    # buckets of side b >= |reach|: a conflicting tree is in the 3 × 3 around a candidate
    W, H = nx * s, ny * s
    b = max(areach * (1.0 + 1e-6) + 1e-9, W / 256.0, H / 256.0)
    nbx = int(W / b) + 1
    nby = int(H / b) + 1
    lim = areach * (1.0 + 1e-6) + 1e-9
    lim2 = lim * lim
    head = np.full(nbx * nby, -1, dtype=np.int64)
    cap = C * n_cand if not stop_early else C * max(min(target, n_cand), 0)
    tx = np.empty(cap)
    ty = np.empty(cap)
    tr = np.empty(cap)
    nxt = np.empty(cap, dtype=np.int64)
    rank = np.empty(cap, dtype=np.int64)
    dead = np.zeros(cap, dtype=np.bool_)
    n = 0
    for colour in range(4):
        first = n
        for cell in range(C):
            ix = cell // ny
            iy = cell - ix * ny
            if (ix % 2) * 2 + iy % 2 != colour:
                continue
            k = 0
            for j in range(n_cand):
                if stop_early and k >= target:
                    break
                x = x0 + (ix + u[cell, j, 0]) * s
                y = y0 + (iy + u[cell, j, 1]) * s
                rr = r0 + u[cell, j, 2] * dr
                if not (math.hypot(x, y) - rr >= clear):
                    continue
                bx = min(max(int(np.floor((x - x0) / b)), 0), nbx - 1)
                by = min(max(int(np.floor((y - y0) / b)), 0), nby - 1)
                fits = True
                for qx in range(max(bx - 1, 0), min(bx + 2, nbx)):
                    for qy in range(max(by - 1, 0), min(by + 2, nby)):
                        t = head[qx * nby + qy]
                        while t >= 0:
                            if not dead[t]:
                                dx = tx[t] - x
                                dy = ty[t] - y
                                if dx * dx + dy * dy <= lim2:
                                    d = math.hypot(dx, dy)
                                    if d <= areach and d < (tr[t] + rr) + gap:
                                        fits = False
                                        break
                            t = nxt[t]
                        if not fits:
                            break
                    if not fits:
                        break
                if not fits:
                    continue
                q = bx * nby + by
                tx[n] = x
                ty[n] = y
                tr[n] = rr
                rank[n] = k
                nxt[n] = head[q]
                head[q] = n
                n += 1
                if k < target:
                    xy[cell, k, 0] = x
                    xy[cell, k, 1] = y
                    r[cell, k] = rr
                k += 1
            count[cell] = max(min(k, target), 0)
        for t in range(first, n):  # the surplus of a full cell is not a tree
            if rank[t] >= target:
                dead[t] = True


_place = (_numba.njit(cache=True, nogil=True)(_place_py) if _numba is not None else None)
HAVE_COMPILED_FOREST = _place is not None


def generate_forest(cfg: WorldConfig, rng: np.random.Generator) -> Forest:
    """A world's forest: the draws of :func:`_draw`, placed by the compiled sequential
    sampler — bitwise the forest of :func:`generate_forest_reference` for the same rng
    state, in well under a millisecond. Without numba, the reference itself."""
    if _place is None:
        return generate_forest_reference(cfg, rng)
    fc = cfg.forest
    grid, target, u = _draw(cfg, rng)
    T = fc.trees_per_cell[1]
    C = grid.n_cells
    xy = np.full((C, T, 2), PAD_XY)
    r = np.zeros((C, T))
    count = np.zeros(C, dtype=np.int64)
    r0 = float(fc.tree_radius_m[0])
    dr = float(fc.tree_radius_m[1] - fc.tree_radius_m[0])
    gap = float(fc.tree_min_gap_m)
    areach = abs(float(2 * fc.tree_radius_m[1] + fc.tree_min_gap_m))
    s = float(grid.cell)
    # same-pass cells are a full cell apart: closer than |reach| only if |reach| ~ s
    stop_early = areach * (1.0 + 1e-6) + 1e-9 < s
    _place(u, grid.nx, grid.ny, grid.x0, grid.y0, s, r0, dr, gap, float(fc.clear_zone_m),
           areach, target, stop_early, xy, r, count)
    return shape_forest(cfg, Forest(grid=grid, xy=xy, r=r, count=count,
                                    trees_per_cell=target), rng)


# --------------------------------------------------------------------------------------
# Obstacle shapes (ForestConfig.trunk_irregularity … shrubs_per_cell). The trunks are
# placed as above; each switch then draws from a stream of its own (seeded from one draw
# the forest's rng makes after its placement draws), per trunk in placement order, so a
# switch turned on changes neither the trunks nor another switch's draws.
STREAMS = ("irregularity", "lean", "cluster", "branch", "shrubs")
DRAW_WIDTH = {"irregularity": 8, "lean": 2, "cluster": 5, "branch": 4}  # uniforms per trunk
LOBE = 0.6  # lobe radius of an irregular trunk, × its nominal radius
CHAIN_STEP = 1.9  # centre spacing of a branch's circles, × their radius: they overlap
SHRUB_TRIES = 16  # candidate spots per shrub; a shrub that fits in none is left out


def trunk_circles(fc, height_m: float, base_xy: np.ndarray, base_r: np.ndarray,
                  draws: dict[str, np.ndarray]):
    """The circles of trunks with bases ``base_xy`` (n, 2), nominal radii ``base_r`` (n,)
    in the scan plane ``height_m`` above their bases, from the switches' uniforms ``draws``
    (name → (n, DRAW_WIDTH[name]); a switch that is off needs none). Returns
    ``(xy (m, 2), r (m,), kind (m,), section_xy (n, 2))``: the leaned cross-sections' centres
    last. Every circle stays within ``base_r·(1 + trunk_irregularity)`` of its section
    centre, except the branches."""
    n = len(base_r)
    irr = float(fc.trunk_irregularity)
    ext = base_r * (1.0 + irr)
    centre = base_xy.astype(float).copy()
    if fc.trunk_lean_deg > 0:
        u = draws["lean"]
        off = height_m * np.tan(np.deg2rad(fc.trunk_lean_deg * u[:, 0]))
        off = off[:, None] * np.stack([np.cos(2 * np.pi * u[:, 1]),
                                       np.sin(2 * np.pi * u[:, 1])], axis=1)
        # a section leaning into the start's clear zone leans the other way (or stands)
        ok = [np.hypot(*(base_xy + k * off).T) - ext >= fc.clear_zone_m for k in (1, -1)]
        sign = np.where(ok[0], 1.0, np.where(ok[1], -1.0, 0.0))
        centre = base_xy + sign[:, None] * off
    # five circle slots per trunk (radius 0: none); slot 0 carries the branch
    cx = np.repeat(centre[:, :1], 5, axis=1)
    cy = np.repeat(centre[:, 1:], 5, axis=1)
    cr = np.zeros((n, 5))
    cr[:, 0] = base_r * (1.0 - irr)
    if irr > 0:
        u = draws["irregularity"]
        th = 2 * np.pi * u[:, 0]
        side = np.floor(3 * u[:, 3]).clip(0, 2)
        ang = np.stack([th, th + np.pi, th + np.pi / 2 + (u[:, 4] - 0.5) * np.pi / 3,
                        th - np.pi / 2 + (u[:, 5] - 0.5) * np.pi / 3], axis=1)
        # elongated along th (both ends out to r(1 + irr·e), e ∈ [0.5, 1]), narrower across
        reach = base_r[:, None] * np.stack([1 + irr * (0.5 + 0.5 * u[:, 1]),
                                            1 + irr * (0.5 + 0.5 * u[:, 2]),
                                            1 - irr * u[:, 6], 1 - irr * u[:, 7]], axis=1)
        lr = np.minimum(LOBE * base_r[:, None], reach)
        lr[:, 2] *= side >= 1
        lr[:, 3] *= side >= 2
        cx[:, 1:] += (reach - lr) * np.cos(ang)
        cy[:, 1:] += (reach - lr) * np.sin(ang)
        cr[:, 1:] = lr
    if fc.cluster_prob > 0:
        u = draws["cluster"]
        on = u[:, 0] < fc.cluster_prob
        stems = 2 + (u[:, 1] >= 0.5)
        e = base_r * (0.85 + 0.15 * u[:, 2])  # the stems' outer extent
        gap = np.minimum(0.05 * u[:, 3], 0.2 * e)  # touching to 5 cm apart
        sn = np.sin(np.pi / stems)
        rs = (2 * e * sn - gap) / (2 * sn + 2)  # neighbours' centres 2·rs + gap apart
        ang = 2 * np.pi * u[:, 4:5] + 2 * np.pi * np.arange(3)[None, :] / stems[:, None]
        sx = centre[:, :1] + (e - rs)[:, None] * np.cos(ang)
        sy = centre[:, 1:] + (e - rs)[:, None] * np.sin(ang)
        sr = np.where(np.arange(3)[None, :] < stems[:, None], rs[:, None], 0.0)
        cx[on] = np.concatenate([sx, np.repeat(centre[:, :1], 2, axis=1)], axis=1)[on]
        cy[on] = np.concatenate([sy, np.repeat(centre[:, 1:], 2, axis=1)], axis=1)[on]
        cr[on] = np.concatenate([sr, np.zeros((n, 2))], axis=1)[on]
    keep = cr > 0
    xy = np.stack([cx[keep], cy[keep]], axis=1)
    r = cr[keep]
    kind = np.full(len(r), TRUNK, dtype=np.int8)
    if fc.branch_prob > 0:
        u = draws["branch"]
        on = u[:, 0] < fc.branch_prob
        lo, hi = fc.branch_length_m
        length = (lo + u[:, 1] * (hi - lo))[on]
        lo, hi = fc.branch_radius_m
        rb = (lo + u[:, 2] * (hi - lo))[on]
        d = 2 * np.pi * u[on, 3]
        k = np.ceil(np.maximum(length - 2 * rb, 0.0) / (CHAIN_STEP * rb)).astype(np.int64) + 1
        tree = np.repeat(np.arange(len(rb)), k)
        first = np.repeat(np.cumsum(k) - k, k)
        t = (np.arange(len(tree)) - first) / np.maximum(k[tree] - 1, 1)
        # from slot 0's bark out to its bark + length, along d
        s = cr[on, 0][tree] + rb[tree] + t * (length[tree] - 2 * rb[tree])
        bxy = np.stack([cx[on, 0][tree] + s * np.cos(d[tree]),
                        cy[on, 0][tree] + s * np.sin(d[tree])], axis=1)
        xy = np.concatenate([xy, bxy])
        r = np.concatenate([r, rb[tree]])
        kind = np.concatenate([kind, np.full(len(tree), BRANCH, dtype=np.int8)])
    return xy, r, kind, centre


def _shrub_spots_py(sx, sy, outer, ok, pick):  # pragma: no cover - compiled
    """Shrub by shrub, its first candidate spot (``ok``) clear of the shrubs placed before
    it → ``pick`` (−1: none fits)."""
    for j in range(sx.shape[0]):
        for q in range(sx.shape[1]):
            if not ok[j, q]:
                continue
            fits = True
            for t in range(j):
                if pick[t] >= 0:
                    k = pick[t]
                    if math.hypot(sx[j, q] - sx[t, k], sy[j, q] - sy[t, k]) \
                            < outer[j, q] + outer[t, k]:
                        fits = False
                        break
            if fits:
                pick[j] = q
                break


_shrub_spots = (_numba.njit(cache=True, nogil=True)(_shrub_spots_py)
                if _numba is not None else None)


def shrub_circles(fc, grid: GridSpec, trunk_xy: np.ndarray, trunk_r: np.ndarray,
                  rng: np.random.Generator):
    """Shrubs: per cell a count drawn from ``shrubs_per_cell``, each a disc of radius drawn
    from ``shrub_radius_m`` at a spot clear of every trunk circle, of the other shrubs and of
    the start's clear zone, scattered with twigs — one per square of side
    1/√``shrub_density_per_m2`` (a jittered grid), radius from ``twig_radius_m``, those inside
    the disc. Returns ``(xy (m, 2), r (m,))``."""
    lo, hi = fc.shrubs_per_cell
    counts = rng.integers(lo, hi + 1, size=grid.n_cells)
    cells = np.repeat(np.arange(grid.n_cells), counts)
    u = rng.random((len(cells), SHRUB_TRIES, 3))
    ix, iy = (cells // grid.ny)[:, None], (cells % grid.ny)[:, None]
    sx = grid.x0 + (ix + u[..., 0]) * grid.cell
    sy = grid.y0 + (iy + u[..., 1]) * grid.cell
    rlo, rhi = fc.shrub_radius_m
    sr = rlo + u[..., 2] * (rhi - rlo)
    outer = sr + fc.twig_radius_m[1]
    ok = np.hypot(sx, sy) - outer >= fc.clear_zone_m
    if len(trunk_r):  # conservative: the nearest centre against the largest trunk circle
        d, _ = cKDTree(trunk_xy).query(np.stack([sx.ravel(), sy.ravel()], axis=1))
        ok &= d.reshape(sx.shape) >= outer + trunk_r.max()
    pick = np.full(len(cells), -1, dtype=np.int64)
    (_shrub_spots or _shrub_spots_py)(sx, sy, outer, ok, pick)
    j = np.flatnonzero(pick >= 0)
    if not len(j):
        return np.zeros((0, 2)), np.zeros(0)
    cxy = np.stack([sx[j, pick[j]], sy[j, pick[j]]], axis=1)
    R = sr[j, pick[j]]
    a = 1.0 / math.sqrt(fc.shrub_density_per_m2)
    g = math.ceil(2 * rhi / a) + 1  # squares per side of the largest shrub
    w = rng.random((len(R), g, g, 3))
    k = np.arange(g) - 0.5 * g
    tx = cxy[:, 0, None, None] + (k[:, None] + w[..., 0]) * a
    ty = cxy[:, 1, None, None] + (k[None, :] + w[..., 1]) * a
    tlo, thi = fc.twig_radius_m
    tr = tlo + w[..., 2] * (thi - tlo)
    inside = np.hypot(tx - cxy[:, 0, None, None], ty - cxy[:, 1, None, None]) <= R[:, None, None]
    return np.stack([tx[inside], ty[inside]], axis=1), tr[inside]


def shape_forest(cfg: WorldConfig, forest: Forest, rng: np.random.Generator) -> Forest:
    """The placed trunks → the world's obstacle circles with the shape switches on
    (``forest`` itself when they are all off: its draws and arrays untouched)."""
    fc = cfg.forest
    if not fc.shaped:
        return forest
    seed = int(rng.integers(0, 2**63))
    streams = {name: np.random.default_rng(np.random.SeedSequence([seed, k]))
               for k, name in enumerate(STREAMS)}
    m = forest.r > 0
    base_xy, base_r = forest.xy[m], forest.r[m]
    on = {"irregularity": fc.trunk_irregularity > 0, "lean": fc.trunk_lean_deg > 0,
          "cluster": fc.cluster_prob > 0, "branch": fc.branch_prob > 0}
    draws = {name: streams[name].random((len(base_r), w))
             for name, w in DRAW_WIDTH.items() if on[name]}
    xy, r, kind, _ = trunk_circles(fc, cfg.sensor.altitude_m, base_xy, base_r, draws)
    if fc.shrubs_per_cell[1] > 0:
        trunk = kind == TRUNK
        sxy, sr = shrub_circles(fc, forest.grid, xy[trunk], r[trunk], streams["shrubs"])
        xy = np.concatenate([xy, sxy])
        r = np.concatenate([r, sr])
        kind = np.concatenate([kind, np.full(len(sr), SHRUB, dtype=np.int8)])
    # nothing inside the start's clear zone (a lobe, a branch's tip, a twig)
    clear = np.hypot(xy[:, 0], xy[:, 1]) - r >= fc.clear_zone_m
    xy, r, kind = xy[clear], r[clear], kind[clear]
    return bucket(forest, xy, r, kind)


def bucket(forest: Forest, xy: np.ndarray, r: np.ndarray, kind: np.ndarray) -> Forest:
    """Circles → ``forest``'s cells by their own centres, in order, padded to a common
    ``T`` (at least the trees per cell, rounded up to a multiple of 16)."""
    g = forest.grid
    ix, iy = g.cell_of(xy[:, 0], xy[:, 1])
    cell = ix * g.ny + iy
    order = np.argsort(cell, kind="stable")
    cell = cell[order]
    per = np.bincount(cell, minlength=g.n_cells)
    slot = np.arange(len(cell)) - np.repeat(np.cumsum(per) - per, per)
    T = max(forest.r.shape[1], -(-int(per.max(initial=0)) // 16) * 16)
    out_xy = np.full((g.n_cells, T, 2), PAD_XY)
    out_r = np.zeros((g.n_cells, T))
    out_kind = np.zeros((g.n_cells, T), dtype=np.int8)
    out_xy[cell, slot] = xy[order]
    out_r[cell, slot] = r[order]
    out_kind[cell, slot] = kind[order]
    return Forest(grid=g, xy=out_xy, r=out_r, count=forest.count,
                  trees_per_cell=forest.trees_per_cell, kind=out_kind)
