"""forestsim.evaluate's collision breakdown: what each deciding collision hit, and how fast."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from forestsim.evaluate import KIND_NAMES, evaluate
from forestsim.learn.env import EVAL_DOMAIN
from forestsim.sim.config import ForestConfig, WorldConfig
from forestsim.sim.world import COLLISION, RUNNING, BatchWorld


def forward(obs: np.ndarray) -> np.ndarray:
    return np.tile([1.0, 0.0], (len(obs), 1))


def test_the_paper_worlds_collisions_are_all_with_trunks_at_full_speed():
    res = evaluate(forward, WorldConfig(), episodes=12, seed=5)
    assert res["collision"] > 0
    assert res["collision_by_kind"] == {"trunk": res["collision"], "branch": 0, "shrub": 0}
    assert res["contact_speed_m_s_median"] > 0.9  # straight on at 1 m/s


def test_each_collision_is_put_down_to_the_circle_nearest_the_body():
    cfg = WorldConfig(forest=ForestConfig(branch_prob=1.0, branch_length_m=(0.8, 1.2),
                                          shrubs_per_cell=(4, 6)))
    res = evaluate(forward, cfg, episodes=16, seed=3)
    by = res["collision_by_kind"]
    assert sum(by.values()) == res["collision"] > 0 and set(by) == set(KIND_NAMES)
    # the same flights by hand (the evaluator flies every forest to 48 m)
    w = BatchWorld(replace(cfg, task=replace(cfg.task, goal_x_m=48.0)), 16)
    w.milestone_x_m = cfg.task.goal_x_m
    for i in range(16):
        w.reset_env(i, np.random.SeedSequence([EVAL_DOMAIN, 3, i]))
    while (w.outcome == RUNNING).any():
        w.step(forward(np.zeros((16, 1))))
    want = {k: 0 for k in KIND_NAMES}
    for i in np.flatnonzero((w.outcome == COLLISION) & ~w.crossed_30):
        xy, r = w.forest_of(i)
        bark = np.hypot(*(xy - w.pos[i]).T) - r
        want[KIND_NAMES[w.kinds_of(i)[np.argmin(bark)]]] += 1
    assert by == want
    assert by["branch"] + by["shrub"] > 0  # the shapes are met, not only trunks
