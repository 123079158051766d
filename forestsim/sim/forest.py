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

Obstacle shapes (``ForestConfig.trunk_irregularity`` … ``shrubs_per_cell``, off by default):
the trunks are placed as above, then :func:`shape_forest` turns each into circles — a lobed
outline, a leaning section, stems, a branch's chain — and scatters shrubs' twigs, every
circle bucketed by its own centre with its kind (``Forest.kind``). The ray cast and the
swept-disc collision see circles, whatever they make up.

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
KIND_NAMES = ("trunk", "branch", "shrub")  # by kind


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


def _trunks_py(bx, by, br, h, irr, lean_max_deg, clear, cluster_p, branch_p, blen, brad,
               u_irr, u_lean, u_cl, u_br):  # pragma: no cover - compiled
    """:func:`trunk_circles`' loop: per trunk its section centre (lean), up to five circles
    (core and lobes, or stems) and its branch's chain, each a pure function of its draws."""
    n = br.shape[0]
    cen = np.empty((n, 2))
    slots = np.zeros((n, 5, 3))  # x, y, r (0: none)
    nb = np.zeros(n, dtype=np.int64)  # circles of the trunk's branch
    total = 0
    for t in range(n):
        r0 = br[t]
        ext = r0 * (1.0 + irr)
        cx, cy = bx[t], by[t]
        if lean_max_deg > 0.0:
            off = h * math.tan(math.radians(lean_max_deg * u_lean[t, 0]))
            ox = off * math.cos(2.0 * math.pi * u_lean[t, 1])
            oy = off * math.sin(2.0 * math.pi * u_lean[t, 1])
            # a section leaning into the start's clear zone leans the other way (or stands)
            if math.hypot(cx + ox, cy + oy) - ext >= clear:
                cx, cy = cx + ox, cy + oy
            elif math.hypot(cx - ox, cy - oy) - ext >= clear:
                cx, cy = cx - ox, cy - oy
        cen[t, 0], cen[t, 1] = cx, cy
        for q in range(5):
            slots[t, q, 0], slots[t, q, 1] = cx, cy
        slots[t, 0, 2] = r0 * (1.0 - irr)
        if cluster_p > 0.0 and u_cl[t, 0] < cluster_p:
            stems = 3 if u_cl[t, 1] >= 0.5 else 2
            e = r0 * (0.85 + 0.15 * u_cl[t, 2])  # the stems' outer extent
            gap = min(0.05 * u_cl[t, 3], 0.2 * e)  # touching to 5 cm apart
            sn = math.sin(math.pi / stems)
            rs = (2.0 * e * sn - gap) / (2.0 * sn + 2.0)  # neighbours 2·rs + gap apart
            for q in range(stems):
                a = 2.0 * math.pi * u_cl[t, 4] + 2.0 * math.pi * q / stems
                slots[t, q, 0] = cx + (e - rs) * math.cos(a)
                slots[t, q, 1] = cy + (e - rs) * math.sin(a)
                slots[t, q, 2] = rs
        elif irr > 0.0:
            th = 2.0 * math.pi * u_irr[t, 0]
            side = min(math.floor(3.0 * u_irr[t, 3]), 2)
            # elongated along th (both ends out to r(1 + irr·e), e ∈ [0.5, 1]), narrower across
            for q in range(4):
                if q == 0:
                    a, reach = th, 1.0 + irr * (0.5 + 0.5 * u_irr[t, 1])
                elif q == 1:
                    a, reach = th + math.pi, 1.0 + irr * (0.5 + 0.5 * u_irr[t, 2])
                elif q == 2:
                    a = th + 0.5 * math.pi + (u_irr[t, 4] - 0.5) * math.pi / 3.0
                    reach = 1.0 - irr * u_irr[t, 6]
                else:
                    a = th - 0.5 * math.pi + (u_irr[t, 5] - 0.5) * math.pi / 3.0
                    reach = 1.0 - irr * u_irr[t, 7]
                if q >= 2 and side < q - 1:
                    continue
                reach *= r0
                lr = min(LOBE * r0, reach)
                slots[t, q + 1, 0] = cx + (reach - lr) * math.cos(a)
                slots[t, q + 1, 1] = cy + (reach - lr) * math.sin(a)
                slots[t, q + 1, 2] = lr
        for q in range(5):
            total += slots[t, q, 2] > 0.0
        if branch_p > 0.0 and u_br[t, 0] < branch_p:
            length = blen[0] + u_br[t, 1] * (blen[1] - blen[0])
            rb = brad[0] + u_br[t, 2] * (brad[1] - brad[0])
            nb[t] = math.ceil(max(length - 2.0 * rb, 0.0) / (CHAIN_STEP * rb)) + 1
            total += nb[t]
    out = np.empty((total, 3))
    kind = np.empty(total, dtype=np.int8)
    m = 0
    for t in range(n):
        for q in range(5):
            if slots[t, q, 2] > 0.0:
                out[m, 0], out[m, 1], out[m, 2] = slots[t, q, 0], slots[t, q, 1], slots[t, q, 2]
                kind[m] = TRUNK
                m += 1
    for t in range(n):
        k = nb[t]
        if k == 0:
            continue
        length = blen[0] + u_br[t, 1] * (blen[1] - blen[0])
        rb = brad[0] + u_br[t, 2] * (brad[1] - brad[0])
        d = 2.0 * math.pi * u_br[t, 3]
        c, sn = math.cos(d), math.sin(d)
        for j in range(k):
            # from slot 0's bark out to its bark + length, along d
            f = slots[t, 0, 2] + rb + j / max(k - 1, 1) * (length - 2.0 * rb)
            out[m, 0], out[m, 1], out[m, 2] = slots[t, 0, 0] + f * c, slots[t, 0, 1] + f * sn, rb
            kind[m] = BRANCH
            m += 1
    return out, kind, cen


