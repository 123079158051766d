"""The Gymnasium environment over :class:`forestsim.sim.world.BatchWorld`:
``gymnasium.make("forestsim/Forest-v0", config=...)`` — one world, Gymnasium API, no
stable-baselines3 needed (its batched ``VecEnv`` is :class:`forestsim.learn.vecenv.ForestVecEnv`).

Seeds: every forest is drawn from a ``SeedSequence`` whose first word names its domain
(:data:`TRAIN_DOMAIN` for training, :data:`EVAL_DOMAIN` for evaluation), so evaluation
forests never share a seed with a training forest.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from forestsim.sim.config import WorldConfig
from forestsim.sim.world import OUTCOMES, BatchWorld

TRAIN_DOMAIN = 0x7EA1
EVAL_DOMAIN = 0xE7A1
ENV_ID = "forestsim/Forest-v0"


def as_config(config: WorldConfig | dict | None) -> WorldConfig:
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
    """Fly a drone through a random forest along +x, from one 2D LiDAR scan per decision.

    ## Action Space
    ``Box(-1, 1, (2,), float32)``: the requested body velocity (forward, left) as a fraction
    of ``drone.max_speed_m_s``; values outside [-1, 1] are clipped, and a request longer
    than 1 is scaled down to the speed limit.

    ## Observation Space
    ``Box(-1, 1, (n,), float32)``: one value per LiDAR beam (``sensor.samples_per_rev``,
    360 by default), the range mapped linearly from 0 m → -1 to ``sensor.range_max_m`` →
    +1 (what :func:`flightd.perception.scan_to_observation` gives the daemon); with
    ``observe_velocity`` two more values, the body velocity / max speed. With
    ``critic_state`` (training only) the space widens to [-2, 2] and carries the critic's
    privileged state after them.

    ## Rewards
    Summed every physics step (``drone.dt_s``, 20 ms): ``reward_speed`` × vx (tripled by
    ``reward_backward_factor`` when vx < 0), ``reward_off_centre`` × |y|,
    ``reward_near_tree`` when the body is within ``near_tree_m`` of a trunk (with
    ``near_tree_graded`` scaled by ``1 − clearance / near_tree_m``), and
    ``reward_collision`` once on a collision (all in ``task``).

    ## Episode End
    Terminated on a collision, on reaching ``task.goal_x_m`` (success), or on leaving the
    corridor (|y| > ``corridor_half_width_m`` or x < ``x_min_m``); truncated after
    ``task.max_time_s``. ``info["outcome"]`` names which.

    ## Arguments
    ``config``: a :class:`forestsim.sim.config.WorldConfig`, or a dict for
    :meth:`WorldConfig.from_dict`, or None for the defaults. ``render_mode``:
    ``"rgb_array"`` or None. ``reset(options={"forest_seed": s})`` flies a chosen forest.
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: WorldConfig | dict | None = None, render_mode: str | None = None):
        self.cfg = as_config(config)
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
        from forestsim.sim.render import render_frame

        return render_frame(self.world, 0, np.array(self._path))
