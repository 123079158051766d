"""``python -m forestsim.modelcard POLICY.onnx``: the evaluation table of a shipped policy.

Evaluates the ONNX file (through flightd.policy.Policy, as the drone runs it) on held-out forests
— with the sensor realism it was trained with, with a clean sensor, and on the slower
vehicle of the software-in-the-loop world — and writes the
measured table into the model card next to it (``POLICY.md``, between the markers
``<!-- eval:begin -->`` and ``<!-- eval:end -->``), so the card never carries a number
this code did not measure.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from forestsim.evaluate import evaluate
from forestsim.runs import load_policy, world_for

BEGIN, END = "<!-- eval:begin -->", "<!-- eval:end -->"

# The vehicle of ``forestsim sitl`` (flightd's command limiter, then a 0.3 s PX4 lag) plus
# up to 4 physics steps (80 ms) of scan-to-setpoint latency: the slowest responder the
# policy is expected to fly.
SITL_VEHICLE = ["drone.vehicle=px4", "drone.velocity_tau_s=0.3",
                "drone.velocity_tau_range_s=null", "drone.max_action_delay_steps=4"]


def table(policy: str, episodes: int, seed: int) -> tuple[str, list[dict]]:
    act = load_policy(policy)
    rows = []
    for label, clean, over in (
            ("trained sensor realism (noise, dropouts, jitter, timing)", False, []),
            ("clean sensor", True, []),
            ("trained sensor realism, SITL vehicle (px4 model, lag 0.3 s, ≤ 80 ms delay)",
             False, SITL_VEHICLE)):
        world = world_for(policy, over, clean)
        t0 = time.time()
        res = evaluate(act, world, episodes=episodes, seed=seed)
        res["wall_s"] = time.time() - t0
        res["label"] = label
        rows.append(res)
    lines = [
        f"Measured by `python -m forestsim.modelcard {Path(policy).name} --episodes {episodes} "
        f"--seed {seed}` (held-out evaluation forests, deterministic actions, onnxruntime).",
        "",
        "| sensor | episodes | success @30 m | 95 % Wilson CI | collision | out of bounds "
        "| timeout | success @48 m | mean time to 30 m | mean path to 30 m |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lo, hi = r["ci95"]
        lines.append(
            f"| {r['label']} | {r['episodes']} | **{100 * r['success_rate']:.1f} %** | "
            f"{100 * lo:.1f}–{100 * hi:.1f} % | {r['collision']} | {r['out_of_bounds']} | "
            f"{r['timeout']} | {100 * r['success_rate_48m']:.1f} % | "
            f"{r['mean_time_s']:.1f} s | {r['mean_path_m']:.1f} m |"
        )
    return "\n".join(lines), rows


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