_trunks = (_numba.njit(cache=True, nogil=True)(_trunks_py) if _numba is not None
           else _trunks_py)


def trunk_circles(fc, height_m: float, base_xy: np.ndarray, base_r: np.ndarray,
                  draws: dict[str, np.ndarray]):
    """The circles of trunks with bases ``base_xy`` (n, 2), nominal radii ``base_r`` (n,)
    in the scan plane ``height_m`` above their bases, from the switches' uniforms ``draws``
    (name → (n, DRAW_WIDTH[name]); a switch that is off needs none). Returns
    ``(xy (m, 2), r (m,), kind (m,), section_xy (n, 2))``: each trunk's circles in turn,
    then the branches'. Every trunk circle stays within ``base_r·(1 + trunk_irregularity)``
    of its leaned section's centre; a branch starts at the bark of the first one (the
    core, or a stem)."""
    n = len(base_r)
    u = {k: np.ascontiguousarray(draws[k], dtype=float) if k in draws else np.zeros((n, w))
         for k, w in DRAW_WIDTH.items()}
    out, kind, centre = _trunks(
        np.ascontiguousarray(base_xy[:, 0], dtype=float),
        np.ascontiguousarray(base_xy[:, 1], dtype=float),
        np.ascontiguousarray(base_r, dtype=float), float(height_m),
        float(fc.trunk_irregularity), float(fc.trunk_lean_deg), float(fc.clear_zone_m),
        float(fc.cluster_prob), float(fc.branch_prob),
        np.array(fc.branch_length_m, dtype=float), np.array(fc.branch_radius_m, dtype=float),
        u["irregularity"], u["lean"], u["cluster"], u["branch"])
    return out[:, :2], out[:, 2], kind, centre


