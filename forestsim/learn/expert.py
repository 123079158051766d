"""A privileged model-predictive expert: it knows where the trees are.

Why: PPO from scratch learns this task slowly (a memoryless MLP on a 360-beam scan with
sluggish dynamics needs millions of decisions). A teacher that flies well, used for
DAgger (``forestsim.learn.imitation``), gives the student a dense, supervised signal, after
which PPO fine-tunes on the paper's reward. The expert is never exported or flown; it
only labels states.

At each decision the expert tries a fan of constant velocity commands, rolls each one
forward ``horizon_s`` with the simulator's own acceleration limit, and keeps the one that
makes the most progress along +x with a safe clearance from the trunks it knows about
(the world's near-tree list: the 16 nearest trunks, refreshed every revolution; with obstacle
shapes on, every circle within its look-ahead's reach).
"""

from __future__ import annotations

import numpy as np

from forestsim.learn.planner import CostMap, PlanConfig, plan
from forestsim.sim.world import BatchWorld


def candidate_commands(n_dirs: int = 19, speeds: tuple[float, ...] = (0.35, 0.7, 1.0),
                       max_angle_deg: float = 90.0) -> np.ndarray:
    ang = np.deg2rad(np.linspace(-max_angle_deg, max_angle_deg, n_dirs))
    cmds = [np.zeros(2)]
    for s in speeds:
        cmds += [s * np.array([np.cos(a), np.sin(a)]) for a in ang]
    return np.array(cmds)  # (C, 2), unit: fraction of max speed


CANDIDATES = candidate_commands()
# the stalled expert's extra commands, backwards (the rest of the circle): a pocket is left
# the way it was entered
BACKWARDS = candidate_commands(17, max_angle_deg=80.0)[1:] * [[-1.0, 1.0]]


class Planner:
    """Cost-to-go maps (:mod:`forestsim.learn.planner`) of the forests a batch is flying, made
    once per episode: a world gets a new map when its forest changed."""

    def __init__(self, cfg: PlanConfig | None = None) -> None:
        self.cfg = cfg or PlanConfig()
        self.maps: dict[int, CostMap] = {}
        self._keys: dict[int, tuple[float, float]] = {}

    def maps_for(self, world: BatchWorld, worlds: np.ndarray | None = None
                 ) -> dict[int, CostMap]:
        """The maps of ``worlds`` (default: every world), by world index."""
        t, dc = world.cfg.task, world.cfg.drone
        out = {}
        for i in range(world.n) if worlds is None else (int(k) for k in worlds):
            key = (float(world.tree_xy[i].sum()), float(world.tree_r[i].sum()))
            if self._keys.get(i) != key:
                xy, r = world.forest_of(i)
                self.maps[i] = plan(xy, r, t.goal_x_m, t.corridor_half_width_m,
                                    dc.drone_radius_m, self.cfg)
                self._keys[i] = key
            out[i] = self.maps[i]
        return out


def _towards(v: np.ndarray, target: np.ndarray, step: float) -> np.ndarray:
    """Move ``v`` towards ``target`` by at most ``step`` (a vector limit on the last axis)."""
    dv = target - v
    norm = np.hypot(dv[..., 0], dv[..., 1])
    return v + dv * np.minimum(1.0, step / np.maximum(norm, 1e-9))[..., None]


