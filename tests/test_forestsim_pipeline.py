"""Smoke run of the whole training tool chain: train → export → evaluate (CLI)."""

import json
import subprocess
import sys

import numpy as np
import onnxruntime as ort
import pytest

from flightd.contract import PolicyContract
from flightd.policy import Policy
from forestsim.learn.export import max_abs_difference

TINY = [
    "total_timesteps=2048", "n_envs=4", "n_steps=128", "batch_size=256", "n_epochs=2",
    "eval_every=2048", "eval_episodes=4", "checkpoint_every=1024", "progress_bar=false",
    "world.task.goal_x_m=6", "world.task.max_time_s=20",
]


def run(*args, check=True):
    out = subprocess.run([sys.executable, "-m", "forestsim.cli", *args], capture_output=True,
                         text=True, timeout=600)
    if check:
        assert out.returncode == 0, out.stderr[-3000:]
    return out


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    sets = [a for s in [*TINY, "world.observe_velocity=true"] for a in ("--set", s)]
    run("train", "--run-dir", str(d), *sets)
    return d


def test_train_writes_checkpoints_evals_and_resumes(trained):
    assert (trained / "latest.zip").exists() and (trained / "best.zip").exists()
    assert list((trained / "checkpoints").glob("step_*.zip"))
    evals = [json.loads(line) for line in (trained / "evals.jsonl").read_text().splitlines()]
    assert evals and evals[-1]["episodes"] == 4
    # resume continues from latest.zip up to a larger budget
    run("train", "--resume", str(trained), "--set", "total_timesteps=3072")
    evals2 = (trained / "evals.jsonl").read_text().splitlines()
    assert json.loads(evals2[-1])["timesteps"] >= 3072


def test_export_matches_torch_and_carries_the_contract(trained, tmp_path):
    onnx_path = tmp_path / "p.onnx"
    run("export", str(trained / "best.zip"), "--out", str(onnx_path))
    assert max_abs_difference(trained / "best.zip", onnx_path) <= 1e-5
    meta = dict(ort.InferenceSession(str(onnx_path)).get_modelmeta().custom_metadata_map)
    c = PolicyContract.from_metadata(meta)
    assert c.n_beams == 360 and c.obs_extra == "body_velocity_xy"
    assert c.decision_rate_hz == 10.0 and c.training_steps >= 2048
    assert "forestsim.world" in meta
    # the daemon's runner accepts it and produces bounded actions
    p = Policy(onnx_path)
    a = p.act(np.zeros(360, np.float32), (0.5, 0.0))
    assert all(abs(x) <= c.action_scale_m_s for x in a)


def test_evaluate_json_is_deterministic_for_a_seed(trained, tmp_path):
    onnx_path = tmp_path / "p.onnx"
    run("export", str(trained / "best.zip"), "--out", str(onnx_path))
    args = ["evaluate", str(onnx_path), "--episodes", "6", "--seed", "3", "--json",
            "--goal", "6", "--world", "task.max_time_s=20"]
    a = json.loads(run(*args).stdout.strip().splitlines()[-1])
    b = json.loads(run(*args).stdout.strip().splitlines()[-1])
    assert a == b
    for key in ("episodes", "success", "collision", "out_of_bounds", "timeout", "success_rate",
                "ci95", "success_rate_48m", "mean_time_s", "mean_path_m"):
        assert key in a
    assert a["episodes"] == 6
    assert a["success"] + a["collision"] + a["out_of_bounds"] + a["timeout"] == 6
    lo, hi = a["ci95"]
    assert lo <= a["success_rate"] <= hi


def test_cli_errors_are_one_line_with_status_2(tmp_path):
    out = run("evaluate", str(tmp_path / "missing.onnx"), check=False)
    assert out.returncode == 2 and "not found" in out.stderr and "Traceback" not in out.stderr
    out = run("train", "--set", "no_such_key=1", check=False)
    assert out.returncode == 2 and "no_such_key" in out.stderr


def test_asymmetric_critic_actor_ignores_privileged_inputs(tmp_path):
    import torch
    from stable_baselines3 import PPO

    from forestsim.learn.export import actor_module, export_onnx
    from forestsim.learn.networks import AsymmetricActorCriticPolicy
    from forestsim.learn.vecenv import ForestVecEnv
    from forestsim.sim.config import WorldConfig

    world = WorldConfig(observe_velocity=True, critic_state=True, action_repeat=5)
    venv = ForestVecEnv(2, world, seed=0)
    assert venv.observation_space.shape == (365,)
    model = PPO(AsymmetricActorCriticPolicy, venv, n_steps=64, batch_size=64, n_epochs=1,
                device="cpu", policy_kwargs={"n_privileged": 3})
    model.learn(128)
    obs = torch.rand(5, 365) * 2 - 1
    other = obs.clone()
    other[:, -3:] = torch.rand(5, 3)
    pol = model.policy
    with torch.no_grad():
        a1 = pol.action_net(pol.mlp_extractor.forward_actor(pol.pi_features_extractor(obs)))
        a2 = pol.action_net(pol.mlp_extractor.forward_actor(pol.pi_features_extractor(other)))
        v1 = pol.predict_values(obs)
        v2 = pol.predict_values(other)
    torch.testing.assert_close(a1, a2)
    assert not torch.allclose(v1, v2)  # the critic does use them
    model.save(tmp_path / "m.zip")
    contract = export_onnx(tmp_path / "m.zip", tmp_path / "m.onnx", world)
    assert contract.obs_size == 362
    actor = actor_module(PPO.load(tmp_path / "m.zip", device="cpu"))
    assert actor(obs[:, :362]).shape == (5, 2)


