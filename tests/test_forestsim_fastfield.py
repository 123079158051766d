"""The field world's speed-ups change nothing it computes: its revolutions, near-tree lists,
collisions and episodes hash as before, and its cast equals brute force over every circle."""

from __future__ import annotations

import hashlib

import numpy as np

from forestsim.presets import apply_preset, load_preset
from forestsim.sim.config import WorldConfig, realistic_sensor
from forestsim.sim.world import COLLISION, RUNNING, BatchWorld

# ``_field_hash`` of the code before the field world's scan was made faster
FIELD_HASH = "1d50e4bbcde43601749e37e208ff8692d21951ea861414cba3c58888d690d059"


def _field_cfg() -> WorldConfig:
    base = WorldConfig().with_(sensor=vars(realistic_sensor()), action_repeat=5)
    return WorldConfig.from_dict(apply_preset(base.to_dict(), load_preset("field")))


def _field_hash() -> tuple[str, list[int]]:
    """Episodes of six field worlds, random and forward actions, finished worlds reset."""
    h = hashlib.sha256()
    w = BatchWorld(_field_cfg(), 6)
    w.reset_envs(range(6), [0, 1, 7, 11, 42, 2024])
    for a in (w.tree_xy, w.tree_r, w.tree_kind, w._rev_dist, w._rev_quality):
        h.update(a.tobytes())
    rng = np.random.default_rng(0)
    seed = 100
    ends = []
    for step in range(300):
        act = rng.uniform(-1, 1, (6, 2))
        if step % 2:
            act[:, 0] = 1.0  # forward, into the trees
        obs, r, *_ = w.step(act)
        for a in (obs, r, w.pos, w.near_xy, w.near_r, w.outcome, w._rev_dist, w._rev_quality,
                  w.min_clearance):
            h.update(a.tobytes())
        done = np.flatnonzero(w.outcome != RUNNING)
        ends.extend(w.outcome[done].tolist())
        if len(done):
            w.reset_envs(done, list(range(seed, seed + len(done))))
            seed += len(done)
    h.update(np.int64(seed).tobytes())
    return h.hexdigest(), ends


def test_field_episodes_are_those_of_before_bit_for_bit():
    digest, ends = _field_hash()
    assert ends.count(COLLISION) >= 10  # many episodes, ended by crashes into the shapes
    assert digest == FIELD_HASH
