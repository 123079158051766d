"""forestsim.learn.env: Gymnasium registration and checkers, SB3 VecEnv conventions, seeding."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.vec_env import VecNormalize

import forestsim  # noqa: F401  (registers forestsim/Forest-v0)
from forestsim.learn.env import ENV_ID, TRAIN_DOMAIN, ForestEnv
from forestsim.learn.vecenv import ForestVecEnv
from forestsim.sim.config import WorldConfig, realistic_sensor
from forestsim.sim.world import BatchWorld

REALISTIC = WorldConfig().with_(sensor=vars(realistic_sensor()))


def test_gymnasium_make_after_import():
    env = gymnasium.make(ENV_ID)
    try:
        obs, info = env.reset(seed=0)
        assert obs.shape == (360,) and obs.dtype == np.float32
        assert env.observation_space.contains(obs)
        obs, rew, term, trunc, info = env.step(env.action_space.sample())
        assert isinstance(rew, float) and isinstance(term, bool) and isinstance(trunc, bool)
        assert info["outcome"] == "running"
    finally:
        env.close()


def test_gymnasium_make_needs_no_stable_baselines3():
    import subprocess
    import sys

    code = (
        "import sys, importlib.abc\n"
        "class Hide(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('stable_baselines3', 'torch'):\n"
        "            raise ModuleNotFoundError(name, name=name)\n"
        "sys.meta_path.insert(0, Hide())\n"
        "import gymnasium, forestsim\n"
        f"env = gymnasium.make({ENV_ID!r})\n"
        "obs, _ = env.reset(seed=0)\n"
        "print(obs.shape, env.step(env.action_space.sample())[4]['outcome'])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["(360,)", "running"]


def test_make_accepts_a_config_dict():
    env = gymnasium.make(ENV_ID, config={"task": {"goal_x_m": 48.0}, "action_repeat": 5})
    try:
        assert env.unwrapped.cfg.task.goal_x_m == 48.0
        assert env.unwrapped.cfg.action_repeat == 5
    finally:
        env.close()


def test_gymnasium_check_env():
    env = ForestEnv(REALISTIC)
    gym_check_env(env, skip_render_check=True)


def test_sb3_check_env():
    sb3_check_env(ForestEnv(REALISTIC), warn=True)


def test_same_seed_same_episode_different_seed_differs():
    def run(seed):
        env = ForestEnv(REALISTIC)
        obs, _ = env.reset(seed=seed)
        out, rews = [obs], []
        rng = np.random.default_rng(0)
        for _ in range(40):
            o, r, *_ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
            out.append(o)
            rews.append(r)
        return np.array(out), np.array(rews)

    a, ra = run(3)
    b, rb = run(3)
    c, _ = run(4)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ra, rb)
    assert not np.array_equal(a, c)


def test_forest_seed_option_picks_the_forest():
    env = ForestEnv()
    env.reset(options={"forest_seed": 17})
    t1 = env.world.forest_of(0)
    env.reset(seed=999, options={"forest_seed": 17})
    t2 = env.world.forest_of(0)
    np.testing.assert_array_equal(t1[0], t2[0])


def test_env_step_does_not_mutate_action():
    env = ForestEnv()
    env.reset(seed=0)
    a = np.array([0.5, 2.0], dtype=np.float32)
    for _ in range(3):
        env.step(a)
    np.testing.assert_array_equal(a, [0.5, 2.0])


# ----------------------------------------------------------------------------- VecEnv
def force_timeout(venv: ForestVecEnv, i: int) -> None:
    w = venv.world
    w.steps[i] = round(w.cfg.task.max_time_s / w.cfg.drone.dt_s) - 1


def test_vecenv_shapes_and_autoreset_on_timeout():
    venv = ForestVecEnv(3, seed=5)
    obs = venv.reset()
    assert obs.shape == (3, 360) and obs.dtype == np.float32
    force_timeout(venv, 1)
    obs, rew, done, infos = venv.step(np.zeros((3, 2), dtype=np.float32))
    assert rew.dtype == np.float32 and done.dtype == bool
    np.testing.assert_array_equal(done, [False, True, False])
    info = infos[1]
    assert info["TimeLimit.truncated"] is True
    assert info["outcome"] == "timeout"
    assert info["terminal_observation"].shape == (360,)
    assert info["episode"]["l"] == 1 and "r" in info["episode"]
    assert infos[0] == {} and infos[2] == {}
    # auto-reset: the returned obs is the first of the new episode (new forest, at start)
    assert venv.world.steps[1] == 0 and (venv.world.pos[1] == 0).all()
    np.testing.assert_array_equal(obs[1], venv.world.obs[1])
    venv.close()


def test_vecenv_collision_is_terminal_not_truncated():
    venv = ForestVecEnv(2, seed=0)
    venv.reset()
    w = venv.world
    xy, r = w.near_xy[0, 0].copy(), w.near_r[0, 0]
    w.pos[0] = xy - (r + w.cfg.drone.drone_radius_m - 0.05, 0.0)  # body overlaps the trunk
    _, rew, done, infos = venv.step(np.zeros((2, 2)))
    assert done[0] and not done[1]
    assert infos[0]["outcome"] == "collision"
    assert infos[0]["TimeLimit.truncated"] is False
    assert infos[0]["is_success"] is False
    assert rew[0] <= -1.5
    assert infos[0]["episode"]["r"] == pytest.approx(float(rew[0]), abs=1e-6)


def test_vecenv_episodes_depend_only_on_seed_env_index_and_episode():
    """Env 1's first and second forests are fixed by (seed, 1, episode), whatever the
    batch size and whatever the other envs do."""
    def forests(n_envs, other_action):
        v = ForestVecEnv(n_envs, seed=11)
        v.reset()
        first = v.world.forest_of(1)
        act = np.tile(other_action, (n_envs, 1)).astype(np.float32)
        act[1] = (0.0, 0.0)
        for _ in range(3):
            v.step(act)
        force_timeout(v, 1)
        v.step(act)
        second = v.world.forest_of(1)
        obs1 = v.world.obs[1].copy()
        return first, second, obs1

    a1, a2, ao = forests(2, (1.0, 0.0))
    b1, b2, bo = forests(5, (-1.0, 1.0))
    for x, y in ((a1, b1), (a2, b2)):
        np.testing.assert_array_equal(x[0], y[0])
        np.testing.assert_array_equal(x[1], y[1])
    np.testing.assert_array_equal(ao, bo)
    assert not np.array_equal(a1[1], a2[1])
    # and exactly the documented seed sequence
    w = BatchWorld(WorldConfig(), 1)
    w.reset_env(0, np.random.SeedSequence([TRAIN_DOMAIN, 11, 1, 1]))
    np.testing.assert_array_equal(w.forest_of(0)[0], a2[0])
    # a different VecEnv seed gives different forests
    v = ForestVecEnv(2, seed=12)
    v.reset()
    assert not np.array_equal(v.world.forest_of(1)[1], a1[1])


def test_vecenv_seed_method_restarts_the_episode_counter():
    v = ForestVecEnv(2, seed=0)
    v.seed(21)
    v.reset()
    a = v.world.forest_of(0)
    v.reset()
    assert not np.array_equal(v.world.forest_of(0)[1], a[1])
    v.seed(21)
    v.reset()
    np.testing.assert_array_equal(v.world.forest_of(0)[1], a[1])


def test_vecenv_works_under_sb3_wrappers():
    v = VecNormalize(ForestVecEnv(4, config=REALISTIC, seed=1))
    obs = v.reset()
    assert obs.shape == (4, 360)
    for _ in range(20):
        obs, rew, _, _ = v.step(np.random.default_rng(0).uniform(-1, 1, (4, 2)))
    assert np.isfinite(obs).all() and np.isfinite(rew).all()
    assert v.get_attr("render_mode") == [None] * 4
    assert v.env_is_wrapped(VecNormalize) == [False] * 4
    v.close()
