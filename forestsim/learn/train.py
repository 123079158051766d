"""``forestsim train``: PPO (stable-baselines3) on the batched forest, read top to bottom.

All hyper-parameters live in :class:`TrainConfig`; a YAML file (``configs/ppo.yaml``)
and ``--set key=value`` overrides change them. The networks default to the paper's:
policy [128, 128], value [256, 256], ReLU, separate.

The agent decides once per LiDAR revolution (``world.action_repeat = 5`` physics steps
of 20 ms = 10 Hz), as the daemon does: the observation only changes per revolution.

A run directory holds ``config.yaml``, ``checkpoints/step_<n>.zip``, ``latest.zip``,
``best.zip`` (by held-out success rate), ``evals.jsonl`` (one line per evaluation),
``learning_curve.png`` (drawn from it, :mod:`forestsim.learn.curve`) and ``vecnormalize.pkl``;
``--resume DIR`` continues from ``latest.zip``. A status line on stderr
(:mod:`forestsim.learn.progress`) shows how far it is.

The same seed and config give the same evaluations, run after run (the evaluation log's
``wall_s`` aside): SB3's ``seed`` seeds Python, numpy and torch, the training forests are
drawn from ``seed``, the held-out ones from ``eval_seed``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from flightd import overrides
from forestsim.runs import pad_for_model, world_from_dict
from forestsim.sim.config import WorldConfig

DEFAULT_CONFIG = Path(__file__).parents[1] / "configs" / "ppo.yaml"


@dataclass
class TrainConfig:
    """Every training hyper-parameter, one line each (``configs/ppo.yaml`` sets the shipped
    run's values; ``--set key=value`` overrides any)."""

    total_timesteps: int = 3_000_000  # agent decisions (10 Hz), all envs together
    n_envs: int = 32  # forests flown in parallel (one numpy batch)
    n_steps: int = 128  # decisions per env per PPO update
    batch_size: int = 512  # minibatch size of the PPO update
    n_epochs: int = 10  # passes over each rollout
    learning_rate: float = 3e-4  # Adam step size
    gamma: float = 0.99  # discount per decision
    gae_lambda: float = 0.95  # GAE bias/variance trade-off
    clip_range: float = 0.2  # PPO's ratio clip
    ent_coef: float = 0.0  # entropy bonus
    vf_coef: float = 0.5  # value-loss weight
    max_grad_norm: float = 0.5  # gradient-norm clip
    log_std_init: float = -0.5  # initial log σ of the Gaussian policy
    # [start, end] log σ, linear over the run (null: learned); a learned σ collapses
    # (σ ≈ 0.06 measured) because the speed reward saturates, after which PPO's updates
    # overshoot (approx_kl ≈ 0.9)
    log_std_schedule: list[float] | None = None
    target_kl: float | None = None  # stop an update's epochs early past this KL
    init_from: str | None = None  # another model's weights: a .zip, or an actor P.onnx#MEMBER
    # [vx, vy] in [-1, 1]: a fresh actor's mean action starts here (its last layer's bias)
    # instead of at rest — a prior, not a teacher: zero-mean exploration at rest earns the
    # backward penalty and learns to hover before it ever meets a tree
    init_action: list[float] | None = None
    # the action mean through tanh, inside the box (forestsim.learn.networks.bound_mean);
    # unbounded it drifts past the box, where clipping hides every sample's effect
    bounded_mean: bool = False
    # > 0: pull the actor's mean action towards init_from's on every minibatch's states,
    # this × mean squared distance added to PPO's loss (forestsim.learn.anchor); 0: off
    anchor_coef: float = 0.0
    actor_freeze_steps: int = 0  # train only the critic this long, so it cannot wreck the actor
    use_sde: bool = False  # generalised state-dependent exploration (smooth, consistent noise)
    sde_sample_freq: int = -1  # resample the exploration matrix every n steps (-1: per rollout)
    pi_layers: list[int] = field(default_factory=lambda: [128, 128])  # policy MLP (the paper's)
    vf_layers: list[int] = field(default_factory=lambda: [256, 256])  # value MLP (the paper's)
    activation: str = "relu"  # "relu" or "tanh"
    # "mlp" (the paper's), "cnn" (circular conv over the beams) or "proximity" (the MLP
    # also gets each beam's max(0, 1 − r / proximity_reach_m): forestsim.learn.networks)
    features: str = "mlp"
    proximity_reach_m: float = 4.0  # features "proximity": beams nearer than this count
    normalize_reward: bool = True  # VecNormalize on rewards only; observations stay raw
    seed: int = 1  # training forests and network initialisation
    torch_threads: int = 1  # torch's intra-op threads
    sim_threads: bool = False  # the simulator's world loop on numba's threads too
    eval_every: int = 250_000  # decisions between held-out evaluations
    eval_episodes: int = 100  # held-out forests per evaluation
    eval_seed: int = 12345  # the evaluation forests' seed
    checkpoint_every: int = 250_000  # decisions between checkpoints/step_<n>.zip
    tensorboard: bool = False  # write TensorBoard logs to RUN/tb
    progress_bar: bool = True  # the status line on stderr (forestsim.learn.progress)
    world: dict[str, Any] = field(default_factory=dict)  # WorldConfig.from_dict overrides

    def world_config(self) -> WorldConfig:
        return WorldConfig.from_dict(self.world)

    @classmethod
    def load(cls, path: str | Path | None = None,
             items: list[str] | None = None) -> TrainConfig:
        """A YAML file's config (unknown keys refused by name), then ``KEY=VALUE`` overrides."""
        data: dict[str, Any] = {}
        if path is not None:
            text = Path(path).read_text()
            data = yaml.safe_load(text) or {}
            if not isinstance(data, dict):
                raise ValueError(f"{path}: top level must be a mapping")
        names = [f.name for f in fields(cls)]
        unknown = [k for k in data if k not in names]
        if unknown:
            raise ValueError(f"{path}: unknown key {unknown[0]}; known: {', '.join(names)}")
        return cls(**data).with_overrides(items)

    def with_preset(self, name: str) -> TrainConfig:
        """This configuration with a world preset (:mod:`forestsim.presets`) over its world."""
        from forestsim.presets import apply_preset, load_preset

        return replace(self, world=apply_preset(self.world, load_preset(name)))

    def with_overrides(self, items: list[str] | None, flag: str = "--set") -> TrainConfig:
        """``key=value`` (YAML value); ``world.task.goal_x_m=48`` reaches into the world,
        whose keys are checked at once."""
        cfg = overrides.apply_to_dataclass(self, items, flag=flag, what="training parameter",
                                           nested=("world",))
        world_from_dict(cfg.world, flag=flag)
        return cfg


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, cwd=Path(__file__).parent, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def policy_class(cfg: TrainConfig) -> Any:
    """SB3's MlpPolicy, or the asymmetric actor-critic when the critic gets extra state."""
    if cfg.world_config().critic_state:
        from forestsim.learn.networks import AsymmetricActorCriticPolicy

        return AsymmetricActorCriticPolicy
    if cfg.bounded_mean:
        from forestsim.learn.networks import BoundedMeanPolicy

        return BoundedMeanPolicy
    return "MlpPolicy"


def policy_kwargs(cfg: TrainConfig) -> dict[str, Any]:
    import torch

    act = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh}[cfg.activation]
    kw: dict[str, Any] = {
        "net_arch": {"pi": list(cfg.pi_layers), "vf": list(cfg.vf_layers)},
        "activation_fn": act, "log_std_init": cfg.log_std_init,
    }
    world = cfg.world_config()
    proximity = {"n_beams": 360, "half_range_m": world.sensor.range_max_m / 2.0,
                 "reach_m": cfg.proximity_reach_m}
    if world.critic_state:
        from forestsim.sim.world import BatchWorld

        if cfg.features not in ("mlp", "proximity"):
            raise ValueError("critic_state needs features='mlp' or 'proximity'")
        kw["n_privileged"] = BatchWorld.N_CRITIC
        kw["bounded_mean"] = cfg.bounded_mean
        if cfg.features == "proximity":
            kw["proximity"] = proximity
    elif cfg.features == "proximity":
        from forestsim.learn.networks import Proximity

        kw["features_extractor_class"] = Proximity
        kw["features_extractor_kwargs"] = proximity
    if cfg.features == "cnn":
        from forestsim.learn.networks import ScanCNN

        kw["features_extractor_class"] = ScanCNN
        kw["features_extractor_kwargs"] = {"n_beams": 360}
    elif cfg.features not in ("mlp", "proximity"):
        raise ValueError(f"features must be 'mlp', 'cnn' or 'proximity', got {cfg.features!r}")
    return kw


