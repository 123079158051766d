"""Evaluation on Ray against the serial evaluator, and a projection to N nodes.

Flies the same held-out forests of the shipped policy three ways in one run — the serial
evaluator (``forestsim.evaluate``) in this process, and ``forestsim.cluster.shards`` on a
local Ray with 1 and with 2 workers — and checks that all three give the same result. Then:

- Ray's overhead per shard: the wall time of shards that fly no forest (submission, the
  policy from the object store, scheduling, the result back), one worker, in sequence; and
  the rate at which the driver turns such shards over with every worker busy (its ceiling);
- the per-forest cost in a worker (the shards' own ``run_s``);
- the shard size keeping the overhead under 5 % of a shard's time, and the forests/s that
  N nodes of ``--cores`` workers would give at that shard size (linear in workers, capped
  by the driver's shard rate): a projection from the two measured costs, not a measurement.

    python benchmarks/bench_scale.py [--episodes 200] [--shard 50] [--cores 2] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
POLICY = ROOT / "policies" / "forest_v2.onnx"
OVERHEAD_LIMIT = 0.05


def _empty(blob, world, seed, first, stop, batch):
    """A shard that flies nothing: what is left of its time is Ray's."""
    return []


def serial(world, episodes: int, seed: int) -> tuple[dict, float]:
    from forestsim.evaluate import evaluate
    from forestsim.runs import load_policy

    act = load_policy(POLICY)
    evaluate(act, world, episodes=2, seed=seed + 1)  # compiled and loaded before the clock
    t0 = time.perf_counter()
    res = evaluate(act, world, episodes=episodes, seed=seed)
    return res, time.perf_counter() - t0


def on_ray(world, episodes: int, seed: int, shard: int, workers: int) -> dict:
    import ray

    from forestsim.cluster import connect
    from forestsim.cluster.shards import evaluate_sharded

    connect(None, num_cpus=workers)
    try:
        # every worker imports, loads the policy and the compiled simulator once
        evaluate_sharded(POLICY, world, episodes=2 * workers, seed=seed + 1, shard=2,
                         progress=False)
        timings: list[dict] = []
        t0 = time.perf_counter()
        res = evaluate_sharded(POLICY, world, episodes=episodes, seed=seed, shard=shard,
                               progress=False, timings=timings)
        wall = time.perf_counter() - t0
        out = {"result": res, "wall_s": wall, "forests_per_s": episodes / wall,
               "per_forest_s": statistics.median(t["run_s"] / (t["stop"] - t["first"])
                                                 for t in timings)}
        if workers == 1:
            n = 40  # empty shards one after another: each one's full round trip
            t0 = time.perf_counter()
            for _ in range(n):
                evaluate_sharded(POLICY, world, episodes=1, seed=seed, shard=1,
                                 progress=False, task=_empty)
            out["overhead_per_shard_s"] = (time.perf_counter() - t0) / n
        else:
            n = 200  # empty shards all at once: how fast the driver turns shards over
            t0 = time.perf_counter()
            evaluate_sharded(POLICY, world, episodes=n, seed=seed, shard=1, progress=False,
                             task=_empty)
            out["driver_shards_per_s"] = n / (time.perf_counter() - t0)
        return out
    finally:
        ray.shutdown()


def projection(per_forest_s: float, overhead_s: float, shards_per_s: float, cores: int,
               nodes: list[int]) -> dict:
    """The shard size with overhead under 5 %, and forests/s on N nodes at that size."""
    # overhead / (shard·c + overhead) < 5 %  ⇔  shard > 19 · overhead / c
    size = int(overhead_s * (1 - OVERHEAD_LIMIT) / OVERHEAD_LIMIT / per_forest_s) + 1
    per_worker = size / (size * per_forest_s + overhead_s)
    return {"shard_for_5pct": size,
            "overhead_at_that_shard": overhead_s / (size * per_forest_s + overhead_s),
            "forests_per_s": {n: min(n * cores * per_worker, shards_per_s * size)
                              for n in nodes}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--shard", type=int, default=None,
                    help="forests per shard (default: forestsim.cluster.shards.SHARD_EPISODES)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cores", type=int, default=2, help="workers per node in the projection")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    from forestsim.cluster.shards import SHARD_EPISODES
    from forestsim.runs import world_for

    a.shard = a.shard or SHARD_EPISODES
    world = world_for(str(POLICY))
    load_before = os.getloadavg()[0]
    ref, serial_s = serial(world, a.episodes, a.seed)
    one = on_ray(world, a.episodes, a.seed, a.shard, workers=1)
    two = on_ray(world, a.episodes, a.seed, a.shard, workers=2)
    same = json.dumps(one["result"]) == json.dumps(ref) == json.dumps(two["result"])
    per_forest = one["per_forest_s"]  # one worker alone: no competition for the cores
    proj = projection(per_forest, one["overhead_per_shard_s"], two["driver_shards_per_s"],
                      a.cores, [1, 2, 4, 8, 16, 64])
    report = {
        "episodes": a.episodes, "shard": a.shard, "same_result": same,
        "serial_forests_per_s": a.episodes / serial_s, "serial_per_forest_s": serial_s / a.episodes,
        "ray1_forests_per_s": one["forests_per_s"], "ray2_forests_per_s": two["forests_per_s"],
        "per_forest_s_in_worker": per_forest,
        "overhead_per_shard_s": one["overhead_per_shard_s"],
        "overhead_at_this_shard": one["overhead_per_shard_s"]
        / (a.shard * per_forest + one["overhead_per_shard_s"]),
        "driver_shards_per_s": two["driver_shards_per_s"], **proj,
        "load_average_1min": [load_before, os.getloadavg()[0]],
    }
    if a.json:
        print(json.dumps(report))
        return 0 if same else 1
    print(f"{a.episodes} forests, shards of {a.shard}; same result all three ways: {same}; "
          f"load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after "
          f"({os.cpu_count()} cores)")
    print(f"  serial evaluator     {report['serial_forests_per_s']:7.1f} forests/s")
    print(f"  Ray, 1 worker        {report['ray1_forests_per_s']:7.1f} forests/s")
    print(f"  Ray, 2 workers       {report['ray2_forests_per_s']:7.1f} forests/s")
    print(f"  per forest: {1e3 * per_forest:.1f} ms in one worker (shards of {a.shard}), "
          f"{1e3 * serial_s / a.episodes:.1f} ms serial (batches of 50); Ray overhead per shard "
          f"{1e3 * report['overhead_per_shard_s']:.1f} ms "
          f"({100 * report['overhead_at_this_shard']:.1f} % at {a.shard} forests); "
          f"the driver turns over {report['driver_shards_per_s']:.0f} shards/s")
    print(f"projection: shards of {proj['shard_for_5pct']} forests keep the overhead under "
          f"5 % ({100 * proj['overhead_at_that_shard']:.1f} %) at the per-forest cost above (a "
          f"smaller shard flies a smaller batch, which costs more per forest); with {a.cores} "
          "workers a node:")
    for n, f in proj["forests_per_s"].items():
        print(f"  {n:3d} nodes  {f:9.0f} forests/s")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
