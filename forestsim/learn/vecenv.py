"""stable-baselines3's ``VecEnv`` over :class:`forestsim.sim.world.BatchWorld`: N worlds stepped
in one numpy batch, with auto-reset (``terminal_observation`` and ``TimeLimit.truncated``
in ``infos`` as SB3 expects) and per-episode ``episode`` stats like ``VecMonitor``."""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from forestsim.learn.env import (
    ACTION_SPACE,
    TRAIN_DOMAIN,
    as_config,
    env_observation,
    episode_info,
    observation_space,
)
from forestsim.sim.config import WorldConfig
from forestsim.sim.world import RUNNING, BatchWorld


class ForestVecEnv(VecEnv):
    """N worlds in one batch, SB3 ``VecEnv`` API, auto-reset."""

    def __init__(self, n_envs: int, config: WorldConfig | dict | None = None, seed: int = 0,
                 threads: bool = False):
        self.cfg = as_config(config)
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
