"""PPO from scratch on this machine: wall time to a success rate, and training throughput.

Runs ``forestsim train`` (SB3 PPO, ``forestsim/configs/ppo.yaml``, the paper's networks) from
scratch, shielded (the shipped configuration) and unshielded (``world.shield=null``), and the
unshielded recipe ``forestsim/configs/ppo_scratch.yaml`` (``scratch``, docs/training.md) and
the same with the shield in the loop (``scratch-shielded``), one
after the other or side by side (``--parallel``), each for at most ``--minutes`` of wall time,
then stops it as a user would (Ctrl-C: the run keeps what it did). From each run's
``evals.jsonl`` (the held-out evaluation every ``--eval-every`` decisions, ``eval_episodes``
forests of ``eval_seed``) it prints:

* the wall time and decisions until the first evaluation at or above each ``--target``
  (default 91 %, the paper's figure, and 98 %), or "not reached" within the budget;
* the best evaluation and the training throughput, decisions per second over the run;
* the peer: SB3 PPO on the original simulator cannot train faster than that simulator steps,
  ≈ ``ORIGINAL_STEPS_PER_S`` env-steps/s of 20 ms (``benchmarks/bench_forestsim.py``, one
  core), with a decision every env-step. Here a decision is ``action_repeat`` env-steps (5:
  one per LiDAR revolution), so both are printed; the ratio of env-steps/s to the peer's is a
  lower bound on the speed-up, since the peer's figure leaves out PPO's own updates.

    python benchmarks/bench_training.py [--minutes 20] [--parallel] [--out runs/bench_training]

The evaluations are of 100 forests: a run "at 91 %" is 91 of 100, not a 1000-forest figure.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_forestsim import ORIGINAL_STEPS_PER_S

CONFIGS = Path(__file__).resolve().parents[1] / "forestsim" / "configs"
# name → (configuration, --set overrides, decisions unless --max-decisions): the shipped
# shielded run and the same unshielded, run until the budget ends, and the unshielded recipe
# from scratch (docs/training.md) at its own length, which its σ schedule spans, bare and
# with the shield in the loop
VARIANTS = {"shielded": (CONFIGS / "ppo.yaml", [], 20_000_000),
            "unshielded": (CONFIGS / "ppo.yaml", ["world.shield=null"], 20_000_000),
            "scratch": (CONFIGS / "ppo_scratch.yaml", [], None),
            "scratch-shielded": (CONFIGS / "ppo_scratch.yaml", ["world.shield={}"], None)}


def start(name: str, out: Path, a: argparse.Namespace) -> subprocess.Popen:
    config, extra, total = VARIANTS[name]
    total = a.max_decisions or total
    sets = [*extra, f"eval_every={a.eval_every}", f"seed={a.seed}", "progress_bar=false"]
    if total:
        sets.append(f"total_timesteps={total}")
    cmd = [sys.executable, "-m", "forestsim.cli", "train", "--config", str(config),
           "--run-dir", str(out / name), *(x for s in sets for x in ("--set", s))]
    with open(out / f"{name}.log", "w") as log:  # the child keeps its own copy of the file
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)


def wait(p: subprocess.Popen, deadline: float) -> None:
    """Until the run ends or ``deadline``; then Ctrl-C, as a user stops a run."""
    while p.poll() is None and time.monotonic() < deadline:
        time.sleep(1.0)
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(timeout=120)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def summary(run: Path, targets: list[float]) -> dict:
    evals = [json.loads(line) for line in (run / "evals.jsonl").read_text().splitlines()
             if line.strip()] if (run / "evals.jsonl").exists() else []
    out: dict = {"evals": len(evals)}
    for t in targets:
        hit = next((e for e in evals if e["success_rate"] >= t), None)
        out[f"to_{t:.2f}"] = None if hit is None else {"wall_s": hit["wall_s"],
                                                      "decisions": hit["timesteps"]}
    cfg = run / "config.yaml"
    repeat = 1
    if cfg.exists():
        import yaml

        repeat = int((yaml.safe_load(cfg.read_text())["train"]["world"] or {})
                     .get("action_repeat", 1))
    out["action_repeat"] = repeat
    if evals:
        best = max(evals, key=lambda e: e["success_rate"])
        last = evals[-1]
        out.update(best=best["success_rate"], best_at=best["timesteps"],
                   decisions=last["timesteps"], wall_s=last["wall_s"],
                   decisions_per_s=last["timesteps"] / max(last["wall_s"], 1e-9))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=20.0, help="wall-time budget per run")
    ap.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    ap.add_argument("--parallel", action="store_true",
                    help="run the variants side by side (each then has one core)")
    ap.add_argument("--target", type=float, nargs="+", default=[0.91, 0.98])
    ap.add_argument("--eval-every", type=int, default=100_000, help="decisions")
    ap.add_argument("--max-decisions", type=int, default=None,
                    help="every run's total_timesteps (default: 20 M, scratch its config's)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_training"))
    ap.add_argument("--report", action="store_true", help="only print the table of --out")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    if not a.report:
        budget = a.minutes * 60.0
        if a.parallel:
            procs = {n: start(n, a.out, a) for n in a.variants}
            deadline = time.monotonic() + budget
            for p in procs.values():
                wait(p, deadline)
        else:
            for n in a.variants:
                wait(start(n, a.out, a), time.monotonic() + budget)
    print(f"PPO from scratch (forestsim train: configs/ppo.yaml; scratch: ppo_scratch.yaml), "
          f"budget {a.minutes:g} min per run{' side by side' if a.parallel else ''}; "
          f"evaluation: 100 held-out forests every {a.eval_every:,} decisions")
    heads = "".join(f"  to {100 * t:.0f} % (min, decisions)" for t in a.target)
    print(f"{'run':<17}{heads}  best (at)             decisions/s  env-steps/s  × peer")
    for n in a.variants:
        s = summary(a.out / n, a.target)
        if not s["evals"]:
            print(f"{n:<17}  no evaluation yet (see {a.out / n}.log)")
            continue
        cells = ""
        for t in a.target:
            hit = s[f"to_{t:.2f}"]
            cells += (f"{'  not reached':<26}" if hit is None
                      else f"  {hit['wall_s'] / 60:5.1f} min, {hit['decisions']:>13,}")
        steps = s["decisions_per_s"] * s["action_repeat"]
        print(f"{n:<17}{cells}  {100 * s['best']:5.1f} % ({s['best_at']:>10,})"
              f"  {s['decisions_per_s']:11,.0f}  {steps:11,.0f}"
              f"  {steps / ORIGINAL_STEPS_PER_S:5.2f}")
    print(f"peer: SB3 PPO on the original simulator, at most ≈ {ORIGINAL_STEPS_PER_S:.0f} "
          "env-steps/s = decisions/s (the original simulator's own stepping rate, one core, "
          "benchmarks/bench_forestsim.py)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
