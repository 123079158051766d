"""Gymnasium environment and SB3 vector environment over :class:`forestsim.world.BatchWorld`.

* ``gymnasium.make("forestsim/Forest-v0", config=...)`` — one world, Gymnasium API.
* :class:`ForestVecEnv` — an SB3 ``VecEnv`` stepping N worlds in one numpy batch, with
  auto-reset (``terminal_observation`` and ``TimeLimit.truncated`` in ``infos`` as SB3
  expects) and per-episode ``episode`` stats like ``VecMonitor``.

Seeds: every forest is drawn from a ``SeedSequence`` whose first word names its domain
(:data:`TRAIN_DOMAIN` for training, :data:`EVAL_DOMAIN` for evaluation), so evaluation
forests never share a seed with a training forest.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from forestsim.config import WorldConfig
from forestsim.world import OUTCOMES, RUNNING, BatchWorld

TRAIN_DOMAIN = 0x7EA1
EVAL_DOMAIN = 0xE7A1
ENV_ID = "forestsim/Forest-v0"


def _as_config(config: WorldConfig | dict | None) -> WorldConfig:
    if config is None:
        return WorldConfig()
    if isinstance(config, dict):
        return WorldConfig.from_dict(config)
    return config


def observation_space(world: BatchWorld) -> spaces.Box:
    n = world.obs_size + (world.N_CRITIC if world.cfg.critic_state else 0)
    return spaces.Box(-2.0 if world.cfg.critic_state else -1.0,
                      2.0 if world.cfg.critic_state else 1.0, (n,), dtype=np.float32)


def env_observation(world: BatchWorld, obs: np.ndarray | None = None) -> np.ndarray:
    """What the learner sees: the actor's observation (``obs`` when the caller already has
    it, as ``BatchWorld.step`` returns it), plus the critic's state if enabled."""
    obs = world.observation() if obs is None else obs
    if world.cfg.critic_state:
        obs = np.concatenate([obs, world.critic_state()], axis=1)
    return obs


ACTION_SPACE = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)


def episode_info(world: BatchWorld, i: int) -> dict[str, Any]:
    return {
        "outcome": OUTCOMES[int(world.outcome[i])],
        "x": float(world.pos[i, 0]),
        "y": float(world.pos[i, 1]),
        "time_s": float(world.steps[i] * world.cfg.drone.dt_s),
        "path_m": float(world.path_m[i]),
        "min_clearance_m": float(world.min_clearance[i]),
        "crossed_30m": bool(world.crossed_30[i]),
    }


class ForestEnv(gym.Env):
    """One forest world. ``reset(options={"forest_seed": s})`` flies a chosen forest."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: WorldConfig | dict | None = None, render_mode: str | None = None):
        self.cfg = _as_config(config)
        self.world = BatchWorld(self.cfg, 1)
        self.observation_space = observation_space(self.world)
        self.action_space = ACTION_SPACE
        self.render_mode = render_mode
        self._path: list[tuple[float, float]] = []

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        forest_seed = (options or {}).get("forest_seed")
        if forest_seed is None:
            forest_seed = int(self.np_random.integers(2**63))
        self.world.reset_env(0, np.random.SeedSequence([TRAIN_DOMAIN, int(forest_seed)]))
        self._path = [(0.0, 0.0)]
        return env_observation(self.world)[0], episode_info(self.world, 0)

    def step(self, action):
        _, rew, term, trunc = self.world.step(np.asarray(action, dtype=np.float64)[None])
        obs = env_observation(self.world)
        self._path.append((float(self.world.pos[0, 0]), float(self.world.pos[0, 1])))
        return obs[0], float(rew[0]), bool(term[0]), bool(trunc[0]), episode_info(self.world, 0)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from forestsim.render import render_frame

        return render_frame(self.world, 0, np.array(self._path))


class ForestVecEnv(VecEnv):
    """N worlds in one batch, SB3 ``VecEnv`` API, auto-reset."""

    def __init__(self, n_envs: int, config: WorldConfig | dict | None = None, seed: int = 0,
                 threads: bool = False):
        self.cfg = _as_config(config)
        self.world = BatchWorld(self.cfg, n_envs, threads=threads)
        self.render_mode = None
        super().__init__(n_envs, observation_space(self.world), ACTION_SPACE)
        self._seed = int(seed)
        self._episode = np.zeros(n_envs, dtype=np.int64)
        self._ret = np.zeros(n_envs)
        self._len = np.zeros(n_envs, dtype=np.int64)
        self._actions: np.ndarray | None = None
        self.render_mode = None

    def _new_forests(self, idx) -> None:
        seeds = []
        for i in idx:
            seeds.append(np.random.SeedSequence([TRAIN_DOMAIN, self._seed, int(i),
                                                 int(self._episode[i])]))
            self._episode[i] += 1
            self._ret[i] = 0.0
            self._len[i] = 0
        self.world.reset_envs(idx, seeds)

    def seed(self, seed: int | None = None):
        if seed is not None:
            self._seed = int(seed)
            self._episode[:] = 0
        return [self._seed] * self.num_envs

    def reset(self):
        self._new_forests(np.arange(self.num_envs))
        return env_observation(self.world)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        assert self._actions is not None, "step_async first"
        obs, rew, term, trunc = self.world.step(self._actions)
        obs = env_observation(self.world, obs)
        self._ret += rew
        self._len += 1
        done = term | trunc
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        finished = np.nonzero(done)[0]
        for i in finished:
            info = episode_info(self.world, i)
            info["terminal_observation"] = obs[i].copy()
            info["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
            info["episode"] = {"r": float(self._ret[i]), "l": int(self._len[i]), "t": 0.0}
            info["is_success"] = info["outcome"] == "success"
            infos[i] = info
        if len(finished):  # new episodes: their first revolutions and observations in one pass
            self._new_forests(finished)
            obs[finished] = env_observation(self.world)[finished]
        assert (self.world.outcome == RUNNING).all()
        return obs, rew.astype(np.float32), done, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name, indices=None):
        return [getattr(self, attr_name)] * len(self._idx(indices))

    def set_attr(self, attr_name, value, indices=None):
        setattr(self, attr_name, value)

    def env_method(self, method_name, *args, indices=None, **kwargs):
        return [getattr(self, method_name)(*args, **kwargs) for _ in self._idx(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._idx(indices))

    def _idx(self, indices):
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return list(indices)
