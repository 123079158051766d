"""Closed-loop success through PX4's own flight stack, beside pure simulation and the virtual
PX4, on the same held-out forests.

For each forest ``k`` of ``--seed`` (the forests ``forestsim evaluate --seed`` flies):

* **real** — the real ``flightd`` process, the virtual RPLIDAR cast at PX4's *ground truth*,
  and PX4 SITL (SIH quadrotor, ``$PX4_SITL_DIR``) with EKF2's inertial noise matched to SIH's
  sensors (``EKF2_ACC_NOISE`` 1.0, ``EKF2_GYR_NOISE`` 0.1); collisions and the goal judged on
  ground truth; auto engagement;
* **stock** — the same with PX4's stock EKF2 settings (a stress row: a poor estimate);
* **virtual** — the same daemon and LiDAR against the virtual PX4 (``forestsim.sitl.px4``);
* **fitted** — the virtual PX4 fitted to PX4 SITL: SIH's velocity response
  (``PX4_SIH_RESPONSE``, ``tools/fit_px4_response.py``) and PX4's estimate errors flown
  (``px4_matched``, ``tools/fit_px4_estimate.py``);
* **sim** — ``forestsim.evaluate`` of the same ONNX file on the same forests and goal, in the
  policy's own world and on the vehicle fitted to PX4 SITL with PX4's estimate errors flown
  (``forestsim.modelcard.PX4_FITTED_TRIMMED``, the "fitted sim" column: the daemon's LiDAR
  velocity trim flown as the flights had it; ``--no-trim``: the daemon and that world without
  it, ``PX4_FITTED``).

Each flight is appended to ``OUT/<vehicle>.jsonl`` as it ends, so an interrupted run keeps
what it flew and ``--resume`` continues it; ``--report OUT`` prints the table from the files.
Also reported: scan → setpoint latency at the vehicle and PX4 boot → OFFBOARD time.

::

    python benchmarks/bench_px4_closed_loop.py --vehicle real --n 30 --out runs/px4bench
    python benchmarks/bench_px4_closed_loop.py --vehicle virtual --n 30 --out runs/px4bench
    python benchmarks/bench_px4_closed_loop.py --vehicle fitted --n 30 --out runs/px4bench
    python benchmarks/bench_px4_closed_loop.py --vehicle stock --n 10 --out runs/px4bench
    python benchmarks/bench_px4_closed_loop.py --report runs/px4bench

Real time: a flight takes boot + take-off (≈ 15 s) + the flight (≈ goal / 0.8 m/s).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

VEHICLES = ("real", "stock", "virtual", "fitted")


def _world(policy: str, goal: float, max_time: float, items: list[str] | None = None):
    from forestsim.runs import world_for

    w = world_for(policy, items or [], False)
    return replace(w, task=replace(w.task, goal_x_m=goal, max_time_s=max_time))


def fly_one(vehicle: str, k: int, a: argparse.Namespace, world) -> dict:
    from forestsim.sim.config import px4_estimate
    from forestsim.sitl.demo import Flight
    from forestsim.sitl.pilot import PilotPlan
    from forestsim.sitl.world import SitlOptions

    virtual = vehicle in ("virtual", "fitted")
    fitted = {"response": "sih", "estimate": px4_estimate(matched=True)} \
        if vehicle == "fitted" else {}
    opts = SitlOptions(seed=a.seed, episode=k, goal_m=a.goal, world=world, max_time_s=a.max_time,
                       px4="virtual" if virtual else "real",
                       ekf2="stock" if vehicle == "stock" else "matched", engage_timeout_s=90.0,
                       **fitted)
    config = {"policy": {"path": str(Path(a.policy).resolve())},
              "odometry": {"enabled": not a.no_trim}}
    t0 = time.monotonic()
    with Flight(opts, PilotPlan(engagement="auto"), config=config) as f:
        reason = f.run_to_outcome(a.max_time + 90.0)
        r = f.world.result()
        lat = f.setpoint_latencies_ms()
        first = next((m.t for m in f.world.vehicle.mode_log() if m.mode == "OFFBOARD"), None)
        est_err = None if virtual else f.world.vehicle.estimate_errors()
        f.daemon.stop()
        events = [f"{e['kind']}: {e['reason']}" for e in f.daemon.events()]
        odometry = (f.daemon.summary() or {}).get("odometry")
    return {"episode": k, **r, "reason": reason, "latency_ms": lat, "odometry": odometry,
            "boot_to_offboard_s": None if first is None else first - t0,
            "wall_s": time.monotonic() - t0, "estimate_error": est_err, "daemon_events": events}


def report(out: Path, a: argparse.Namespace) -> int:
    from forestsim.evaluate import evaluate, wilson
    from forestsim.modelcard import PX4_FITTED, PX4_FITTED_TRIMMED
    from forestsim.runs import load_policy

    rows = {}
    for v in VEHICLES:
        p = out / f"{v}.jsonl"
        if p.exists():
            rows[v] = [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
    if not rows:
        print(f"bench: no results in {out}", file=sys.stderr)
        return 2
    n = max(max(r["episode"] for r in fl) + 1 for fl in rows.values())
    act = load_policy(a.policy)
    sim = evaluate(act, _world(a.policy, a.goal, a.max_time), episodes=n, seed=a.seed,
                   batch=min(n, 50), per_episode=True)
    sim_ok = {i: o == "success" for i, o in enumerate(sim["outcomes"])}
    # the simulator's vehicle fitted to PX4 SITL, PX4's estimate errors flown, and the
    # daemon's LiDAR velocity trim as the flights had it
    fitted = PX4_FITTED if a.no_trim else PX4_FITTED_TRIMMED
    fit = evaluate(act, _world(a.policy, a.goal, a.max_time, fitted), episodes=n,
                   seed=a.seed, batch=min(n, 50), per_episode=True)
    fit_ok = {i: o == "success" for i, o in enumerate(fit["outcomes"])}
    print(f"policy {a.policy}, seed {a.seed}, goal {a.goal:g} m, the daemon's LiDAR velocity "
          f"trim {'off' if a.no_trim else 'on'}\n")
    print(f"{'vehicle':10}{'flights':>8}{'success':>9}{'rate':>8}{'95 % CI':>14}{'collision':>10}"
          f"{'timeout':>8}{'other':>7}{'sim, same forests':>19}{'fitted sim':>12}"
          f"{'boot→OFFBOARD':>15}")
    for v, fl in rows.items():
        ok = sum(r["outcome"] == "success" for r in fl)
        col = sum(r["outcome"] == "collision" for r in fl)
        tmo = sum(r["outcome"] == "timeout" for r in fl)
        lo, hi = wilson(ok, len(fl))
        s_ok = sum(sim_ok[r["episode"]] for r in fl)
        f_ok = sum(fit_ok[r["episode"]] for r in fl)
        boot = [r["boot_to_offboard_s"] for r in fl if r.get("boot_to_offboard_s")]
        print(f"{v:10}{len(fl):>8}{ok:>9}{100 * ok / len(fl):>7.1f}%"
              f"{f'{100 * lo:.0f}–{100 * hi:.0f} %':>14}{col:>10}{tmo:>8}"
              f"{len(fl) - ok - col - tmo:>7}{f'{s_ok}/{len(fl)}':>19}{f'{f_ok}/{len(fl)}':>12}"
              f"{f'{np.median(boot):.1f} s' if boot else '-':>15}")
    for v, fl in rows.items():
        lat = [x for r in fl for x in r["latency_ms"]]
        if lat:
            print(f"{v}: scan → setpoint at the vehicle p50 {np.percentile(lat, 50):.1f} ms, "
                  f"p99 {np.percentile(lat, 99):.1f} ms ({len(lat)} decisions)")
        errs = [r["estimate_error"] for r in fl if r.get("estimate_error")]
        if errs:
            vel = [e["velocity_m_s_p50"] for e in errs]
            yaw = [e["yaw_deg_p50"] for e in errs]
            print(f"{v}: PX4 estimate vs truth (per-flight medians): velocity "
                  f"{min(vel):.2f}–{max(vel):.2f} m/s, heading {min(yaw):.1f}–{max(yaw):.1f}°")
            axes = [e for e in errs if "forward_std_m_s" in e]
            if axes:
                from forestsim.sitl.estimate_fit import fit_estimate

                f = fit_estimate(axes)
                print(f"{v}: velocity error per axis of the command frame (std, per flight): "
                      f"forward {min(e['forward_std_m_s'] for e in axes):.3f}–"
                      f"{max(e['forward_std_m_s'] for e in axes):.3f}, left "
                      f"{min(e['left_std_m_s'] for e in axes):.3f}–"
                      f"{max(e['left_std_m_s'] for e in axes):.3f} m/s; fitted (tools/"
                      f"fit_px4_estimate.py): noise {f.velocity_noise_std_m_s} m/s × "
                      f"{f.velocity_noise_lateral_scale} across, τ {f.velocity_error_tau_s} s, "
                      f"bias {f.velocity_bias_std_m_s} m/s, heading {f.heading_error_std_deg}°")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vehicle", choices=VEHICLES, default="real")
    ap.add_argument("--n", type=int, default=30, help="number of forests (default 30)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--goal", type=float, default=30.0, help="success distance, m (paper: 30)")
    ap.add_argument("--max-time", type=float, default=90.0, help="per flight, s")
    ap.add_argument("--policy", help="ONNX policy (default: flightd's shipped one)")
    ap.add_argument("--out", type=Path, default=Path("runs/px4bench"))
    ap.add_argument("--resume", action="store_true", help="skip forests already in OUT")
    ap.add_argument("--no-trim", action="store_true",
                    help="the daemon without its LiDAR velocity trim (odometry.enabled: false), "
                         "the fitted sim likewise; use another OUT")
    ap.add_argument("--report", type=Path, metavar="OUT", help="only print the table of OUT")
    a = ap.parse_args(argv)
    if a.policy is None:
        from flightd.config import SHIPPED_POLICY

        a.policy = str(SHIPPED_POLICY)
    if not Path(a.policy).exists():
        print(f"bench: policy file not found: {a.policy}", file=sys.stderr)
        return 2
    if a.report:
        return report(a.report, a)
    if a.vehicle not in ("virtual", "fitted"):
        from forestsim.sitl.real_px4 import Px4SitlError, find_px4

        try:
            find_px4()
        except Px4SitlError as e:
            print(f"bench: {e}", file=sys.stderr)
            return 2
    a.out.mkdir(parents=True, exist_ok=True)
    path = a.out / f"{a.vehicle}.jsonl"
    done = set()
    if a.resume and path.exists():
        done = {json.loads(x)["episode"] for x in path.read_text().splitlines() if x.strip()}
    elif path.exists():
        path.unlink()
    world = _world(a.policy, a.goal, a.max_time)
    for k in range(a.n):
        if k in done:
            continue
        try:
            r = fly_one(a.vehicle, k, a, world)
        except (RuntimeError, TimeoutError) as e:
            r = {"episode": k, "outcome": "error", "reason": str(e)[:500], "latency_ms": []}
        with path.open("a") as fh:
            fh.write(json.dumps(r) + "\n")
        print(f"{a.vehicle} forest {k}: {r['outcome']:<13} x {r.get('distance_m', 0):5.1f} m "
              f"({r['reason'][:90]})", flush=True)
    return report(a.out, a)


if __name__ == "__main__":
    sys.exit(main())
