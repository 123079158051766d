"""Stop distances of PX4's collision prevention fed by ``flightd --bridge``, on PX4 SITL (SIH).

A pilot in Position mode holds full stick towards a row of trunks 9 m ahead
(:mod:`forestsim.sitl.collision`); each row of the table is one real-time flight (≈ 30 s).
Needs ``$PX4_SITL_DIR`` (or ``--px4-dir``); run it on a quiet machine (SIH runs on the wall
clock)::

    python benchmarks/bench_px4_collision.py                 # the default table
    python benchmarks/bench_px4_collision.py --speeds 3 5 8  # full-stick speeds (MPC_VEL_MANUAL)
    python benchmarks/bench_px4_collision.py --json out.jsonl

Columns: the full-stick speed PX4 was set to, the largest true speed reached, the outcome,
the smallest range from the vehicle's centre to the bark (``CP_DIST`` is 1.5 m; the drone's
disc is 0.2 m) and where the drone ended.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from forestsim.sitl.collision import Approach, approach
from forestsim.sitl.real_px4 import Px4SitlError, find_px4


def _rows(speeds: list[float]) -> list[tuple[str, Approach]]:
    rows = [(f"feed, straight, full stick {v:g} m/s", Approach(vel_manual_m_s=v))
            for v in speeds]
    rows += [
        ("feed, 45° to the row", Approach(bearing_deg=45.0)),
        ("feed, LiDAR unplugged at 5 m", Approach(unplug_at_range_m=5.0, max_s=16.0)),
        ("no feed, CP_DIST 1.5 (no data)", Approach(feed=False)),
        ("no feed, collision prevention off", Approach(feed=False, cp_dist_m=-1.0)),
    ]
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speeds", type=float, nargs="+", default=[3.0, 5.0, 8.0],
                    help="full-stick speeds, MPC_VEL_MANUAL (PX4's minimum is 3)")
    ap.add_argument("--px4-dir", help="PX4 SITL build (default: $PX4_SITL_DIR)")
    ap.add_argument("--json", type=Path, help="append each flight's result to this JSONL file")
    args = ap.parse_args(argv)
    try:
        find_px4(args.px4_dir)
    except Px4SitlError as e:
        print(f"bench_px4_collision: {e}", file=sys.stderr)
        return 2
    print(f"{'case':<38} {'v_max m/s':>9} {'outcome':>9} {'min range m':>11} {'end N,E m':>12}")
    for name, a in _rows(args.speeds):
        with tempfile.TemporaryDirectory(prefix="bench-cp-") as wd:
            r = approach(a, wd, px4_dir=args.px4_dir)
        r["case"] = name
        if args.json:
            with args.json.open("a") as f:
                f.write(json.dumps(r) + "\n")
        extra = ""
        if "modes_after_unplug" in r:
            extra = "  modes after unplug: " + ", ".join(
                f"{m} at {t:g} s" for t, m in r["modes_after_unplug"])
        print(f"{name:<38} {r['approach_speed_m_s']:>9.2f} {r['outcome']:>9} "
              f"{r['min_range_m']:>11.2f} {r['north_m']:>5.1f},{r['east_m']:>5.1f}{extra}",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