def actor_parameters(policy: Any) -> list[Any]:
    """The weights that make the action mean (policy MLP and action head)."""
    return list(policy.mlp_extractor.policy_net.parameters()) + list(
        policy.action_net.parameters())


def train(cfg: TrainConfig, run_dir: str | Path, resume: bool = False) -> Path:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    from forestsim.evaluate import evaluate
    from forestsim.learn.curve import decisions, read_evals, write_learning_curve
    from forestsim.learn.progress import Progress
    from forestsim.learn.vecenv import ForestVecEnv

    torch.set_num_threads(cfg.torch_threads)
    world_cfg = cfg.world_config()
    run = Path(run_dir)
    meta = {"train": asdict(cfg), "commit": git_commit(), "started": time.time()}

    venv = ForestVecEnv(cfg.n_envs, world_cfg, seed=cfg.seed, threads=cfg.sim_threads)
    if resume and (run / "vecnormalize.pkl").exists():
        venv = VecNormalize.load(str(run / "vecnormalize.pkl"), venv)
    elif cfg.normalize_reward:
        venv = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=cfg.gamma)

    if resume:
        model = PPO.load(str(run / "latest.zip"), env=venv, device="cpu")
    else:
        model = PPO(
            policy_class(cfg), venv, n_steps=cfg.n_steps, batch_size=cfg.batch_size,
            n_epochs=cfg.n_epochs, learning_rate=cfg.learning_rate, gamma=cfg.gamma,
            gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_range, ent_coef=cfg.ent_coef,
            vf_coef=cfg.vf_coef, max_grad_norm=cfg.max_grad_norm, seed=cfg.seed,
            use_sde=cfg.use_sde, sde_sample_freq=cfg.sde_sample_freq, target_kl=cfg.target_kl,
            device="cpu", verbose=0,
            tensorboard_log=str(run / "tb") if cfg.tensorboard else None,
            policy_kwargs=policy_kwargs(cfg),
        )

    if cfg.init_action is not None and not resume:
        if cfg.init_from:
            raise ValueError("init_action and init_from both set the actor: choose one")
        if len(cfg.init_action) != 2 or not all(-1.0 <= float(v) <= 1.0
                                                for v in cfg.init_action):
            raise ValueError(f"init_action must be [vx, vy] in [-1, 1], not {cfg.init_action!r}")
        bias = torch.tensor(cfg.init_action, dtype=torch.float32)
        head = model.policy.action_net
        if cfg.bounded_mean:  # tanh(bias) is the mean: ±1 is out of its reach
            head, bias = head[0], torch.atanh(bias.clamp(-0.999, 0.999))
        with torch.no_grad():
            head.bias.copy_(bias)
    if cfg.init_from and not resume:
        from forestsim.learn.warmstart import is_onnx_spec, load_onnx_actor

        if is_onnx_spec(cfg.init_from):  # the actor only: the critic starts afresh
            load_onnx_actor(model.policy, cfg.init_from)
        else:
            src = PPO.load(cfg.init_from, device="cpu")
            model.policy.load_state_dict(src.policy.state_dict())
        print(f"initialised from {cfg.init_from}", flush=True)
    if cfg.anchor_coef:  # the anchor is init_from's actor, also when a run is resumed
        if not cfg.init_from:
            raise ValueError("anchor_coef needs init_from: the actor it anchors to")
        from forestsim.learn.anchor import ActorAnchor, reference_actor

        ActorAnchor(model.policy, reference_actor(model.policy, cfg.init_from), cfg.anchor_coef)
    actor_params = actor_parameters(model.policy)
    # the run folder is made once the model is built, so a bad setting leaves none behind
    (run / "checkpoints").mkdir(parents=True, exist_ok=True)
    if not resume:
        (run / "config.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))

    class Periodic(BaseCallback):
        """Checkpoints and held-out evaluation; keeps ``best.zip``."""

        def __init__(self) -> None:
            super().__init__()
            every = cfg.checkpoint_every
            self.next_ckpt = (model.num_timesteps // every + 1) * every
            self.next_eval = (model.num_timesteps // cfg.eval_every + 1) * cfg.eval_every
            self.best = -1.0
            self.outcomes: list[str] = []
            self.progress = Progress(cfg.total_timesteps, model.num_timesteps, label=run.name,
                                     enabled=cfg.progress_bar)
            done = read_evals(run) if resume else []
            # a resumed run's wall time continues from its last evaluation's
            self.t0 = time.time() - (done[-1]["wall_s"] if done else 0.0)
            for row in done:
                self.progress.evaluated(decisions(row), row["success_rate"])
            best_file = run / "best.json"
            if best_file.exists():
                best = json.loads(best_file.read_text())
                self.best = best["success_rate"]
                self.progress.best = (decisions(best), self.best)

        def _on_rollout_start(self) -> None:
            frozen = model.num_timesteps < cfg.actor_freeze_steps
            for p in actor_params:
                p.requires_grad_(not frozen)
            if cfg.log_std_schedule is not None:
                lo, hi = cfg.log_std_schedule
                frac = min(1.0, model.num_timesteps / max(1, cfg.total_timesteps))
                log_std = model.policy.log_std
                log_std.requires_grad_(False)
                log_std.data.fill_(lo + (hi - lo) * frac)

        def _on_step(self) -> bool:
            if stop_requested:
                return False
            for info in self.locals["infos"]:
                if "outcome" in info:
                    self.outcomes.append(info["outcome"])
            n = self.num_timesteps
            self.progress.update(n)
            if n >= self.next_ckpt:
                self.next_ckpt += cfg.checkpoint_every
                self._save(run / "checkpoints" / f"step_{n}.zip")
            if n >= self.next_eval:
                self.next_eval += cfg.eval_every
                if n < cfg.total_timesteps:  # the last one follows the last update
                    self._evaluate(n)
            return True

        def _save(self, path: Path) -> None:
            # written aside, then renamed: a run killed mid-save keeps its last good checkpoint
            for target in (path, run / "latest.zip"):
                tmp = target.with_name(target.stem + ".partial.zip")
                model.save(str(tmp))
                os.replace(tmp, target)
            if isinstance(venv, VecNormalize):
                tmp = run / "vecnormalize.partial.pkl"
                venv.save(str(tmp))
                os.replace(tmp, run / "vecnormalize.pkl")

        def _evaluate(self, n: int) -> None:
            def act_fn(obs: np.ndarray) -> np.ndarray:
                a, _ = model.predict(pad_for_model(model, obs), deterministic=True)
                return np.clip(a, -1, 1)

            self.progress.set_stage(f"evaluating {cfg.eval_episodes} forests")
            res = evaluate(act_fn, world_cfg, episodes=cfg.eval_episodes, seed=cfg.eval_seed)
            recent = self.outcomes[-500:]
            returns = [e["r"] for e in model.ep_info_buffer or ()]  # SB3's last 100 episodes
            res.update(timesteps=n, wall_s=time.time() - self.t0,
                       train_success=(recent.count("success") / len(recent)) if recent else None,
                       train_return=float(np.mean(returns)) if returns else None)
            with open(run / "evals.jsonl", "a") as f:
                f.write(json.dumps(res) + "\n")
            if res["success_rate"] >= self.best:
                self.best = res["success_rate"]
                model.save(str(run / "best.zip"))
                (run / "best.json").write_text(json.dumps(res))
            write_learning_curve(run)
            self.progress.evaluated(n, res["success_rate"])
            self.progress.message(f"[eval] step {n}: success {res['success_rate']:.3f} "
                                  f"(48 m {res['success_rate_48m']:.3f}), "
                                  f"train {res['train_success']}")

    # Ctrl-C stops at the next step and saves latest.zip, so --resume works at any time;
    # a second Ctrl-C interrupts at once.
    stop_requested = False

    def on_sigint(signum: int, frame: Any) -> None:
        nonlocal stop_requested
        stop_requested = True
        signal.signal(signal.SIGINT, previous)

    cb = Periodic()
    remaining = max(0, cfg.total_timesteps - model.num_timesteps)
    print(f"training {run}: {remaining} steps (Ctrl-C saves latest.zip and stops)",
          file=sys.stderr, flush=True)
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, on_sigint) if main_thread else None
    try:
        model.learn(total_timesteps=remaining, callback=cb, reset_num_timesteps=not resume)
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, previous)
    cb._save(run / "latest.zip")
    if stop_requested:
        cb.progress.close()
        print(f"interrupted at step {model.num_timesteps}: saved {run / 'latest.zip'} "
              f"(continue with: forestsim train --resume {run})", file=sys.stderr, flush=True)
        raise KeyboardInterrupt
    cb._evaluate(model.num_timesteps)
    cb.progress.close()
    return run
