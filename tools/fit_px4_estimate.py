"""Fit the simulator's estimate model to PX4's measured velocity-estimate error.

    python benchmarks/bench_px4_closed_loop.py --vehicle real --n 30 --out runs/px4bench
    python tools/fit_px4_estimate.py runs/px4bench/real.jsonl

Each flight of the benchmark records PX4's estimate against SIH's ground truth while in
OFFBOARD (:meth:`forestsim.sitl.real_px4.RealPX4.estimate_errors`: per axis of the command
frame, mean, std and correlation time, and the mean heading error). This pools them
(:func:`forestsim.sitl.estimate_fit.fit_estimate`) and prints the ``estimate`` section of a
world, beside the simulator's ``px4_matched`` preset, and the ``--world`` overrides that fly it:
``forestsim evaluate POLICY --world estimate.preset=px4_matched --world …``. Another airframe
or estimator: fly the benchmark against it and fit again.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, fields
from pathlib import Path


def load_flights(paths: list[Path]) -> list[dict]:
    """The per-flight estimate statistics of benchmark result files (lines of JSON)."""
    out = []
    for p in paths:
        for n, line in enumerate(p.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{p}:{n}: not a JSON line ({e.msg})") from None
            est = rec.get("estimate_error") if isinstance(rec, dict) else None
            if isinstance(est, dict) and "forward_std_m_s" in est:
                out.append(est)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results", nargs="+", type=Path, help="bench_px4_closed_loop OUT/*.jsonl")
    ap.add_argument("--json", action="store_true", help="print the fitted section as JSON")
    a = ap.parse_args(argv)
    from forestsim.sim.config import px4_estimate
    from forestsim.sitl.estimate_fit import fit_estimate

    for p in a.results:
        if not p.is_file():
            print(f"fit_px4_estimate: no such file: {p}", file=sys.stderr)
            return 2
    try:
        flights = load_flights(a.results)
        fit = fit_estimate(flights)
    except ValueError as e:
        print(f"fit_px4_estimate: {e}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(asdict(fit)))
        return 0
    preset = px4_estimate(matched=True)
    print(f"{len(flights)} flights\n\n{'estimate.':34}{'fitted':>10}{'px4_matched':>13}")
    for f in fields(fit):
        print(f"{f.name:34}{getattr(fit, f.name)!s:>10}{getattr(preset, f.name)!s:>13}")
    items = " ".join(f"--world estimate.{f.name}={str(getattr(fit, f.name)).lower()}"
                     for f in fields(fit) if getattr(fit, f.name) != getattr(preset, f.name))
    print(f"\nfly it: --world estimate.preset=px4_matched {items}".rstrip())
    return 0


if __name__ == "__main__":
    sys.exit(main())
