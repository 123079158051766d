"""A global cost-to-go map of one forest, for the privileged expert.

Why: a short-horizon expert (``forestsim.learn.expert`` without a plan) only sees two seconds
ahead. In a dense patch every forward command looks unsafe and it hovers until the
episode times out (``benchmarks/bench_expert.py``: 76 % success, every failure a
timeout, over 100 held-out forests; the planned expert 100 %), and the students
learned their hesitation and their near misses from it. With
the cost-to-go from every point of the forest to the goal line, "progress" means
"metres of safe path saved", so the expert goes *around* a wall of trunks early instead
of stalling in front of it.

The map is Dijkstra's shortest path on an 8-connected grid (``res_m`` cells) from the
goal line back over the corridor. A cell is blocked when the drone's body would be closer
than ``hard_clear_m`` to bark; moving through a cell with less than ``soft_clear_m`` of
clearance costs extra (``soft_weight`` × the missing fraction), so the cheapest path keeps
its distance from the trunks where the forest allows it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra


@dataclass(frozen=True)
class PlanConfig:
    res_m: float = 0.1
    hard_clear_m: float = 0.03  # body-to-bark clearance below which a cell is blocked
    soft_clear_m: float = 0.8  # ... below which a cell costs extra
    soft_weight: float = 3.0
    behind_m: float = 4.0  # the map starts this far behind the start point
    beyond_m: float = 4.0  # ... and ends this far past the goal line


@dataclass
class CostMap:
    x0: float
    y0: float
    res: float
    cost: np.ndarray  # (nx, ny) metres of weighted path to the goal line; inf = blocked

    def lookup(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Cost at points (nearest cell); outside the map: a wall (large)."""
        ix = np.rint((x - self.x0) / self.res).astype(np.int64)
        iy = np.rint((y - self.y0) / self.res).astype(np.int64)
        nx, ny = self.cost.shape
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        out = np.full(np.shape(x), 1e3)
        c = self.cost[np.clip(ix, 0, nx - 1), np.clip(iy, 0, ny - 1)]
        out[inside] = np.minimum(c[inside], 1e3)
        return out


def clearance_grid(xs: np.ndarray, ys: np.ndarray, tree_xy: np.ndarray, tree_r: np.ndarray,
                   body_r: float, cap: float) -> np.ndarray:
    """Body-to-bark clearance at every grid node, capped at ``cap`` (stamped per tree)."""
    clear = np.full((len(xs), len(ys)), cap)
    reach = cap + body_r
    for (tx, ty), r in zip(tree_xy, tree_r):
        i0, i1 = np.searchsorted(xs, [tx - r - reach, tx + r + reach])
        j0, j1 = np.searchsorted(ys, [ty - r - reach, ty + r + reach])
        if i1 <= i0 or j1 <= j0:
            continue
        d = np.hypot(xs[i0:i1, None] - tx, ys[None, j0:j1] - ty) - r - body_r
        np.minimum(clear[i0:i1, j0:j1], d, out=clear[i0:i1, j0:j1])
    return clear


def plan(tree_xy: np.ndarray, tree_r: np.ndarray, goal_x: float, half_width: float,
         body_r: float, cfg: PlanConfig = PlanConfig()) -> CostMap:
    res = cfg.res_m
    xs = np.arange(-cfg.behind_m, goal_x + cfg.beyond_m + res / 2, res)
    ys = np.arange(-half_width, half_width + res / 2, res)
    nx, ny = len(xs), len(ys)
    clear = clearance_grid(xs, ys, tree_xy, tree_r, body_r, cfg.soft_clear_m)
    free = clear > cfg.hard_clear_m
    penalty = 1.0 + cfg.soft_weight * (1.0 - clear / cfg.soft_clear_m)  # 1 at soft_clear
    node = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, w = [], [], []
    fr, pen = free.ravel(), penalty.ravel()
    for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
        a = node[max(0, -dx):nx - max(0, dx), max(0, -dy):ny - max(0, dy)].ravel()
        b = a + dx * ny + dy  # the neighbour (i + dx, j + dy)
        ok = fr[a] & fr[b]
        a, b = a[ok], b[ok]
        cost = res * np.hypot(dx, dy) * 0.5 * (pen[a] + pen[b])
        rows += [a, b]
        cols += [b, a]
        w += [cost, cost]
    g = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
                   shape=(nx * ny, nx * ny)).tocsr()
    # the far edge of the map, not the goal line: the cost keeps falling through the goal,
    # so a drone just short of it still has somewhere to go
    goal_nodes = node[-1].ravel()
    goal_nodes = goal_nodes[free.ravel()[goal_nodes]]
    dist = dijkstra(g, indices=goal_nodes, min_only=True)
    cost = dist.reshape(nx, ny)
    cost[~free] = np.inf
    return CostMap(float(xs[0]), float(ys[0]), res, cost)
