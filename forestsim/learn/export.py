"""``forestsim export``: SB3 checkpoint → ONNX of the deterministic actor, with the contract.

The exported graph is ``obs (B, n_beams) float32 → action (B, 2) float32``: the policy
MLP and action head (the Gaussian's mean), clipped to the action box [−1, 1], then —
with ``--shield`` — the velocity shield of :mod:`forestsim.sim.shield`: the action the drone
flies. The policy contract (:class:`flightd.contract.PolicyContract`) is written into the
model's ``metadata_props``, plus the full world and training configuration as JSON under
``forestsim.world`` / ``forestsim.train`` (and the shield under ``forestsim.shield``) for
provenance.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from flightd.contract import PolicyContract
from forestsim.sim.config import WorldConfig
from forestsim.sim.shield import ShieldConfig, shield_module


def contract_for(world: WorldConfig, *, commit: str, seed: int, steps: int,
                 n_beams: int = 360) -> PolicyContract:
    s, d = world.sensor, world.drone
    return PolicyContract(
        n_beams=n_beams,
        obs_extra="body_velocity_xy" if world.observe_velocity else "none",
        range_min_m=s.range_min_m,
        range_max_m=s.range_max_m,
        obs_offset_m=s.range_max_m / 2,
        obs_scale_m=s.range_max_m / 2,
        close_gaps_m=world.close_gaps_m,
        close_gaps_window_deg=world.close_gaps_window_deg,
        action_scale_m_s=d.max_speed_m_s,
        max_acc_m_s2=d.max_acc_m_s2,
        decision_rate_hz=1.0 / (d.dt_s * world.action_repeat),
        control_rate_hz=1.0 / d.dt_s,
        scan_rate_hz=1.0 / s.scan_period_s,
        training_commit=commit,
        training_seed=seed,
        training_steps=steps,
    )


def actor_module(model: Any):
    """The deterministic actor of an SB3 PPO model as a plain torch module."""
    import torch

    policy = model.policy
    n_priv = int(getattr(policy, "n_privileged", 0))

    class Actor(torch.nn.Module):
        """Takes the actor's inputs only; critic-only inputs are padded as zeros."""

        def __init__(self) -> None:
            super().__init__()
            self.features = policy.pi_features_extractor
            self.body = policy.mlp_extractor.policy_net
            self.head = policy.action_net

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            if n_priv:
                obs = torch.cat([obs, torch.zeros(obs.shape[0], n_priv, dtype=obs.dtype)], 1)
            return torch.clamp(self.head(self.body(self.features(obs))), -1.0, 1.0)

    return Actor().eval()


