#!/usr/bin/env python3
"""Write a *placeholder* policy with a valid flightd contract to ``OUT.onnx``.

Why: the daemon, its dry-run and its tests need a policy file before the trained PPO policy
exists. This one is a hand-written linear reflex (``action = tanh(obs · W + b)``), not a
trained policy — it flies forward when the front sector is open and steers towards the
more open side. ``forestsim export`` overwrites the file with the real policy; the
contract (``created_by: placeholder``) says which one you have.

Usage: ``python tools/make_placeholder_policy.py [OUT.onnx] [--beams N]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from flightd.contract import PolicyContract  # noqa: E402


def reflex_weights(n_beams: int) -> tuple[np.ndarray, np.ndarray]:
    """W (n_beams, 2) and b (2,): forward from the front sector, left from left−right."""
    ang = (np.arange(n_beams) * 360.0 / n_beams + 180.0) % 360.0 - 180.0  # (-180, 180], CCW
    front = np.abs(ang) <= 30.0
    left = (ang > 20.0) & (ang < 100.0)
    right = (ang < -20.0) & (ang > -100.0)
    w = np.zeros((n_beams, 2), dtype=np.float32)
    w[front, 0] = 1.2 / front.sum()
    w[left, 1] = 1.5 / left.sum()
    w[right, 1] = -1.5 / right.sum()
    b = np.array([0.3, 0.0], dtype=np.float32)
    return w, b


def build_model(contract: PolicyContract, w: np.ndarray | None = None,
                b: np.ndarray | None = None) -> onnx.ModelProto:
    """``obs (batch, n_beams) → action (batch, 2) = tanh(obs @ W + b)`` carrying ``contract``."""
    n = contract.n_beams
    if w is None or b is None:
        w, b = reflex_weights(n)
    graph = helper.make_graph(
        [helper.make_node("MatMul", [contract.obs_input, "W"], ["xw"]),
         helper.make_node("Add", ["xw", "b"], ["z"]),
         helper.make_node("Tanh", ["z"], [contract.action_output])],
        "flightd_placeholder_reflex",
        [helper.make_tensor_value_info(contract.obs_input, TensorProto.FLOAT, ["batch", n])],
        [helper.make_tensor_value_info(contract.action_output, TensorProto.FLOAT, ["batch", 2])],
        initializer=[numpy_helper.from_array(w.astype(np.float32), "W"),
                     numpy_helper.from_array(b.astype(np.float32), "b")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)],
                              producer_name="flightd-placeholder")
    model.ir_version = 8
    helper.set_model_props(model, contract.to_metadata())
    onnx.checker.check_model(model)
    return model


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")  # never flightd/data/policy.onnx: it links the shipped policy
    ap.add_argument("--beams", type=int, default=360)
    args = ap.parse_args(argv)
    contract = PolicyContract(n_beams=args.beams, created_by="placeholder",
                              training_commit="none (hand-written reflex, not trained)")
    onnx.save(build_model(contract), args.out)
    print(f"wrote {args.out} ({Path(args.out).stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
