"""Ship a trained policy: export → policies/NAME.onnx (flightd/data/policy.onnx links it) → card.

    python tools/release_policy.py A/best.zip [B/best.zip ...] --name forest_v2 --shield \
        [--world-of policies/forest_v2.onnx] [--world close_gaps_m=0.6] [--episodes 1000]

Several checkpoints make an ensemble (the mean of their actions); ``--shield`` appends the
velocity shield (``forestsim.sim.shield``) to the exported graph; ``--world-of`` records that
policy's world instead of the first checkpoint's training world (members fine-tuned in
another world, e.g. ``--preset field``); ``--world KEY=VALUE`` changes the recorded world and
with it the contract (e.g. the perception's gap closing).

The model card's evaluation table is written by ``forestsim.modelcard`` from a fresh
evaluation of the exported ONNX file, never by hand.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint", nargs="+")
    ap.add_argument("--name", default="forest_v2")
    ap.add_argument("--shield", action="store_true")
    ap.add_argument("--world-of", metavar="POLICY.onnx")
    ap.add_argument("--world", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--episodes", type=int, default=1000)
    a = ap.parse_args()
    out = REPO / "policies" / f"{a.name}.onnx"
    py = sys.executable
    subprocess.run([py, "-m", "forestsim.cli", "export", *a.checkpoint, "--out", str(out),
                    *(["--shield"] if a.shield else []),
                    *(["--world-of", a.world_of] if a.world_of else []),
                    *(x for w in a.world for x in ("--world", w))], check=True)
    (link := REPO / "flightd" / "data" / "policy.onnx").unlink(missing_ok=True)
    link.symlink_to(Path("..", "..", "policies", out.name))  # the wheel copies its bytes
    subprocess.run([py, "-m", "forestsim.modelcard", str(out), "--episodes", str(a.episodes)],
                   check=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