def ensemble_module(models: list[Any]):
    """Several actors, one policy: the mean of their (clipped) actions. Why: students
    trained independently make different mistakes, and averaging them cancels many."""
    import torch

    actors = torch.nn.ModuleList([actor_module(m) for m in models])

    class Ensemble(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.actors = actors

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            return torch.stack([a(obs) for a in self.actors]).mean(0)

    return Ensemble().eval()


def _as_list(p: str | Path | list) -> list[Path]:
    return [Path(x) for x in p] if isinstance(p, list | tuple) else [Path(p)]


def training_steps(path: Path, model: Any) -> int:
    """PPO's own step count, or — for a DAgger student, which PPO never stepped — the
    number of labelled decisions it learned from (from its run's evals.jsonl)."""
    if model.num_timesteps:
        return int(model.num_timesteps)
    best = path.parent / "best.json"
    if path.name == "best.zip" and best.exists():
        return int(json.loads(best.read_text()).get("samples", 0))
    evals = path.parent / "evals.jsonl"
    if evals.exists():
        lines = evals.read_text().strip().splitlines()
        if lines:
            return int(json.loads(lines[-1]).get("samples", 0))
    return 0


def load_actor(model_path: str | Path | list) -> tuple[Any, list[Any], int]:
    """(torch module, the SB3 models, total training steps) for one checkpoint or several."""
    from stable_baselines3 import PPO

    paths = _as_list(model_path)
    models = [PPO.load(str(p), device="cpu") for p in paths]
    steps = sum(training_steps(p, m) for p, m in zip(paths, models))
    module = actor_module(models[0]) if len(models) == 1 else ensemble_module(models)
    return module, models, steps


def with_shield(actor: Any, shield: ShieldConfig | None, world: WorldConfig, n_beams: int):
    """The actor, followed by the velocity shield (:mod:`forestsim.sim.shield`) if one is given."""
    if shield is None:
        return actor
    return shield_module(actor, shield, n_beams, world.sensor.range_max_m / 2,
                         world.drone.max_speed_m_s, world.observe_velocity)


def export_onnx(model_path: str | Path | list, out_path: str | Path, world: WorldConfig,
                *, commit: str = "unknown", seed: int = 0,
                train_config: dict | None = None,
                shield: ShieldConfig | None = None) -> PolicyContract:
    actor, models, steps = load_actor(model_path)
    model = models[0]
    n_obs = int(model.observation_space.shape[0]) - int(getattr(model.policy, "n_privileged", 0))
    n_beams = n_obs - (2 if world.observe_velocity else 0)
    if world.shield is not None:  # trained shielded: the shield moves into the graph
        shield = shield or world.shield
        world = replace(world, shield=None)
    actor = with_shield(actor, shield, world, n_beams)
    meta: dict[str, str] = {}
    if train_config is not None:
        meta["forestsim.train"] = json.dumps(train_config)
    if len(models) > 1:
        # run names, not paths: the metadata must not carry the training machine's folders
        meta["forestsim.ensemble"] = json.dumps([_member_name(p) for p in _as_list(model_path)])
    if shield is not None:
        meta["forestsim.shield"] = json.dumps(shield.to_dict())
    return save_module(actor, out_path, world, n_beams, commit=commit, seed=seed, steps=steps,
                       extra_meta=meta)


def save_module(module: Any, out_path: str | Path, world: WorldConfig, n_beams: int, *,
                commit: str, seed: int, steps: int,
                extra_meta: dict[str, str] | None = None) -> PolicyContract:
    """A torch module ``obs (B, n_obs) -> action (B, 2)`` as an ONNX policy file with the
    contract of ``world`` and its configuration under ``forestsim.world`` (then
    ``extra_meta``): the one way every forestsim policy file is written."""
    import onnx
    import torch

    n_obs = n_beams + (2 if world.observe_velocity else 0)
    dummy = torch.zeros(1, n_obs, dtype=torch.float32)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        module, (dummy,), str(out), input_names=["obs"], output_names=["action"],
        dynamic_axes={"obs": {0: "batch"}, "action": {0: "batch"}}, opset_version=17,
        dynamo=False,
    )
    contract = contract_for(world, commit=commit, seed=seed, steps=steps, n_beams=n_beams)
    proto = onnx.load(str(out))
    meta = contract.to_metadata()
    meta["forestsim.world"] = json.dumps(world.to_dict())
    meta.update(extra_meta or {})
    _save(proto, meta, out)
    return contract


def _member_name(path: str | Path) -> str:
    """A member's run name (``run`` for ``run/best.zip``, else ``run:latest``)."""
    p = Path(path)
    return p.parent.name if p.stem == "best" else f"{p.parent.name}:{p.stem}"


def max_abs_difference(model_path: str | Path | list, onnx_path: str | Path, n: int = 256,
                       seed: int = 0, shield: ShieldConfig | None = None,
                       world: WorldConfig | None = None) -> float:
    """Largest |torch − onnxruntime| over random observations in [−1, 1]. The torch side
    gets the shield and world the ONNX file's metadata records (unless given)."""
    import onnxruntime as ort
    import torch

    actor, models, _ = load_actor(model_path)
    model = models[0]
    n_in = int(model.observation_space.shape[0]) - int(getattr(model.policy, "n_privileged", 0))
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    meta = sess.get_modelmeta().custom_metadata_map
    if shield is None and "forestsim.shield" in meta:
        shield = ShieldConfig(**json.loads(meta["forestsim.shield"]))
    if world is None and "forestsim.world" in meta:
        world = WorldConfig.from_dict(json.loads(meta["forestsim.world"]))
    w = world or WorldConfig()
    obs = np.random.default_rng(seed).uniform(-1, 1, (n, n_in)).astype(np.float32)
    if shield is not None:
        n_b = n_in - (2 if w.observe_velocity else 0)
        actor = with_shield(actor, shield, w, n_b)
        # Beams stay 0.2 m beyond the shield's standoff: closer, every direction is
        # blocked and the two runtimes break a near-tie between beams differently.
        h = w.sensor.range_max_m / 2
        obs[:, :n_b] = np.maximum(obs[:, :n_b], (shield.standoff_m + 0.2 - h) / h)
    with torch.no_grad():
        ref = actor(torch.from_numpy(obs)).numpy()
    got = sess.run(None, {"obs": obs})[0]
    return float(np.abs(ref - got).max())


