"""Start a student from an actor inside an exported ONNX policy: ``init_from=P.onnx#K``.

Why: a shipped policy's members are the only copy of their weights a user has (training
runs are not shipped), and fine-tuning one to a new world starts far ahead of a fresh
network. ``K`` is a member's index or its name in the file's ``forestsim.ensemble``;
a single-actor file needs no ``#K``. Only the actor (features mask, policy MLP, action
head) is copied — the exported graph holds nothing else — and the shapes must match.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def is_onnx_spec(spec: str | None) -> bool:
    return bool(spec) and spec.split("#", 1)[0].endswith(".onnx")


def _member_prefix(names: set[str], meta: dict[str, str], member: str | None,
                   path: str) -> str:
    members = json.loads(meta.get("forestsim.ensemble", "[]"))
    if not any(n.startswith("actor.actors.") for n in names):
        if member not in (None, "0"):
            raise ValueError(f"{path} holds one actor: drop #{member}")
        return "actor."
    if member is None:
        raise ValueError(f"{path} is an ensemble of {len(members) or 'several'} actors "
                         f"({', '.join(members)}): name one with #INDEX or #NAME")
    k = members.index(member) if member in members else None
    if k is None:
        try:
            k = int(member)
        except ValueError:
            raise ValueError(f"{path}: no member {member!r} (members: "
                             f"{', '.join(members)})") from None
    if not any(n.startswith(f"actor.actors.{k}.") for n in names):
        raise ValueError(f"{path}: no member #{k}")
    return f"actor.actors.{k}."


def load_onnx_actor(policy: Any, spec: str) -> str:
    """Copy the actor named by ``spec`` (``P.onnx`` or ``P.onnx#K``) into an SB3 policy;
    returns what was loaded, for the log. A mismatch is one ``ValueError`` line."""
    import onnx
    import torch
    from onnx import numpy_helper

    path, _, member = spec.partition("#")
    if not Path(path).exists():
        raise FileNotFoundError(f"init_from: policy file not found: {path}")
    model = onnx.load(path)
    weights = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    # the exporter stores identical tensors once and names the copies through Identity nodes
    for node in model.graph.node:
        if node.op_type == "Identity" and node.input[0] in weights:
            weights[node.output[0]] = weights[node.input[0]]
    meta = {p.key: p.value for p in model.metadata_props}
    prefix = _member_prefix(set(weights), meta, member or None, path)
    targets = {"features.": policy.pi_features_extractor, "body.": policy.mlp_extractor.policy_net,
               "head.": policy.action_net}
    for part, module in targets.items():
        state = module.state_dict()
        for key, tensor in state.items():
            name = prefix + part + key
            if name not in weights:
                raise ValueError(f"init_from: {path} has no {name}")
            w = weights[name]
            if tuple(w.shape) != tuple(tensor.shape):
                raise ValueError(f"init_from: {name} is {tuple(w.shape)} in {path}, the "
                                 f"student's is {tuple(tensor.shape)} (another observation "
                                 "or network)")
            state[key] = torch.as_tensor(w.copy(), dtype=tensor.dtype)
        module.load_state_dict(state)
    return f"{path}{'#' + member if member else ''}"

