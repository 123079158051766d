#!/usr/bin/env python3
"""flightd daemon latency and footprint in dry-run at the real 10 Hz pace.

Measures, on the shipped sample recording through the shipped policy:

* latency from "revolution complete" (the replay hands the decoded revolution to the
  daemon) to "setpoint handed to the vehicle layer" (``set_velocity_body_flu`` called),
  p50 / p99 / max — the daemon's own share of the sensor-to-actuator delay;
* CPU share of the daemon process over the run (user + sys CPU seconds / wall seconds,
  whole process including start-up, and the run alone);
* resident memory: peak RSS of the process.

Each repetition is a fresh ``flightd --dry-run --json`` subprocess (as a user would run
it). The machine is shared (the numbers include whatever else is running); run it twice.

Usage: ``python benchmarks/bench_flightd_latency.py [--runs 2] [--speed 1]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time


def one_run(speed: float) -> dict:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "flightd.cli", "--dry-run", "--json", "-q",
                        "--speed", str(speed)], capture_output=True, text=True, timeout=300)
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode != 0:
        raise SystemExit(f"flightd failed: {r.stderr}")
    s = json.loads(r.stdout.strip().splitlines()[-1])
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    s["process_cpu_s"] = cpu
    s["process_wall_s"] = wall
    s["process_cpu_share"] = cpu / wall
    s["run_cpu_share"] = s["cpu_s"] / s["wall_s"]
    s["peak_rss_mb"] = after.ru_maxrss / 1024.0
    return s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--speed", type=float, default=1.0, help="1 = real time (10 Hz)")
    args = ap.parse_args()
    print(f"# flightd dry-run benchmark — {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, Python {platform.python_version()}, speed {args.speed}")
    print("run  revs  setpoints  lat_p50_ms  lat_p99_ms  infer_p50_ms  cpu_run  cpu_proc  "
          "rss_MB  wall_s")
    rows = []
    for i in range(args.runs):
        s = one_run(args.speed)
        rows.append(s)
        print(f"{i + 1:3d}  {s['revolutions']:4d}  {s['commands']:9d}  {s['latency_ms_p50']:10.3f}"
              f"  {s['latency_ms_p99']:10.3f}  {s['inference_ms_p50']:12.3f}  "
              f"{100 * s['run_cpu_share']:6.1f}%  {100 * s['process_cpu_share']:7.1f}%  "
              f"{s['peak_rss_mb']:6.1f}  {s['process_wall_s']:6.1f}")
    print(json.dumps({"runs": rows}, indent=None)[:2000])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