def reshield_onnx(src: str | Path, out: str | Path, shield: ShieldConfig) -> PolicyContract:
    """An exported policy followed by one more velocity shield, as a new ONNX file.

    Why: the shield is what the vehicle's response asks for (its lag, its estimate's drift),
    so fitting it to a new vehicle must not need the training checkpoints. The new file is
    ``src``'s graph, then ``shield`` applied to its action (a stricter shield after a
    looser one removes what the stricter one alone would, or more); its contract and
    metadata are ``src``'s, with the added shield under ``forestsim.shield_outer``.
    """
    import onnx
    import onnx.compose
    import torch

    from flightd.contract import PolicyContract as Contract

    m1 = onnx.load(str(src))
    meta = {p.key: p.value for p in m1.metadata_props}
    contract = Contract.from_metadata(meta)
    world = WorldConfig.from_dict(json.loads(meta["forestsim.world"]))
    n_obs = contract.n_beams + (2 if contract.obs_extra == "body_velocity_xy" else 0)
    inner_out = contract.action_output
    # the source graph also hands its observation on, under a name of its own
    m1.graph.node.append(onnx.helper.make_node("Identity", [contract.obs_input], ["obs_pass"]))
    m1.graph.output.append(onnx.helper.make_tensor_value_info(
        "obs_pass", onnx.TensorProto.FLOAT, ["batch", n_obs]))
    module = shield_module(None, shield, contract.n_beams, world.sensor.range_max_m / 2,
                           world.drone.max_speed_m_s, world.observe_velocity)
    tmp = Path(out).with_suffix(".shield.onnx")
    torch.onnx.export(
        module, (torch.zeros(1, n_obs), torch.zeros(1, 2)), str(tmp),
        input_names=["obs_in", "action_in"], output_names=["action_out"],
        dynamic_axes={"obs_in": {0: "batch"}, "action_in": {0: "batch"},
                      "action_out": {0: "batch"}}, opset_version=17, dynamo=False)
    m2 = onnx.load(str(tmp))
    tmp.unlink()
    m2.ir_version = m1.ir_version
    merged = onnx.compose.merge_models(
        m1, m2, io_map=[("obs_pass", "obs_in"), (inner_out, "action_in")],
        prefix2="outer/", outputs=["outer/action_out"])
    # the contract's output name for the outer shield's action
    for node in merged.graph.node:
        node.output[:] = [inner_out + "_inner" if o == inner_out else o for o in node.output]
        node.input[:] = [inner_out + "_inner" if i == inner_out else i for i in node.input]
    merged.graph.node.append(onnx.helper.make_node("Identity", ["outer/action_out"],
                                                   [inner_out]))
    del merged.graph.output[:]
    merged.graph.output.append(onnx.helper.make_tensor_value_info(
        inner_out, onnx.TensorProto.FLOAT, ["batch", 2]))
    meta["forestsim.shield_outer"] = json.dumps(shield.to_dict())
    meta["forestsim.reshielded_from"] = Path(src).name
    _save(merged, meta, out)
    return contract


def _save(proto: Any, meta: dict[str, str], out: str | Path) -> None:
    """Write ``proto`` with exactly ``meta`` as its metadata, after the checker."""
    import onnx

    del proto.metadata_props[:]
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    proto.producer_name = "forestsim"
    onnx.checker.check_model(proto)
    onnx.save(proto, str(out))
