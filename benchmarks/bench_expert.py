"""How well the privileged DAgger expert flies: myopic, stalled, planned (forestsim.learn.expert).

Flies ``expert_actions`` itself (it knows the trees) through N held-out forests of the
training world (``configs/ppo.yaml`` with the velocity input, shield off: the expert's own
flying) and prints success at 30 m and the outcome counts, for the myopic expert (progress
along +x, what DAgger uses by default), the stalled one (the myopic one, but the forest's
cost-to-go map decides, backward commands included, where no safe command makes ``--stall``
metres of progress) and the planned one (progress on the cost-to-go map everywhere,
``forestsim.learn.planner``). No peers: the original simulator has no expert.

    python benchmarks/bench_expert.py [--n 100] [--margin 0.5] [--horizon 2.0] [--preset field]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def fly(n: int, margin: float, horizon: float, planned: bool, seed: int,
        preset: str | None = None, stall_m: float = 0.0) -> dict:
    from forestsim.learn.env import EVAL_DOMAIN
    from forestsim.learn.expert import Planner, expert_actions
    from forestsim.learn.train import DEFAULT_CONFIG, TrainConfig
    from forestsim.sim.world import OUTCOMES, RUNNING, BatchWorld

    tc = TrainConfig.load(DEFAULT_CONFIG, ["world.shield=null"])
    if preset is not None:
        tc = tc.with_preset(preset)
    cfg = tc.world_config()
    w = BatchWorld(cfg, n)
    for i in range(n):
        w.reset_env(i, np.random.SeedSequence([EVAL_DOMAIN, seed, i]))
    planner = Planner() if planned else None
    t0 = time.perf_counter()
    while (w.outcome == RUNNING).any():
        w.step(expert_actions(w, horizon_s=horizon, margin_m=margin, planner=planner,
                              model_vehicle=True, stall_m=stall_m))
    counts = {OUTCOMES[k]: int(v) for k, v in enumerate(np.bincount(w.outcome, minlength=5))}
    return {"success30": float(w.crossed_30.mean()), **counts,
            "median_clearance_m": float(np.median(w.min_clearance)),
            "wall_s": time.perf_counter() - t0}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--margin", type=float, default=0.5)
    ap.add_argument("--horizon", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--preset", default=None, help="world preset, e.g. field")
    ap.add_argument("--myopic-only", action="store_true",
                    help="only the myopic expert (skip the stalled and planned)")
    ap.add_argument("--stall", type=float, default=0.3,
                    help="the stalled expert's threshold (m of progress over the horizon)")
    a = ap.parse_args()
    print(f"expert over {a.n} held-out forests (seed {a.seed}), margin {a.margin} m, "
          f"horizon {a.horizon} s, preset {a.preset or 'paper'}")
    rows = (("myopic", False, 0.0), ("stalled", True, a.stall), ("planned", True, 0.0))
    for name, planned, stall in rows[:1 if a.myopic_only else 3]:
        r = fly(a.n, a.margin, a.horizon, planned, a.seed, a.preset, stall)
        print(f"  {name:8s} success@30 m {100 * r['success30']:5.1f} %  collision "
              f"{r['collision']:3d}  timeout {r['timeout']:3d}  median clearance "
              f"{r['median_clearance_m']:.3f} m  ({r['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
