"""Reference pilots: what the hand-written parts fly without any learning.

``forward`` asks for full speed straight ahead, ``(1, 0)`` × the contract's action scale, on
every observation, and nothing stops it short of a trunk. ``shield`` is the same command
through the velocity shield (:mod:`forestsim.sim.shield`) with the parameters a shipped
policy's ``forestsim.shield`` metadata names, exactly as that policy's graph applies it.
Why: a learned policy's success rate means little until it is read beside what the shield
alone achieves on the same forests.

Both are written as ONNX policy files with the full flightd contract by the export code the
trained policies use (:func:`forestsim.learn.export.save_module`), in the reference policy's
world, so they fly through the same evaluator and the same daemon as a trained policy.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

from flightd.config import SHIPPED_POLICY
from flightd.contract import PolicyContract
from forestsim.runs import onnx_metadata, world_for
from forestsim.sim.shield import ShieldConfig

BASELINES = ("forward", "shield")
DESCRIPTION = {
    "forward": "forward only: constant full speed ahead, no shield",
    "shield": "shield only: constant full speed ahead through the velocity shield",
}


def reference_shield(reference: str | Path = SHIPPED_POLICY) -> ShieldConfig:
    """The shield a policy file's graph ends in (its ``forestsim.shield`` metadata); for a
    policy without one, the shipped policy's."""
    meta = onnx_metadata(reference)
    if "forestsim.shield" not in meta:
        meta = onnx_metadata(SHIPPED_POLICY)
    return ShieldConfig(**json.loads(meta["forestsim.shield"]))


def forward_module(n_obs: int):
    """``obs (B, n_obs) -> (1, 0)`` per row, as a torch module."""
    import torch

    class Forward(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.register_buffer("ahead", torch.tensor([[1.0, 0.0]]))

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            # obs[:, :1] * 0 ties the batch size to the input's
            return obs[:, :1] * 0.0 + self.ahead

    return Forward().eval()


def export_baseline(name: str, out: str | Path, reference: str | Path = SHIPPED_POLICY
                    ) -> PolicyContract:
    """Write the reference pilot ``name`` to ``out``, in ``reference``'s world (and, for
    ``shield``, with its shield)."""
    from forestsim.learn.export import save_module, with_shield

    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}: expected one of {', '.join(BASELINES)}")
    if not Path(reference).exists():
        raise FileNotFoundError(f"reference policy not found: {reference}")
    n_beams = PolicyContract.from_metadata(onnx_metadata(reference)).n_beams
    world = replace(world_for(str(reference)), shield=None)  # the shield, if any, is in the graph
    module = forward_module(n_beams + (2 if world.observe_velocity else 0))
    meta = {"forestsim.baseline": json.dumps(name),
            "forestsim.reference": json.dumps(Path(reference).resolve().name)}
    if name == "shield":
        shield = reference_shield(reference)
        module = with_shield(module, shield, world, n_beams)
        meta["forestsim.shield"] = json.dumps(shield.to_dict())
    return save_module(module, out, world, n_beams, commit="none", seed=0, steps=0,
                       extra_meta=meta)


@contextmanager
def baseline_file(name: str, reference: str | Path = SHIPPED_POLICY) -> Iterator[Path]:
    """The reference pilot ``name`` as a temporary ONNX file, removed afterwards."""
    with tempfile.TemporaryDirectory(prefix="forestsim-baseline-") as d:
        path = Path(d) / f"{name}.onnx"
        export_baseline(name, path, reference)
        yield path


__all__ = ["BASELINES", "DESCRIPTION", "baseline_file", "export_baseline", "forward_module",
           "reference_shield"]
