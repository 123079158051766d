"""``forestsim imitate``: DAgger from the privileged expert into the PPO actor.

Read top to bottom:

1. Build the same SB3 PPO model ``forestsim train`` builds (the paper's networks), so
   the student *is* a PPO policy: ``forestsim train --set init_from=...`` fine-tunes it
   and ``forestsim export`` exports it unchanged.
2. Each round, fly ``n_envs`` training forests; at every decision the expert
   (:mod:`forestsim.learn.expert`, which knows the trees) labels the state, and the drone flies
   the expert's command with probability ``beta`` (1 in round 0, halving each round) and
   the student's otherwise — DAgger, so the student learns to recover from its own
   mistakes, not just to imitate perfect flights.
3. Fit the actor's mean to all labels so far (mean squared error), a few epochs.
4. Evaluate on held-out forests after every round; keep the best as ``best.zip``, log it
   to ``evals.jsonl`` and redraw ``learning_curve.png`` (:mod:`forestsim.learn.curve`).

A status line on stderr (:mod:`forestsim.learn.progress`, ``progress_bar`` of the training
configuration) counts the decisions flown, all rounds together.

The world is the training configuration's, so with ``configs/ppo.yaml``'s default
``world.shield`` the flown commands pass the velocity shield and the export carries it;
``--set world.shield=null`` trains without it (as forest_v2's members were).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import yaml

from forestsim.learn.train import TrainConfig, git_commit
from forestsim.runs import pad_for_model


@dataclass
class ImitationConfig:
    """Every DAgger hyper-parameter, one line each (``--imitation key=value`` overrides)."""

    rounds: int = 6  # DAgger rounds
    decisions_per_round: int = 60_000  # expert-labelled decisions flown per round
    n_envs: int = 64  # forests flown in parallel
    epochs: int = 6  # passes over all labels so far, per round
    batch_size: int = 512  # minibatch size of the fit
    learning_rate: float = 1e-3  # Adam step size
    beta_decay: float = 0.5  # the expert's share of the flying, × this each round
    expert_horizon_s: float = 1.5  # the expert's look-ahead
    expert_margin_m: float = 0.15  # the expert's clearance margin to trunks
    expert_models_vehicle: bool = True  # the expert's rollouts model the flown vehicle (lag)
    expert_plan: bool = False  # follow each forest's cost-to-go map: better pilot, worse teacher
    expert_stall_m: float = 0.0  # > 0 with expert_plan: the map decides only where it stalls
    eval_episodes: int = 100  # held-out forests after each round
    seed: int = 7  # training forests and network initialisation
    init_from: str | None = None  # an earlier student's weights: a .zip, or P.onnx#MEMBER
    action_noise: float = 0.0  # Gaussian noise on the flown command: visit more states
    beta_start: float = 1.0  # the expert's share of the flying in round 0


def imitate(train_cfg: TrainConfig, icfg: ImitationConfig, run_dir: str | Path) -> Path:
    import torch
    from stable_baselines3 import PPO

    from forestsim.evaluate import evaluate
    from forestsim.learn.curve import write_learning_curve
    from forestsim.learn.env import TRAIN_DOMAIN, env_observation
    from forestsim.learn.expert import Planner, expert_actions
    from forestsim.learn.progress import Progress
    from forestsim.learn.train import actor_parameters, policy_class, policy_kwargs
    from forestsim.learn.vecenv import ForestVecEnv
    from forestsim.learn.warmstart import is_onnx_spec, load_onnx_actor
    from forestsim.sim.world import RUNNING

    torch.set_num_threads(train_cfg.torch_threads)
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    world_cfg = train_cfg.world_config()
    (run / "config.yaml").write_text(yaml.safe_dump(
        {"train": asdict(train_cfg), "imitation": asdict(icfg), "commit": git_commit(),
         "started": time.time()}, sort_keys=False))

    venv = ForestVecEnv(icfg.n_envs, world_cfg, seed=icfg.seed)
    model = PPO(policy_class(train_cfg), venv, device="cpu", seed=icfg.seed,
                policy_kwargs=policy_kwargs(train_cfg))
    pol = model.policy
    if is_onnx_spec(icfg.init_from):
        load_onnx_actor(pol, icfg.init_from)
    elif icfg.init_from:
        pol.load_state_dict(PPO.load(icfg.init_from, device="cpu").policy.state_dict())
    opt = torch.optim.Adam(actor_parameters(pol), lr=icfg.learning_rate)

    def action_mean(x):
        return pol.action_net(pol.mlp_extractor.forward_actor(pol.pi_features_extractor(x)))

    def student(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            mean = action_mean(torch.as_tensor(obs, dtype=torch.float32))
        return np.clip(mean.numpy(), -1.0, 1.0)

    world = venv.world
    planner = Planner() if icfg.expert_plan else None
    rng = np.random.default_rng(icfg.seed)
    episode = np.zeros(icfg.n_envs, dtype=np.int64)

    def reset(i: int) -> None:
        world.reset_env(i, np.random.SeedSequence([TRAIN_DOMAIN, icfg.seed, 1, i,
                                                   int(episode[i])]))
        episode[i] += 1

    for i in range(icfg.n_envs):
        reset(i)
    data_obs: list[np.ndarray] = []
    data_act: list[np.ndarray] = []
    best = -1.0
    t0 = time.time()
    per_round = -(-icfg.decisions_per_round // icfg.n_envs) * icfg.n_envs  # whole batches
    progress = Progress(icfg.rounds * per_round, label=run.name,
                        enabled=train_cfg.progress_bar)
    ret = np.zeros(icfg.n_envs)
    for rnd in range(icfg.rounds):
        beta = icfg.beta_start * icfg.beta_decay ** rnd
        steps = 0
        outcomes: list[int] = []
        returns: list[float] = []
        progress.set_stage(f"round {rnd + 1}/{icfg.rounds}: flying")
        while steps < icfg.decisions_per_round:
            obs = env_observation(world)
            label = expert_actions(world, horizon_s=icfg.expert_horizon_s,
                                   margin_m=icfg.expert_margin_m, planner=planner,
                                   model_vehicle=icfg.expert_models_vehicle,
                                   stall_m=icfg.expert_stall_m)
            data_obs.append(obs.copy())
            data_act.append(label.astype(np.float32))
            use_expert = rng.random(icfg.n_envs) < beta
            a = np.where(use_expert[:, None], label, student(obs)) if beta < 1 else label
            a = a + rng.normal(0.0, icfg.action_noise, a.shape) if icfg.action_noise else a
            ret += world.step(a)[1]
            steps += icfg.n_envs
            for i in np.nonzero(world.outcome != RUNNING)[0]:
                outcomes.append(int(world.outcome[i]))
                returns.append(float(ret[i]))
                ret[i] = 0.0
                reset(i)
            progress.update(rnd * per_round + steps)
        progress.set_stage(f"round {rnd + 1}/{icfg.rounds}: fitting")
        X = torch.as_tensor(np.concatenate(data_obs))
        Y = torch.as_tensor(np.concatenate(data_act))
        n = len(X)
        for _ in range(icfg.epochs):
            perm = torch.randperm(n)
            for k in range(0, n, icfg.batch_size):
                j = perm[k:k + icfg.batch_size]
                loss = torch.nn.functional.mse_loss(action_mean(X[j]), Y[j])
                opt.zero_grad()
                loss.backward()
                opt.step()
        model.save(str(run / "latest.zip"))

        def det(o: np.ndarray) -> np.ndarray:
            return student(pad_for_model(model, o))

        progress.set_stage(f"round {rnd + 1}/{icfg.rounds}: evaluating")
        res = evaluate(det, world_cfg, episodes=icfg.eval_episodes, seed=train_cfg.eval_seed)
        res.update(round=rnd, beta=beta, samples=n, loss=float(loss.item()),
                   wall_s=time.time() - t0,
                   flown_collisions=outcomes.count(2), flown_episodes=len(outcomes),
                   train_return=float(np.mean(returns)) if returns else None)
        with open(run / "evals.jsonl", "a") as f:
            f.write(json.dumps(res) + "\n")
        if res["success_rate"] >= best:
            best = res["success_rate"]
            model.save(str(run / "best.zip"))
            (run / "best.json").write_text(json.dumps(res))
        write_learning_curve(run)
        progress.evaluated(n, res["success_rate"])
        progress.message(f"[dagger] round {rnd}: beta {beta:.3f}, {n} labels, "
                         f"loss {loss.item():.4f}, held-out success {res['success_rate']:.3f} "
                         f"(48 m {res['success_rate_48m']:.3f})")
    progress.close()
    return run
