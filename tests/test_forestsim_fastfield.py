"""The field world's faster scan changes nothing it computes: its revolutions, near-tree
lists, collisions and episodes hash as before, and its cast equals brute force over every
circle."""

from __future__ import annotations

import hashlib

import numpy as np

from forestsim.presets import apply_preset, load_preset
from forestsim.sim import kernel
from forestsim.sim.config import WorldConfig, realistic_sensor
from forestsim.sim.raycast import cast_brute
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


def test_the_field_cast_is_brute_force_over_every_circle():
    """Field worlds in flight: each revolution's exact ranges (before the ground) equal every
    beam cast against every circle of the forest."""
    cfg = _field_cfg().with_(sensor={"ground_returns": False, "tilt_from_acceleration": False},
                             forest={"terrain_grade": 0.0, "terrain_undulation_m": 0.0})
    w = BatchWorld(cfg, 8)
    w.reset_envs(range(8), list(range(8)))
    for _ in range(30):
        w.step(np.tile([0.6, 0.0], (8, 1)))
    p, s = w._params(), w._state()
    checked = 0
    for i in np.flatnonzero(w.outcome == RUNNING):
        _, exact, ux, uy, ox, oy, *_ = kernel.exact_revolution(i, p, s, int(s.rev_count[i]))
        xy, r = w.forest_of(i)
        brute = cast_brute(np.stack([ox, oy], axis=1)[None], np.arctan2(uy, ux)[None], xy[None],
                           r[None])[0]
        brute[brute > p.range_max] = np.inf
        assert np.isfinite(exact).sum() > 100
        np.testing.assert_allclose(exact, brute, rtol=0, atol=1e-9)
        checked += 1
    assert checked >= 3
