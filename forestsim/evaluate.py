"""``forestsim evaluate POLICY``: deterministic flights over held-out forests.

A policy is an ONNX file (the file the drone flies, run through the daemon's
:class:`flightd.policy.Policy`, contract checked) or an SB3 checkpoint (``.zip``); see
:func:`forestsim.runs.load_policy`; ``--baseline`` writes a reference pilot of
:mod:`forestsim.baselines` to such a file first. Forest ``k`` of an evaluation
with seed ``S`` is drawn from ``SeedSequence([EVAL_DOMAIN, S, k])`` — a domain no
training forest uses — so the same seed gives the same forests, and for an ONNX policy
the same result whatever the batch size (an SB3 ``.zip``'s torch arithmetic rounds
differently per batch size, in the last digits).

Every flight runs to 48 m (or its end); "success" is the paper's criterion, reaching
``goal_x_m`` (30 m) without a collision, and ``success_rate_48m`` is the same flight
judged at 48 m (the original code's criterion).
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np

from forestsim.learn.env import EVAL_DOMAIN
from forestsim.runs import ActFn
from forestsim.sim.config import WorldConfig
from forestsim.sim.forest import KIND_NAMES
from forestsim.sim.world import COLLISION, OUT_OF_BOUNDS, RUNNING, SUCCESS, TIMEOUT, BatchWorld


def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for k successes in n trials."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


class EvaluationInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`evaluate`; ``result`` summarises the episodes finished so far."""

    def __init__(self, result: dict) -> None:
        super().__init__()
        self.result = result


def evaluate(
    act: ActFn,
    cfg: WorldConfig,
    episodes: int = 100,
    seed: int = 0,
    batch: int = 50,
    per_episode: bool = False,
) -> dict:
    """Fly ``episodes`` held-out forests of ``seed``; counts and rates at the goal (and 48 m).
    ``per_episode``: also ``"outcomes"``, each episode's verdict at the goal, in order."""
    results: list[dict] = []  # filled as flights end, so an interrupt keeps them
    try:
        _fly(act, cfg, episodes, seed, batch, results)
    except KeyboardInterrupt:
        raise EvaluationInterrupted(summarise(results, per_episode)) from None
    return summarise(results, per_episode)


def fly_episodes(act: ActFn, cfg: WorldConfig, seed: int, first: int, stop: int,
                 batch: int = 50) -> list[dict]:
    """The per-flight records of forests ``first … stop - 1`` of ``seed``: a shard of an
    evaluation, whose :func:`summarise` with the other shards' equals the whole evaluation."""
    results: list[dict] = []
    if stop > first:
        _fly(act, cfg, stop, seed, batch, results, first)
    return results


def _fly(act: ActFn, cfg: WorldConfig, episodes: int, seed: int, batch: int,
         results: list[dict], first: int = 0) -> None:
    """Fly episodes ``first … episodes - 1`` in a batch of ``batch`` worlds; each ended
    flight is appended."""
    goal = cfg.task.goal_x_m
    run_cfg = replace(cfg, task=replace(cfg.task, goal_x_m=max(48.0, goal)))
    n_batch = min(batch, episodes - first)
    world = BatchWorld(run_cfg, n_batch)
    world.milestone_x_m = goal
    next_ep = first
    slot_ep = np.full(n_batch, -1)
    for i in range(n_batch):
        world.reset_env(i, np.random.SeedSequence([EVAL_DOMAIN, seed, next_ep]))
        slot_ep[i] = next_ep
        next_ep += 1
    while (slot_ep >= 0).any():
        actions = np.zeros((n_batch, 2))
        live = slot_ep >= 0
        actions[live] = act(world.observation()[live])
        world.step(actions)
        for i in np.nonzero(live & (world.outcome != RUNNING))[0]:
            o = int(world.outcome[i])
            results.append({
                "episode": int(slot_ep[i]), "outcome48": o,
                "crossed30": bool(world.crossed_30[i]),
                "t30": float(world.t30_s[i]), "path30": float(world.path30_m[i]),
                "x": float(world.pos[i, 0]), "min_clearance": float(world.min_clearance[i]),
                **(_contact(world, i) if o == COLLISION else {}),
            })
            if next_ep < episodes:
                world.reset_env(i, np.random.SeedSequence([EVAL_DOMAIN, seed, next_ep]))
                slot_ep[i] = next_ep
                next_ep += 1
            else:
                slot_ep[i] = -1
                world.outcome[i] = SUCCESS  # parked: never stepped again


def _contact(world: BatchWorld, i: int) -> dict:
    """What world ``i`` collided with (the kind of the circle nearest its body) and how fast."""
    xy, r = world.forest_of(i)
    bark = np.hypot(xy[:, 0] - world.pos[i, 0], xy[:, 1] - world.pos[i, 1]) - r
    return {"hit": KIND_NAMES[int(world.kinds_of(i)[np.argmin(bark)])] if len(r) else None,
            "contact_speed": float(np.hypot(world.vel[i, 0], world.vel[i, 1]))}


def summarise(results: list[dict], per_episode: bool = False) -> dict:
    """Counts and rates at the goal (and 48 m) of finished episodes, in episode order."""
    results = sorted(results, key=lambda r: r["episode"])
    n = len(results)
    outcomes: list[int] = []
    # the 30 m verdict of each flight
    names = {SUCCESS: "success", COLLISION: "collision", OUT_OF_BOUNDS: "out_of_bounds",
             TIMEOUT: "timeout"}
    counts = {"success": 0, "collision": 0, "out_of_bounds": 0, "timeout": 0}
    for r in results:
        if r["crossed30"]:
            counts["success"] += 1
        else:
            counts[names[r["outcome48"]]] += 1
        outcomes.append(r["outcome48"])
    succ = counts["success"]
    succ48 = sum(o == SUCCESS for o in outcomes)
    ok = [r for r in results if r["crossed30"]]
    # the collisions that decided a verdict at the goal: by what was hit, and contact speed
    hits = [r for r in results if not r["crossed30"] and r["outcome48"] == COLLISION]
    by_kind = {k: sum(r.get("hit") == k for r in hits) for k in KIND_NAMES}
    extra = {"outcomes": ["success" if r["crossed30"] else names[r["outcome48"]]
                          for r in results]} if per_episode else {}
    return {
        **extra,
        "episodes": n,
        **counts,
        "success_rate": succ / n if n else 0.0,
        "ci95": list(wilson(succ, n)),
        "success_rate_48m": succ48 / n if n else 0.0,
        "mean_time_s": float(np.mean([r["t30"] for r in ok])) if ok else None,
        "mean_path_m": float(np.mean([r["path30"] for r in ok])) if ok else None,
        "min_clearance_m_median": float(np.median([r["min_clearance"] for r in results]))
        if results else None,
        "collision_by_kind": by_kind,
        "contact_speed_m_s_median": float(np.median([r["contact_speed"] for r in hits
                                                     if "contact_speed" in r]))
        if any("contact_speed" in r for r in hits) else None,
    }


def format_table(res: dict) -> str:
    lo, hi = res["ci95"]
    return (
        f"episodes {res['episodes']}: success {res['success']} ({100 * res['success_rate']:.1f} %,"
        f" 95 % CI {100 * lo:.1f}–{100 * hi:.1f}), collision {res['collision']}, "
        f"out of bounds {res['out_of_bounds']}, timeout {res['timeout']}; "
        f"48 m: {100 * res['success_rate_48m']:.1f} %; mean time {res['mean_time_s']} s, "
        f"mean path {res['mean_path_m']} m"
    )


def to_json(res: dict) -> str:
    return json.dumps(res)