def test_proximity_features_hand_computed():
    import gymnasium as gym
    import torch

    from forestsim.learn.networks import Proximity

    space = gym.spaces.Box(-2.0, 2.0, (4 + 2 + 1,))
    f = Proximity(space, n_beams=4, half_range_m=8.0, reach_m=4.0, n_privileged=1)
    # beams at 0.6 m, 2 m, 4 m and 16 m; two velocity inputs; one privileged input
    x = torch.tensor([[0.6 / 8 - 1, 2 / 8 - 1, 4 / 8 - 1, 1.0, 0.5, -0.5, 1.7]])
    out = f(x)
    assert out.shape == (1, 11) and f.features_dim == 11
    torch.testing.assert_close(out[0, :7], torch.tensor([*x[0, :6], 0.0]))  # privileged: 0
    torch.testing.assert_close(out[0, 7:], torch.tensor([0.85, 0.5, 0.0, 0.0]))
    with pytest.raises(ValueError, match="proximity reach"):
        Proximity(space, n_beams=4, reach_m=0.0)


@pytest.mark.parametrize("critic_state, bounded", [(False, True), (True, False)])
def test_a_proximity_run_exports_and_starts_at_its_initial_action(tmp_path, critic_state,
                                                                  bounded):
    import torch
    from stable_baselines3 import PPO

    from forestsim.learn.export import actor_module

    d = tmp_path / "run"
    sets = [a for s in [*TINY, "world.observe_velocity=true", "features=proximity",
                        f"world.critic_state={str(critic_state).lower()}", "n_epochs=1",
                        "total_timesteps=512", "eval_every=512", "learning_rate=1e-9",
                        "init_action=[0.6,-0.2]", "world.shield=null",
                        f"bounded_mean={str(bounded).lower()}"] for a in ("--set", s)]
    run("train", "--run-dir", str(d), *sets)
    model = PPO.load(d / "latest.zip", device="cpu")
    extractor = model.policy.pi_features_extractor
    assert type(extractor).__name__ == "Proximity"
    assert isinstance(model.policy.action_net, torch.nn.Sequential) == bounded
    actor = actor_module(model)
    obs = torch.rand(64, 362) * 2 - 1
    with torch.no_grad():
        mean = actor(obs).mean(0)
    # the last layer's weights start near 0 (SB3's gain 0.01): the mean action is its bias
    # (bounded: tanh of it)
    torch.testing.assert_close(mean, torch.tensor([0.6, -0.2]), atol=0.05, rtol=0)
    run("export", str(d / "latest.zip"), "--out", str(tmp_path / "p.onnx"))
    sess = ort.InferenceSession(str(tmp_path / "p.onnx"))
    name = sess.get_inputs()[0].name
    got = sess.run(None, {name: obs.numpy()})[0]
    np.testing.assert_allclose(got, actor(obs).detach().numpy(), atol=1e-5)


def test_init_action_is_checked():
    out = run("train", "--run-dir", "/nonexistent/x", "--set", "init_action=[2,0]",
              check=False)
    assert out.returncode == 2 and "init_action" in out.stderr


def test_a_bounded_mean_stays_inside_the_box():
    import gymnasium as gym
    import torch

    from forestsim.learn.networks import BoundedMeanPolicy

    space = gym.spaces.Box(-1.0, 1.0, (8,))
    pol = BoundedMeanPolicy(space, gym.spaces.Box(-1.0, 1.0, (2,)), lambda _: 3e-4)
    head = pol.action_net[0]
    with torch.no_grad():
        head.weight.fill_(10.0)  # far past the box unbounded
        assert (pol.get_distribution(torch.ones(4, 8)).distribution.mean <= 1.0).all()
        head.weight.zero_()
        head.bias.fill_(0.5)
        mean = pol.get_distribution(torch.ones(4, 8)).distribution.mean
    torch.testing.assert_close(mean, torch.full((4, 2), float(np.tanh(0.5))))


def test_the_scratch_config_is_the_unshielded_recipe_and_trains(tmp_path):
    from pathlib import Path

    from stable_baselines3 import PPO

    from forestsim.learn.train import TrainConfig

    path = Path(__file__).parents[1] / "forestsim" / "configs" / "ppo_scratch.yaml"
    cfg = TrainConfig.load(path)
    world = cfg.world_config()
    assert world.shield is None and world.critic_state and world.task.near_tree_graded
    assert cfg.features == "proximity" and cfg.init_action == [0.6, 0.0]
    assert cfg.pi_layers == [128, 128] and cfg.vf_layers == [256, 256]  # the paper's
    d = tmp_path / "run"
    sets = [a for s in [*TINY, "total_timesteps=512", "eval_every=512", "n_epochs=1"]
            for a in ("--set", s)]
    run("train", "--config", str(path), "--run-dir", str(d), *sets)
    model = PPO.load(d / "latest.zip", device="cpu")
    assert type(model.policy.pi_features_extractor).__name__ == "Proximity"
    assert (d / "evals.jsonl").read_text().count("\n") == 1
