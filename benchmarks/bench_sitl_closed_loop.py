"""Closed-loop success rate through the full stack vs pure simulation, on the same forests.

For each held-out forest ``k`` of ``--seed`` (``SeedSequence([EVAL_DOMAIN, seed, k])``):

* **SITL** — ``forestsim.sitl``: the real ``flightd`` process flying the ONNX policy
  through the virtual RPLIDAR (pty, real byte protocol and decoder) and the virtual PX4
  (MAVLink/UDP, real mavsdk, 0.3 s velocity lag), in real time;
* **sim** — ``forestsim.evaluate.evaluate`` of the same ONNX file on the same forests with
  the same goal (the world config from the ONNX metadata, as ``forestsim evaluate`` uses).

The gap is what the real stack adds: decoding, timing jitter, latency, vehicle lag.
Also reported: scan-to-setpoint latency seen at the vehicle (p50/p99, see
``forestsim.sitl.demo.Flight.setpoint_latencies_ms`` for the method) and the daemon's own
revolution → MAVSDK latency from its ``--json`` summary.

::

    python benchmarks/bench_sitl_closed_loop.py                 # 50 forests, 30 m (≈ 40 min)
    python benchmarks/bench_sitl_closed_loop.py --n 3 --goal 15 # a quick look
    python benchmarks/bench_sitl_closed_loop.py --policy trained.onnx --json out.json

Real time: each SITL flight takes as long as the flight (≈ goal / speed + 10 s start-up).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from forestsim.evaluate import evaluate, wilson
    from forestsim.runs import load_policy, world_for
    from forestsim.sitl.demo import fly
    from forestsim.sitl.pilot import PilotPlan
    from forestsim.sitl.world import SitlOptions

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=50, help="number of forests (default 50)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--goal", type=float, default=30.0, help="success distance, m (paper: 30)")
    ap.add_argument("--policy", help="ONNX policy (default: flightd's shipped one)")
    ap.add_argument("--engagement", choices=["pilot", "auto"], default="auto")
    ap.add_argument("--personality", choices=["A2M8", "A2M12"], default="A2M8")
    ap.add_argument("--max-time", type=float, default=90.0, help="per flight, s (sim: 90)")
    ap.add_argument("--json", type=Path, help="write all results to this file")
    a = ap.parse_args(argv)
    if a.n < 1 or a.goal <= 0:
        print("bench: --n must be >= 1 and --goal > 0", file=sys.stderr)
        return 2
    if a.policy is None:
        from flightd.config import SHIPPED_POLICY

        a.policy = str(SHIPPED_POLICY)
    if not Path(a.policy).exists():
        print(f"bench: policy file not found: {a.policy}", file=sys.stderr)
        return 2
    world = world_for(a.policy, [], False)
    world = replace(world, task=replace(world.task, goal_x_m=a.goal, max_time_s=a.max_time))

    t0 = time.perf_counter()
    sim = evaluate(load_policy(a.policy), world, episodes=a.n, seed=a.seed, batch=min(a.n, 50))
    sim_s = time.perf_counter() - t0
    print(f"sim: {sim['success']}/{sim['episodes']} success ({100 * sim['success_rate']:.1f} %)"
          f" in {sim_s:.1f} s", flush=True)

    flights: list[dict] = []
    lat: list[float] = []
    daemon_p50: list[float] = []
    daemon_p99: list[float] = []
    config = {"policy": {"path": str(Path(a.policy).resolve())}}
    for k in range(a.n):
        opts = SitlOptions(seed=a.seed, episode=k, goal_m=a.goal, world=world,
                           personality=a.personality, max_time_s=a.max_time)
        t1 = time.perf_counter()
        try:
            rep = fly(opts, PilotPlan(engagement=a.engagement), config=config,
                      timeout_s=a.max_time + 60.0)
        except (RuntimeError, TimeoutError) as e:
            flights.append({"episode": k, "outcome": "error", "error": str(e)[:500]})
            print(f"  forest {k}: error: {str(e).splitlines()[0]}", flush=True)
            continue
        r = {"episode": k, **rep.result, "reason": rep.reason, "wall_s": time.perf_counter() - t1}
        flights.append(r)
        lat += rep.latency_ms
        s = rep.daemon_summary or {}
        if s.get("latency_ms_p50") is not None:
            daemon_p50.append(float(s["latency_ms_p50"]))
            daemon_p99.append(float(s["latency_ms_p99"]))
        print(f"  forest {k}: {r['outcome']:<13} x {r['distance_m']:5.1f} m  "
              f"{r['time_s']:5.1f} s  clearance {r['min_clearance_m']}  ({rep.reason})",
              flush=True)
    n_ok = sum(f["outcome"] == "success" for f in flights)
    counts = {o: sum(f["outcome"] == o for f in flights) for o in
              ("success", "collision", "out_of_bounds", "timeout", "aborted", "error")}
    sitl_rate = n_ok / a.n
    lo, hi = wilson(n_ok, a.n)

    def pct(x: list[float], q: float) -> float | None:
        return float(np.percentile(x, q)) if x else None

    out = {
        "policy": a.policy, "seed": a.seed, "n": a.n, "goal_m": a.goal,
        "sim": {k: sim[k] for k in ("success", "collision", "out_of_bounds", "timeout",
                                    "success_rate", "ci95")},
        "sitl": {**counts, "success_rate": sitl_rate, "ci95": [lo, hi]},
        "gap_points": 100.0 * (sitl_rate - sim["success_rate"]),
        "latency_at_vehicle_ms": {"p50": pct(lat, 50), "p99": pct(lat, 99), "samples": len(lat)},
        "daemon_latency_ms": {"p50_median": pct(daemon_p50, 50),
                              "p99_max": max(daemon_p99) if daemon_p99 else None},
        "flights": flights,
    }
    print()
    print(f"{'':14}{'success':>10}{'collision':>11}{'oob':>6}{'timeout':>9}{'aborted':>9}")
    print(f"{'simulation':14}{sim['success']:>10}{sim['collision']:>11}"
          f"{sim['out_of_bounds']:>6}{sim['timeout']:>9}{'-':>9}")
    print(f"{'full stack':14}{counts['success']:>10}{counts['collision']:>11}"
          f"{counts['out_of_bounds']:>6}{counts['timeout']:>9}{counts['aborted']:>9}")
    print(f"success rate: sim {100 * sim['success_rate']:.1f} %, SITL {100 * sitl_rate:.1f} % "
          f"(95 % CI {100 * lo:.1f}–{100 * hi:.1f}); gap {out['gap_points']:+.1f} points")
    la = out["latency_at_vehicle_ms"]
    if la["p50"] is not None:
        print(f"scan → setpoint at the vehicle: p50 {la['p50']:.1f} ms, p99 {la['p99']:.1f} ms "
              f"({la['samples']} decisions)")
    dl = out["daemon_latency_ms"]
    if dl["p50_median"] is not None:
        print(f"daemon revolution → MAVSDK: p50 {dl['p50_median']:.2f} ms (median over flights),"
              f" p99 {dl['p99_max']:.2f} ms (worst flight)")
    if a.json:
        a.json.write_text(json.dumps(out, indent=1, default=lambda v: None if (
            isinstance(v, float) and not math.isfinite(v)) else str(v)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
