"""Forest generation (paper §3.1): a grid of 16 m cells, 30–60 trees per cell.

Trees are placed by rejection sampling, cell by cell: each cell draws up to
``max_tries`` candidates (uniform position, uniform radius); a candidate is kept when its
bark is at least ``tree_min_gap_m`` from every tree kept before it — in its own cell
*and* the neighbouring cells — and outside the clear zone around the start, until the
cell has its count. Keeping "the first candidate that fits, in draw order" is the
lexicographically-first maximal independent set of the candidates' conflict graph; we
compute it with vectorised rounds (:func:`_first_fit`) instead of a Python loop, which
makes a whole world take a few milliseconds instead of the original's 130 ms.

Layout: cell ``(ix, iy)`` spans ``x0 + ix·s ≤ x < x0 + (ix+1)·s`` and likewise in y.
The grid covers the corridor plus one cell of sensing margin on every side, so the
drone's cell always has all eight neighbours while it is in bounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from forestsim.config import WorldConfig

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


@dataclass
class Forest:
    """One world's trees, bucketed per cell and padded to ``max_per_cell``."""

    grid: GridSpec
    xy: np.ndarray  # (n_cells, T, 2), cell index = ix * ny + iy
    r: np.ndarray  # (n_cells, T)
    count: np.ndarray  # (n_cells,) trees actually placed
    trees_per_cell: int  # the count drawn for this episode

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


def generate_forest(cfg: WorldConfig, rng: np.random.Generator) -> Forest:
    """Cells are filled in four passes of non-adjacent cells (``(ix % 2, iy % 2)``), so
    within a pass no two cells interact, and each candidate is tested against the trees
    already placed in neighbouring cells by earlier passes — exactly what a cell-by-cell
    rejection-sampling loop does, without the loop. Within a cell, the first-fit set
    truncated to the cell's count *is* the sequential process (a candidate's fate depends
    only on earlier candidates)."""
    fc = cfg.forest
    grid = GridSpec.for_config(cfg)
    lo, hi = fc.trees_per_cell
    target = int(rng.integers(lo, hi + 1))
    n_cand = int(min(fc.max_tries, max(4 * target, 60)))
    C = grid.n_cells
    ix = np.repeat(np.arange(grid.nx), grid.ny)
    iy = np.tile(np.arange(grid.ny), grid.nx)
    u = rng.random((C, n_cand, 3))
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
    return Forest(grid=grid, xy=xy, r=r, count=count, trees_per_cell=target)
