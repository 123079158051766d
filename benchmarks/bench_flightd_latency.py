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

``--recorder`` measures the onboard flight recorder's cost: the runs alternate without and
with ``--record DIR`` (the same replay, the same process), and the table ends with the
medians of each and their ratio, and the flight log's bytes per minute of flight.

Usage: ``python benchmarks/bench_flightd_latency.py [--runs 2] [--speed 1] [--recorder]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def one_run(speed: float, record: Path | None = None) -> dict:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    extra = ["--record", str(record)] if record is not None else []
    r = subprocess.run([sys.executable, "-m", "flightd.cli", "--dry-run", "--json", "-q",
                        "--speed", str(speed), *extra], capture_output=True, text=True,
                       timeout=300)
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
    if record is not None:
        s.update(flight_log_size(s["flight_logs"]))
    return s


def flight_log_size(paths: list[str]) -> dict:
    """Bytes of the flight log(s) and bytes per minute of the time they cover."""
    from flightd.flightlog import read_flight

    size = sum(Path(p).stat().st_size for p in paths)
    span_s = 0.0
    for p in paths:
        times = [m.log_time_ns for m in read_flight(p).messages]
        span_s += (max(times) - min(times)) * 1e-9 if times else 0.0
    return {"log_bytes": size, "log_span_s": span_s,
            "log_bytes_per_min": size / span_s * 60.0 if span_s > 0 else float("nan")}


def recorder_table(rows: list[dict]) -> None:
    """Medians without and with recording, and their ratio."""
    import statistics

    off = [r for r in rows if "log_bytes" not in r]
    on = [r for r in rows if "log_bytes" in r]
    print("\n# recorder cost (medians over the runs of each)")
    print("metric                        no recording   recording   ratio")
    for key, label, k in (("run_cpu_share", "CPU (share of one core)", 100.0),
                          ("latency_ms_p50", "revolution → setpoint p50 ms", 1.0),
                          ("latency_ms_p99", "revolution → setpoint p99 ms", 1.0),
                          ("peak_rss_mb", "peak RSS MB", 1.0)):
        a = statistics.median(r[key] for r in off) * k
        b = statistics.median(r[key] for r in on) * k
        print(f"{label:<29} {a:12.2f}  {b:10.2f}  {b / a if a else float('nan'):6.2f}")
    bpm = statistics.median(r["log_bytes_per_min"] for r in on)
    print(f"flight log: {bpm / 1e6:.2f} MB per minute of flight "
          f"({statistics.median(r['log_bytes'] for r in on) / 1e3:.0f} kB for "
          f"{statistics.median(r['log_span_s'] for r in on):.1f} s)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--speed", type=float, default=1.0, help="1 = real time (10 Hz)")
    ap.add_argument("--recorder", action="store_true",
                    help="alternate runs without and with the flight recorder")
    args = ap.parse_args()
    print(f"# flightd dry-run benchmark — {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, Python {platform.python_version()}, speed {args.speed}")
    print("run  revs  setpoints  lat_p50_ms  lat_p99_ms  infer_p50_ms  cpu_run  cpu_proc  "
          "rss_MB  wall_s")
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="bench-flightd-"))
    plan = [None, *([tmp] if args.recorder else [])] * args.runs
    for i, record in enumerate(plan):
        s = one_run(args.speed, record and record / f"run{i}")
        rows.append(s)
        print(f"{i + 1:3d}  {s['revolutions']:4d}  {s['commands']:9d}  {s['latency_ms_p50']:10.3f}"
              f"  {s['latency_ms_p99']:10.3f}  {s['inference_ms_p50']:12.3f}  "
              f"{100 * s['run_cpu_share']:6.1f}%  {100 * s['process_cpu_share']:7.1f}%  "
              f"{s['peak_rss_mb']:6.1f}  {s['process_wall_s']:6.1f}")
    if args.recorder:
        recorder_table(rows)
    shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps({"runs": rows}, indent=None)[:2000])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