def obstacles_within(world: BatchWorld, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """Every circle whose centre is within ``reach`` of each world's drone, padded:
    ``(xy (n, K, 2), r (n, K))``, zero radius = padding. Why: with obstacle shapes on, the
    world's near list (the 16 nearest circles) can be one shrub's twigs or one branch's
    chain, hiding the trunk a metre behind them from a 2 s look-ahead."""
    from forestsim.sim.forest import GridSpec

    g = GridSpec.for_config(world.cfg)
    ix, iy = g.cell_of(world.pos[:, 0], world.pos[:, 1])
    picks = []
    for i in range(world.n):
        cx = np.clip(ix[i] + np.arange(-1, 2), 0, g.nx - 1)
        cy = np.clip(iy[i] + np.arange(-1, 2), 0, g.ny - 1)
        cells = np.unique((cx[:, None] * g.ny + cy[None, :]).ravel())
        xy, r = world.tree_xy[i, cells].reshape(-1, 2), world.tree_r[i, cells].ravel()
        d = np.hypot(xy[:, 0] - world.pos[i, 0], xy[:, 1] - world.pos[i, 1])
        m = (r > 0) & (d - r < reach)
        picks.append((xy[m], r[m]))
    k = max(1, max(len(r) for _, r in picks))
    out_xy = np.full((world.n, k, 2), 1.0e6)
    out_r = np.zeros((world.n, k))
    for i, (xy, r) in enumerate(picks):
        out_xy[i, :len(r)] = xy
        out_r[i, :len(r)] = r
    return out_xy, out_r


def _rollouts(world: BatchWorld, rows: np.ndarray, cands: np.ndarray, H: int, step_s: float,
              model_vehicle: bool, tx: np.ndarray, ty: np.ndarray, tr: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Worlds ``rows`` flying each command of ``cands`` for ``H`` steps: the end points
    (r, C, 2), the smallest body-to-bark clearance (r, C) and the first step in contact
    (r, C; ``H`` = none), against the circles ``tx, ty, tr`` (r, K)."""
    dc = world.cfg.drone
    C = len(cands)
    v_req = cands[None] * dc.max_speed_m_s  # (1, C, 2)
    v = np.repeat(world.vel[rows, None, :], C, axis=1)  # (r, C, 2)
    p = np.repeat(world.pos[rows, None, :], C, axis=1)
    dv_max = dc.max_acc_m_s2 * step_s
    tau = world.tau_s[rows]
    lagged = model_vehicle and bool((tau > 0).any())
    if lagged:
        vc = np.repeat(world.vcmd[rows, None, :], C, axis=1)
        with np.errstate(divide="ignore", over="ignore"):
            lag = np.where(tau > 0, 1.0 - np.exp(-step_s / np.maximum(tau, 1e-9)), 1.0)
        lag = lag[:, None, None]
    valid = tr > 0
    min_clear = np.full((len(rows), C), np.inf)
    first_hit = np.full((len(rows), C), H, dtype=np.int64)
    px4 = dc.vehicle == "px4"
    for h in range(H):
        if lagged and px4:  # the command ramps at max_acc, the vehicle lags behind it
            vc = _towards(vc, v_req, dv_max)
            v = v + lag * (vc - v)
        elif lagged:  # the paper's vehicle: a lagged request, then the acceleration limit
            vc = vc + lag * (v_req - vc)
            v = _towards(v, vc, dv_max)
        else:
            v = _towards(v, v_req, dv_max)
        p = p + v * step_s
        dx = p[..., 0:1] - tx[:, None, :]
        dy = p[..., 1:2] - ty[:, None, :]
        clear = np.hypot(dx, dy) - tr[:, None, :] - dc.drone_radius_m
        clear = np.where(valid[:, None, :], clear, np.inf).min(-1)  # (r, C)
        newly = (clear <= 0.0) & (first_hit == H)
        first_hit[newly] = h
        min_clear = np.minimum(min_clear, clear)
    return p, min_clear, first_hit


def expert_actions(world: BatchWorld, horizon_s: float = 2.5, step_s: float = 0.1,
                   margin_m: float = 0.25, planner: Planner | None = None,
                   model_vehicle: bool = False, stall_m: float = 0.0) -> np.ndarray:
    """Best command (in [−1, 1]², body = world frame) for every world in the batch.

    ``model_vehicle``: the rollouts include each world's velocity lag (``world.tau_s``)
    and vehicle model (``drone.vehicle``), so the labels fit the vehicle being flown;
    without it they assume the paper's bare acceleration limit.
    With a ``planner``, progress is measured on the forest's cost-to-go map (metres of
    safe path saved) instead of along +x. Measured: the planned expert is the better
    *pilot* (100 % vs 76 % over 100 held-out forests, ``benchmarks/bench_expert.py``;
    the myopic one stalls), but the
    worse *teacher* — its choices depend on trunks the student cannot see, so the labels
    are harder to imitate (DAgger loss 0.03 vs 0.01) and its students fly worse (85 % vs
    93.5 %, same margin, 200 forests). DAgger therefore uses the myopic expert.

    ``stall_m`` > 0 (with a ``planner``): progress along +x, except in the worlds where no
    safe command makes ``stall_m`` of it within the horizon — there the cost-to-go map
    decides, with backward commands added. Why: among branches and shrubs (the ``field``
    preset) a pocket in front of the drone stalls the myopic expert until the episode times
    out, and its students learn to hover in pockets; the map backs out of them, while
    everywhere else the labels stay the myopic expert's, which students imitate well.
    """
    dc = world.cfg.drone
    n = world.n
    H = round(horizon_s / step_s)
    if world.cfg.forest.shaped:  # every circle the look-ahead can reach, not the near list
        near_xy, tr = obstacles_within(world, horizon_s * dc.max_speed_m_s
                                       + dc.drone_radius_m + margin_m + 0.5)
        tx, ty = near_xy[..., 0], near_xy[..., 1]
    else:
        k = max(int(np.flatnonzero((world.near_r > 0).any(axis=0)).max(initial=0)) + 1, 1)
        tx, ty, tr = world.near_xy[:, :k, 0], world.near_xy[:, :k, 1], world.near_r[:, :k]
    every = np.arange(n)
    p, min_clear, first_hit = _rollouts(world, every, CANDIDATES, H, step_s, model_vehicle,
                                        tx, ty, tr)

    def score_of(rows, by_map, p, min_clear, first_hit):
        """Progress along +x, or (``by_map``) metres saved on the cost-to-go map."""
        if by_map:
            maps = planner.maps_for(world, rows)
            progress = np.stack([
                maps[i].lookup(np.array([world.pos[i, 0]]), np.array([world.pos[i, 1]]))
                - maps[i].lookup(p[k, :, 0], p[k, :, 1]) for k, i in enumerate(rows)])
        else:
            progress = p[..., 0] - world.pos[rows, 0:1]
        # only what the student can also see: no use of the lateral offset y
        score = progress - 4.0 * np.clip(margin_m - min_clear, 0.0, None)
        # a collision within the horizon: the later, the less bad — but always worse than safe
        return np.where(first_hit < H, -100.0 + first_hit, score)

    score = score_of(every, planner is not None and stall_m <= 0, p, min_clear, first_hit)
    best = CANDIDATES[np.argmax(score, axis=1)]
    if planner is not None and stall_m > 0:
        stalled = np.flatnonzero(np.where(first_hit < H, -np.inf, score).max(axis=1) < stall_m)
        if len(stalled):
            cands = np.concatenate([CANDIDATES, BACKWARDS])
            rolled = _rollouts(world, stalled, BACKWARDS, H, step_s, model_vehicle,
                               tx[stalled], ty[stalled], tr[stalled])
            both = [np.concatenate([a[stalled], b], axis=1)
                    for a, b in zip((p, min_clear, first_hit), rolled)]
            best[stalled] = cands[np.argmax(score_of(stalled, True, *both), axis=1)]
    return best
