"""``python -m forestsim.modelcard POLICY.onnx``: the evaluation table of a shipped policy.

Evaluates the ONNX file (through flightd.policy.Policy, as the drone runs it) on held-out forests
— with the sensor realism it was trained with, with a clean sensor, and on the slower
vehicle of the software-in-the-loop world — and the reference pilots of
:mod:`forestsim.baselines` (shield only, forward only) on the same forests and worlds, and writes
the measured tables into the model card next to it (``POLICY.md``, between the markers
``<!-- eval:begin -->`` and ``<!-- eval:end -->``), so the card carries no number this
code did not measure but the paper's, which it marks as quoted.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from forestsim.baselines import DESCRIPTION, baseline_file
from forestsim.evaluate import evaluate
from forestsim.runs import load_policy, world_for

BEGIN, END = "<!-- eval:begin -->", "<!-- eval:end -->"

# The vehicle of ``forestsim sitl`` (flightd's command limiter, then a 0.3 s PX4 lag) plus
# up to 4 physics steps (80 ms) of scan-to-setpoint latency: the slowest responder the
# policy is expected to fly.
SITL_VEHICLE = ["drone.vehicle=px4", "drone.velocity_tau_s=0.3",
                "drone.velocity_tau_range_s=null", "drone.max_action_delay_steps=4"]

# The vehicle fitted to PX4 SITL (SIH; velocity loop tuned, 0.4 s lag) with PX4's estimate
# errors flown as PX4 flies them (``px4_matched``, tools/fit_px4_estimate.py): the closest the
# simulator comes to the real autopilot (benchmarks/bench_px4_closed_loop.py flies that).
PX4_FITTED = ["drone.vehicle=px4", "drone.velocity_tau_s=0.4", "drone.velocity_tau_range_s=null",
              "drone.max_action_delay_steps=4", "estimate.preset=px4_matched"]
# ... with the daemon's LiDAR velocity trim correcting those errors (flightd.odometry), as the
# daemon flies by default
PX4_FITTED_TRIMMED = [*PX4_FITTED, "lidar_trim=true"]


# (row label, short name, clean sensor, world overrides, world preset)
CONDITIONS = (
    ("trained sensor realism (noise, dropouts, jitter, timing)", "sensor realism", False, [],
     None),
    ("clean sensor", "clean sensor", True, [], None),
    ("trained sensor realism, SITL vehicle (px4 model, lag 0.3 s, ≤ 80 ms delay)",
     "SITL vehicle", False, SITL_VEHICLE, None),
    ("trained sensor realism, `--preset field` (the real forest's switches)", "field", False,
     [], "field"),
    ("trained sensor realism, PX4 SITL's vehicle and estimate errors (px4 model, lag 0.4 s, "
     "≤ 80 ms delay, `px4_matched` flown)", "PX4 fitted", False, PX4_FITTED, None),
)
PAPER = ("*LiDAR-based drone navigation with reinforcement learning* (P. Miera, H. Szolc, "
         "T. Kryjak, 2022)")
# figures of the paper and of its published models, quoted: this code does not measure them
QUOTED = (
    ("the paper's PPO agent (quoted from the paper's text)", "the paper's simulator", "91 %", "—"),
    ("the paper's PPO agent (quoted from the paper)", "real flights, clean", "52 %", "—"),
    ("the original's published models (quoted)", "the original code", "—", "37 % / 64 %"),
)
HEADER = ("| episodes | success @30 m | 95 % Wilson CI | collision | out of bounds "
          "| timeout | success @48 m | mean time to 30 m | mean path to 30 m |")


def _cells(r: dict) -> str:
    lo, hi = r["ci95"]
    t, d = r["mean_time_s"], r["mean_path_m"]
    return (f"{r['episodes']} | **{100 * r['success_rate']:.1f} %** | "
            f"{100 * lo:.1f}–{100 * hi:.1f} % | {r['collision']} | {r['out_of_bounds']} | "
            f"{r['timeout']} | {100 * r['success_rate_48m']:.1f} % | "
            f"{'—' if t is None else f'{t:.1f} s'} | {'—' if d is None else f'{d:.1f} m'} |")


def _measure(act, world, episodes: int, seed: int, **labels: str) -> dict:
    t0 = time.time()
    res = evaluate(act, world, episodes=episodes, seed=seed)
    res["wall_s"] = time.time() - t0
    res.update(labels)
    return res


def table(policy: str, episodes: int, seed: int) -> tuple[str, list[dict]]:
    """The card's table: the policy in each condition, then the reference pilots
    (:mod:`forestsim.baselines`) on the same forests and worlds, then the quoted figures."""
    act = load_policy(policy)
    rows = [_measure(act, world_for(policy, over, clean, preset=preset), episodes, seed,
                     label=label) for label, _, clean, over, preset in CONDITIONS]
    refs = []
    for name in ("shield", "forward"):
        with baseline_file(name, policy) as path:
            act_b = load_policy(path)
            refs += [_measure(act_b, world_for(policy, over, clean, preset=preset), episodes,
                              seed, label=label, pilot=name)
                     for label, _, clean, over, preset in CONDITIONS]
    name = Path(policy).stem
    lines = [
        f"Measured by `python -m forestsim.modelcard {Path(policy).name} --episodes {episodes} "
        f"--seed {seed}` (held-out evaluation forests, deterministic actions, onnxruntime).",
        "",
        "| sensor " + HEADER,
        "|---|---|---|---|---|---|---|---|---|---|",
        *(f"| {r['label']} | {_cells(r)}" for r in rows),
        "",
        f"Reference pilots on the same forests and worlds (`forestsim evaluate --baseline "
        f"shield|forward`, ONNX files with the same contract and {name}'s shield, flown the "
        "same way), and figures quoted from the paper, " + PAPER + ", not measured here:",
        "",
        "| pilot | sensor " + HEADER,
        "|---|---|---|---|---|---|---|---|---|---|---|",
        *(f"| {DESCRIPTION[r['pilot']]} | {r['label']} | {_cells(r)}" for r in refs),
        *(f"| {who} | {where} | — | {at30} | — | — | — | — | {at48} | — | — |"
          for who, where, at30, at48 in QUOTED),
        "",
        f"{name} adds over shield-only: {_adds(rows, refs)}.",
    ]
    return "\n".join(lines), rows + refs


def _adds(rows: list[dict], refs: list[dict]) -> str:
    """The policy's success minus shield-only's, in points, per condition (30 m, 48 m)."""
    parts = []
    for r, b, (_, short, *_) in zip(rows, refs, CONDITIONS):  # shield-only rows come first
        d30 = 100 * (r["success_rate"] - b["success_rate"])
        d48 = 100 * (r["success_rate_48m"] - b["success_rate_48m"])
        parts.append(f"{d30:+.1f} points at 30 m, {d48:+.1f} at 48 m ({short})")
    return "; ".join(parts)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="forestsim.modelcard", description=__doc__)
    p.add_argument("policy")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=2024)
    p.add_argument("--card", help="model card to update (default: POLICY with .md)")
    a = p.parse_args(argv)
    text, rows = table(a.policy, a.episodes, a.seed)
    card = Path(a.card or Path(a.policy).with_suffix(".md"))
    body = card.read_text() if card.exists() else f"# {Path(a.policy).stem}\n\n{BEGIN}\n{END}\n"
    if BEGIN not in body:
        body += f"\n## Evaluation\n\n{BEGIN}\n{END}\n"
    head, rest = body.split(BEGIN, 1)
    tail = rest.split(END, 1)[1] if END in rest else ""
    card.write_text(f"{head}{BEGIN}\n{text}\n{END}{tail}")
    print(text)
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