def _shrub_spots_py(sx, sy, outer, ok, tx, ty, tr, x0, y0, w, h, pick):  # pragma: no cover
    """Shrub by shrub, its first candidate spot (``ok``) whose disc ``outer`` overlaps no
    trunk circle (``tx``, ``ty``, ``tr``; a bucket grid of the largest conflict distance
    finds them) and no shrub placed before it → ``pick`` (−1: none fits)."""
    b = max(np.max(outer) + (np.max(tr) if tr.shape[0] else 0.0), w / 512.0, h / 512.0)
    nbx, nby = int(w / b) + 1, int(h / b) + 1
    head = np.full(nbx * nby, -1, dtype=np.int64)
    nxt = np.empty(tr.shape[0], dtype=np.int64)
    for t in range(tr.shape[0]):
        q = min(max(int((tx[t] - x0) / b), 0), nbx - 1) * nby \
            + min(max(int((ty[t] - y0) / b), 0), nby - 1)
        nxt[t] = head[q]
        head[q] = t
    for j in range(sx.shape[0]):
        for q in range(sx.shape[1]):
            if not ok[j, q]:
                continue
            x, y, o = sx[j, q], sy[j, q], outer[j, q]
            fits = True
            bx = min(max(int((x - x0) / b), 0), nbx - 1)
            by = min(max(int((y - y0) / b), 0), nby - 1)
            for qx in range(max(bx - 1, 0), min(bx + 2, nbx)):
                for qy in range(max(by - 1, 0), min(by + 2, nby)):
                    t = head[qx * nby + qy]
                    while t >= 0 and fits:
                        if math.hypot(tx[t] - x, ty[t] - y) < o + tr[t]:
                            fits = False
                        t = nxt[t]
            for t in range(j):
                if fits and pick[t] >= 0:
                    k = pick[t]
                    if math.hypot(x - sx[t, k], y - sy[t, k]) < o + outer[t, k]:
                        fits = False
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
    pick = np.full(len(cells), -1, dtype=np.int64)
    (_shrub_spots or _shrub_spots_py)(
        sx, sy, outer, ok, np.ascontiguousarray(trunk_xy[:, 0]),
        np.ascontiguousarray(trunk_xy[:, 1]), np.ascontiguousarray(trunk_r, dtype=float),
        grid.x0, grid.y0, grid.nx * grid.cell, grid.ny * grid.cell, pick)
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

    def stream(name: str) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([seed, STREAMS.index(name)]))

    m = forest.r > 0
    base_xy, base_r = forest.xy[m], forest.r[m]
    on = {"irregularity": fc.trunk_irregularity > 0, "lean": fc.trunk_lean_deg > 0,
          "cluster": fc.cluster_prob > 0, "branch": fc.branch_prob > 0}
    draws = {name: stream(name).random((len(base_r), w))
             for name, w in DRAW_WIDTH.items() if on[name]}
    xy, r, kind, _ = trunk_circles(fc, cfg.sensor.altitude_m, base_xy, base_r, draws)
    if fc.shrubs_per_cell[1] > 0:
        trunk = kind == TRUNK
        sxy, sr = shrub_circles(fc, forest.grid, xy[trunk], r[trunk], stream("shrubs"))
        xy = np.concatenate([xy, sxy])
        r = np.concatenate([r, sr])
        kind = np.concatenate([kind, np.full(len(sr), SHRUB, dtype=np.int8)])
    # nothing inside the start's clear zone (a lobe, a branch's tip, a twig)
    clear = np.hypot(xy[:, 0], xy[:, 1]) - r >= fc.clear_zone_m
    xy, r, kind = xy[clear], r[clear], kind[clear]
    return bucket(forest, xy, r, kind)


def _bucket_py(xy, r, kind, x0, y0, s, nx, ny, t_min):  # pragma: no cover - compiled
    """:func:`bucket`'s counting sort: circle ``k`` to its cell (as ``GridSpec.cell_of``),
    in order."""
    n = r.shape[0]
    cell = np.empty(n, dtype=np.int64)
    per = np.zeros(nx * ny, dtype=np.int64)
    for k in range(n):
        ix = min(max(int(np.floor((xy[k, 0] - x0) / s)), 0), nx - 1)
        iy = min(max(int(np.floor((xy[k, 1] - y0) / s)), 0), ny - 1)
        cell[k] = ix * ny + iy
        per[cell[k]] += 1
    T = max(t_min, -(-per.max() // 16) * 16) if n else t_min
    out_xy = np.full((nx * ny, T, 2), PAD_XY)
    out_r = np.zeros((nx * ny, T))
    out_kind = np.zeros((nx * ny, T), dtype=np.int8)
    per[:] = 0
    for k in range(n):
        c = cell[k]
        out_xy[c, per[c], 0] = xy[k, 0]
        out_xy[c, per[c], 1] = xy[k, 1]
        out_r[c, per[c]] = r[k]
        out_kind[c, per[c]] = kind[k]
        per[c] += 1
    return out_xy, out_r, out_kind


_bucket = (_numba.njit(cache=True, nogil=True)(_bucket_py) if _numba is not None
           else _bucket_py)


def bucket(forest: Forest, xy: np.ndarray, r: np.ndarray, kind: np.ndarray) -> Forest:
    """Circles → ``forest``'s cells by their own centres, in order, padded to a common
    ``T`` (at least the trees per cell, rounded up to a multiple of 16)."""
    g = forest.grid
    out_xy, out_r, out_kind = _bucket(np.ascontiguousarray(xy, dtype=float),
                                      np.ascontiguousarray(r, dtype=float),
                                      np.ascontiguousarray(kind, dtype=np.int8), g.x0, g.y0,
                                      float(g.cell), g.nx, g.ny, forest.r.shape[1])
    return Forest(grid=g, xy=out_xy, r=out_r, count=forest.count,
                  trees_per_cell=forest.trees_per_cell, kind=out_kind)
