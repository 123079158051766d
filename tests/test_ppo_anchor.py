"""``anchor_coef``: PPO fine-tuning pulled towards the actor it started from
(forestsim.learn.anchor) — the pull is the documented loss, it acts on PPO's own minibatches,
and it keeps a fine-tuned actor nearer its start than plain PPO does."""

from pathlib import Path

import numpy as np
import pytest
import torch

from forestsim.learn.anchor import ActorAnchor, reference_actor
from forestsim.learn.train import TrainConfig, policy_class, policy_kwargs, train
from forestsim.learn.vecenv import ForestVecEnv

POLICY = str(Path(__file__).resolve().parents[1] / "policies" / "forest_v2.onnx")
WORLD = ["world.observe_velocity=true", "world.critic_state=true", "world.shield=null"]
TINY = ["n_envs=4", "n_steps=32", "batch_size=64", "n_epochs=4", "total_timesteps=512",
        "eval_every=100000", "eval_episodes=2", "checkpoint_every=100000",
        "progress_bar=false", "learning_rate=0.003", f"init_from={POLICY}#q1"]


def _model(sets):
    from stable_baselines3 import PPO

    cfg = TrainConfig.load(None, sets)
    venv = ForestVecEnv(2, cfg.world_config(), seed=0)
    return PPO(policy_class(cfg), venv, device="cpu", policy_kwargs=policy_kwargs(cfg))


def _means(policy, obs):
    with torch.no_grad():
        return policy.get_distribution(torch.as_tensor(obs)).distribution.mean.numpy()


def test_the_loss_is_coef_times_the_mean_squared_distance_of_the_mean_actions():
    model = _model(WORLD)
    ref = reference_actor(model.policy, f"{POLICY}#q1")
    anchor = ActorAnchor(model.policy, ref, 2.5)
    obs = np.random.default_rng(0).uniform(-1, 1, (8, 365)).astype(np.float32)
    want = 2.5 * ((_means(model.policy, obs) - _means(ref, obs)) ** 2).sum(1).mean()
    got = float(anchor.loss(model.policy, torch.as_tensor(obs)).detach())
    assert got == pytest.approx(want, rel=1e-5)
    assert want > 0  # a fresh actor is not the member
    assert not any(p.requires_grad for p in ref.parameters())


def test_an_anchored_fine_tune_stays_nearer_its_start_than_a_plain_one(tmp_path):
    from stable_baselines3 import PPO

    obs = np.random.default_rng(1).uniform(-1, 1, (256, 365)).astype(np.float32)
    start = reference_actor(_model(WORLD).policy, f"{POLICY}#q1")
    drift = {}
    for coef in (0.0, 50.0):
        cfg = TrainConfig.load(None, WORLD + TINY + [f"anchor_coef={coef}"])
        run = train(cfg, tmp_path / f"a{coef}")
        tuned = PPO.load(str(run / "latest.zip"), device="cpu").policy
        drift[coef] = float(np.abs(_means(tuned, obs) - _means(start, obs)).mean())
    assert drift[0.0] > 0
    assert drift[50.0] < 0.5 * drift[0.0]


def test_an_anchor_without_a_start_is_refused(tmp_path):
    cfg = TrainConfig.load(None, [*WORLD, "anchor_coef=1.0"])
    with pytest.raises(ValueError, match="anchor_coef needs init_from"):
        train(cfg, tmp_path / "r")
    assert not (tmp_path / "r").exists()


def test_the_shipped_fine_tune_flies_forest_v5s_world_on_the_px4_fitted_vehicle():
    from dataclasses import replace

    from forestsim.modelcard import PX4_FITTED
    from forestsim.runs import world_for

    root = Path(__file__).resolve().parents[1]
    cfg = TrainConfig.load(root / "forestsim" / "configs" / "finetune_px4.yaml")
    assert cfg.anchor_coef > 0 and cfg.init_from is None  # the user names the student
    got = cfg.world_config()
    fitted = world_for(str(root / "policies" / "forest_v5.onnx"), PX4_FITTED)
    # the same world but for what training adds: the shield in the loop, the critic's
    # state, and the reward
    assert got.shield is not None and got.critic_state
    assert replace(got, shield=fitted.shield, critic_state=fitted.critic_state,
                   task=fitted.task) == fitted
    assert got.task.reward_collision == -300.0 and got.task.near_tree_m == 0.5
