"""Forest generation (paper §3.1): a grid of 16 m cells, 30–60 trees per cell.

Trees are placed by rejection sampling: each cell draws up to ``max_tries``
candidates (uniform position, uniform radius); a candidate is kept when its bark is at
least ``tree_min_gap_m`` from every tree kept before it — in its own cell *and* the
neighbouring cells — and outside the clear zone around the start, until the cell has
its count. Keeping "the first candidate that fits, in draw order" is the
lexicographically-first maximal independent set of the candidates' conflict graph; we
compute it with vectorised rounds (a candidate wins when no undecided conflicting
candidate precedes it) instead of a Python loop, which makes a whole world take a few
milliseconds instead of the original's 130 ms.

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


def generate_forest(cfg: WorldConfig, rng: np.random.Generator) -> Forest:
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
    pts = np.stack([cx.ravel(), cy.ravel()], axis=1)  # priority = cell-major draw order
    rad = cr.ravel()
    cell_id = np.repeat(np.arange(C), n_cand)

    alive = np.hypot(pts[:, 0], pts[:, 1]) - rad >= fc.clear_zone_m
    # conflict graph among candidates (bark gap < min gap)
    tree = cKDTree(pts)
    pairs = tree.query_pairs(2 * fc.tree_radius_m[1] + fc.tree_min_gap_m, output_type="ndarray")
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        d = np.hypot(*(pts[i] - pts[j]).T)
        bad = d < rad[i] + rad[j] + fc.tree_min_gap_m
        i, j = i[bad], j[bad]
        keep = alive[i] & alive[j]
        i, j = i[keep], j[keep]
        lo_ix, hi_ix = np.minimum(i, j), np.maximum(i, j)
    else:
        lo_ix = hi_ix = np.zeros(0, dtype=np.int64)

    state = np.where(alive, 0, -1)  # 0 undecided, 1 kept, -1 rejected
    while True:
        und = state == 0
        if not und.any():
            break
        # a candidate is blocked if an undecided/kept lower-priority-index conflict exists
        live = (state[lo_ix] >= 0) & und[hi_ix]
        blocked = np.zeros(len(state), dtype=bool)
        blocked[hi_ix[live & (state[lo_ix] == 0)]] = True
        winners = und & ~blocked
        state[winners] = 1
        # neighbours of winners are rejected
        w_lo = winners[lo_ix] & (state[hi_ix] == 0)
        state[hi_ix[w_lo]] = -1
        w_hi = winners[hi_ix] & (state[lo_ix] == 0)
        state[lo_ix[w_hi]] = -1

    kept = state == 1
    # first `target` kept candidates per cell (draw order)
    rank = np.cumsum(kept.reshape(C, n_cand), axis=1) * kept.reshape(C, n_cand)
    sel = (rank >= 1) & (rank <= target)
    count = sel.sum(axis=1)
    T = hi
    xy = np.full((C, T, 2), PAD_XY)
    r = np.zeros((C, T))
    cells, slots = np.nonzero(sel)
    col = rank[cells, slots] - 1
    xy[cells, col, 0] = cx[cells, slots]
    xy[cells, col, 1] = cy[cells, slots]
    r[cells, col] = cr[cells, slots]
    del cell_id
    return Forest(grid=grid, xy=xy, r=r, count=count, trees_per_cell=target)
