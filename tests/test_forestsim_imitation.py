"""The privileged expert and the DAgger tool chain."""

import json

import numpy as np
import onnx

from forestsim.learn.env import EVAL_DOMAIN
from forestsim.learn.expert import CANDIDATES, expert_actions
from forestsim.sim.config import WorldConfig
from forestsim.sim.world import COLLISION, RUNNING, BatchWorld


def test_expert_flies_forward_without_collisions():
    cfg = WorldConfig(action_repeat=5, observe_velocity=True)
    w = BatchWorld(cfg, 6)
    for i in range(6):
        w.reset_env(i, np.random.SeedSequence([EVAL_DOMAIN, 11, i]))
    for _ in range(150):  # 15 s
        a = expert_actions(w)
        assert a.shape == (6, 2) and np.all(np.abs(a) <= 1.0)
        w.step(a)
    assert not np.any(w.outcome == COLLISION)
    assert np.all(w.pos[:, 0] > 5.0)  # and it makes progress


def test_expert_stops_or_turns_for_a_trunk_dead_ahead():
    cfg = WorldConfig(action_repeat=5)
    w = BatchWorld(cfg, 1)
    w.reset_env(0, 3)
    w.vel[0] = (1.0, 0.0)
    w.near_r[0] = 0.0
    w.near_xy[0] = 1e6
    w.near_xy[0, 0] = (1.2, 0.0)  # a trunk 1.2 m ahead of a drone flying at 1 m/s
    w.near_r[0, 0] = 0.4
    a = expert_actions(w)[0]
    assert not (a[0] > 0.9 and abs(a[1]) < 0.1)  # not "full speed straight on"
    assert any(np.allclose(a, c) for c in CANDIDATES)


def test_dagger_round_trip_writes_a_student_that_exports(tmp_path):
    from forestsim.learn.export import export_onnx, max_abs_difference
    from forestsim.learn.imitation import ImitationConfig, imitate
    from forestsim.learn.train import DEFAULT_CONFIG, TrainConfig

    tc = TrainConfig.load(DEFAULT_CONFIG, ["world.observe_velocity=true",
                                           "world.critic_state=true"])
    run = imitate(tc, ImitationConfig(rounds=2, decisions_per_round=512, n_envs=8, epochs=2,
                                      eval_episodes=4), tmp_path / "im")
    rows = [json.loads(x) for x in (run / "evals.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [0, 1]
    assert rows[1]["loss"] < 1.0 and rows[1]["samples"] == 2 * 512
    assert all(r["flown_episodes"] == 0 or r["train_return"] is not None for r in rows)
    assert (run / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    c = export_onnx(run / "best.zip", tmp_path / "s.onnx", tc.world_config())
    assert c.obs_extra == "body_velocity_xy"
    assert max_abs_difference(run / "best.zip", tmp_path / "s.onnx") <= 1e-5
    assert c.training_steps == 2 * 512  # a DAgger student counts its labelled decisions
    # an ensemble of two students is one ONNX file whose action is their mean
    import onnxruntime as ort

    members = [run / "best.zip", run / "latest.zip"]
    c2 = export_onnx(members, tmp_path / "e.onnx", tc.world_config())
    assert c2.training_steps == 2 * 2 * 512
    meta = {m.key: m.value for m in onnx.load(str(tmp_path / "e.onnx")).metadata_props}
    assert json.loads(meta["forestsim.ensemble"]) == [run.name, f"{run.name}:latest"]
    assert max_abs_difference(members, tmp_path / "e.onnx") <= 1e-5
    obs = np.random.default_rng(0).uniform(-1, 1, (8, 362)).astype(np.float32)
    one = ort.InferenceSession(str(tmp_path / "s.onnx")).run(None, {"obs": obs})[0]
    both = ort.InferenceSession(str(tmp_path / "e.onnx")).run(None, {"obs": obs})[0]
    export_onnx(run / "latest.zip", tmp_path / "l.onnx", tc.world_config())
    other = ort.InferenceSession(str(tmp_path / "l.onnx")).run(None, {"obs": obs})[0]
    np.testing.assert_allclose(both, (one + other) / 2, atol=1e-5)
    assert RUNNING == 0


def test_with_obstacle_shapes_the_expert_knows_every_circle_its_look_ahead_reaches():
    from forestsim.learn.expert import obstacles_within
    from forestsim.sim.config import WorldConfig

    cfg = WorldConfig.from_dict({"forest": {"shrubs_per_cell": [3, 3], "branch_prob": 0.5,
                                            "trunk_irregularity": 0.2}})
    w = BatchWorld(cfg, 3)
    w.reset_envs(np.arange(3), [1, 2, 3])
    for _ in range(10):
        w.step(np.tile([0.5, 0.0], (3, 1)))
    xy, r = obstacles_within(w, 6.0)
    for i in range(3):
        fx, fr = w.forest_of(i)
        near = np.hypot(fx[:, 0] - w.pos[i, 0], fx[:, 1] - w.pos[i, 1]) - fr < 6.0
        got = {(round(a, 9), round(b, 9), round(c, 9)) for (a, b), c in zip(xy[i], r[i]) if c > 0}
        want = {(round(a, 9), round(b, 9), round(c, 9)) for (a, b), c in zip(fx[near], fr[near])}
        assert got == want and len(want) > 16  # more than the 16 nearest
