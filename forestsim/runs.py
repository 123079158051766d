"""Policy files and run metadata: the world a policy was trained in, a run's saved config,
and the action function of an ONNX policy or an SB3 checkpoint.

An ONNX policy runs through the daemon's own :class:`flightd.policy.Policy`, so its
contract is checked here exactly as on the drone.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from flightd import overrides
from forestsim.sim.config import SensorConfig, WorldConfig

ActFn = Callable[[np.ndarray], np.ndarray]


def run_meta(checkpoint: str | Path) -> dict:
    """The ``config.yaml`` of the run a checkpoint belongs to (beside it, or one level up
    for ``checkpoints/step_N.zip``); empty when there is none."""
    ckpt = Path(checkpoint)
    for cfg_file in (ckpt.parent / "config.yaml", ckpt.parent.parent / "config.yaml"):
        if cfg_file.exists():
            import yaml

            return yaml.safe_load(cfg_file.read_text()) or {}
    return {}


def onnx_metadata(path: str | Path) -> dict[str, str]:
    """The custom metadata of an ONNX file; a file onnxruntime cannot load is a one-line
    ``ValueError``."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    try:
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own (Fail, InvalidProtobuf, ...)
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"{path}: not a loadable ONNX model ({first})") from None
    return dict(sess.get_modelmeta().custom_metadata_map)


def world_for(policy: str | None, items: Iterable[str] | None = None,
              clean_sensor: bool = False, *, flag: str = "--world",
              preset: str | dict | None = None) -> WorldConfig:
    """The world a policy was trained in (its ONNX metadata, or its run's ``config.yaml``),
    with a world preset (a name, a file, or its mapping; :mod:`forestsim.presets`) laid over
    it, then ``KEY=VALUE``
    overrides (``world.`` prefix optional); ``clean_sensor`` keeps only the beam count of
    the sensor."""
    world: dict = {}
    if policy and policy.endswith(".onnx") and Path(policy).exists():
        meta = onnx_metadata(policy)
        if "forestsim.world" in meta:
            world = json.loads(meta["forestsim.world"])
    elif policy and policy.endswith(".zip"):
        world = run_meta(policy).get("train", {}).get("world", {})
    if preset is not None:
        from forestsim.presets import apply_preset, load_preset

        world = apply_preset(world, load_preset(preset) if isinstance(preset, str) else preset)
    keyed = [i[len("world."):] if i.startswith("world.") else i for i in items or ()]
    if any(i.partition("=")[0].strip() == "estimate.preset" for i in keyed):
        # as with a preset file: the named estimate replaces the section, so the zeros a
        # policy's metadata spells out do not override it; the section's other keys in
        # ``items`` still apply on top
        world = {**world, "estimate": {}}
    wc = world_from_dict(overrides.apply_to_dict(world, keyed, flag=flag), flag=flag)
    if clean_sensor:
        wc = replace(wc, sensor=SensorConfig(samples_per_rev=wc.sensor.samples_per_rev))
    return wc


def world_from_dict(world: dict[str, Any], *, flag: str = "--set") -> WorldConfig:
    """``WorldConfig.from_dict`` whose errors are override errors (one line, the key named)."""
    try:
        return WorldConfig.from_dict(world)
    except (TypeError, ValueError) as e:
        raise overrides.OverrideError(f"{flag}: {e}") from None


def pad_for_model(model: Any, obs: np.ndarray) -> np.ndarray:
    """Actor observations → the model's input: zeros for critic-only inputs (the actor
    masks them out, so their value never matters for the action)."""
    n = int(model.observation_space.shape[0])
    if obs.shape[1] == n:
        return obs
    return np.concatenate([obs, np.zeros((len(obs), n - obs.shape[1]), obs.dtype)], axis=1)


def load_policy(path: str | Path) -> ActFn:
    """An action function ``obs (B, obs_size) -> raw actions (B, 2)`` for an ONNX policy
    (contract checked by :class:`flightd.policy.Policy`) or an SB3 ``.zip`` checkpoint."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"policy file not found: {p}")
    if p.suffix == ".onnx":
        from flightd.policy import Policy

        policy = Policy(p)  # PolicyError (a ValueError): one line naming what does not fit
        sess, c = policy.session, policy.contract
        rank = len(next(i for i in sess.get_inputs() if i.name == c.obs_input).shape)

        def act(obs: np.ndarray) -> np.ndarray:
            x = obs.astype(np.float32)
            if rank == 2:
                return sess.run([c.action_output], {c.obs_input: x})[0]
            return np.stack([sess.run([c.action_output], {c.obs_input: row})[0].reshape(-1)
                             for row in x])

        return act
    if p.suffix == ".zip":
        from stable_baselines3 import PPO

        model = PPO.load(str(p), device="cpu")

        def act_sb3(obs: np.ndarray) -> np.ndarray:
            a, _ = model.predict(pad_for_model(model, obs), deterministic=True)
            return np.clip(a, -1.0, 1.0)

        return act_sb3
    raise ValueError(f"unknown policy format {p.suffix!r}: expected .onnx or .zip")


__all__ = ["ActFn", "load_policy", "onnx_metadata", "pad_for_model", "run_meta",
           "world_for", "world_from_dict"]
