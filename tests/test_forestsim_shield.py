"""forestsim.sim.shield: the velocity shield exported after the learned actor."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from forestsim.sim.shield import ShieldConfig, beam_units, shield_module, shield_numpy

CFG = ShieldConfig()
H = 8.0  # half range: obs = (r − 8) / 8


def obs_with(ranges: dict[int, float], velocity=(0.0, 0.0)) -> np.ndarray:
    """One observation: open space (16 m) except the given beams (index → metres)."""
    r = np.full(360, 16.0)
    for j, d in ranges.items():
        r[j] = d
    return np.concatenate([(r - H) / H, np.asarray(velocity)])[None].astype(np.float32)


def shield(obs, action, cfg=CFG):
    return shield_numpy(obs, np.asarray(action, dtype=np.float64)[None], cfg, 360, H, 1.0,
                        True)[0]


def allow(r: float, approach: float = 0.0, cfg=CFG) -> float:
    x = max(0.0, r - cfg.standoff_m - cfg.reaction_s * max(0.0, approach))
    return math.sqrt(2 * cfg.decel_m_s2 * x + 1e-4) - 0.01


def test_a_trunk_dead_ahead_caps_the_forward_command_at_the_braking_speed():
    o = obs_with({0: 0.8})
    out = shield(o, [1.0, 0.0])
    assert out[0] == pytest.approx(allow(0.8), abs=1e-6)
    assert abs(out[1]) < 1e-9


def test_sideways_and_backwards_commands_pass_a_trunk_ahead_untouched():
    o = obs_with({0: 0.8})
    assert np.allclose(shield(o, [0.0, 0.7]), [0.0, 0.7])
    assert np.allclose(shield(o, [-0.5, 0.2]), [-0.5, 0.2])


def test_far_and_behind_trunks_change_nothing():
    assert np.allclose(shield(obs_with({0: CFG.reach_m + 0.1}), [1.0, 0.0]), [1.0, 0.0])
    assert np.allclose(shield(obs_with({180: 0.5}), [1.0, 0.0]), [1.0, 0.0])


def test_a_diagonal_command_slides_along_a_trunk_instead_of_stopping():
    o = obs_with({0: 0.5})  # allow ≈ 0.44 m/s forward
    out = shield(o, [0.7, 0.7])
    assert out[0] == pytest.approx(allow(0.5), abs=1e-6)
    assert out[1] == pytest.approx(0.7)


def test_the_measured_approach_speed_brakes_earlier():
    calm = shield(obs_with({0: 1.0}, (0.0, 0.0)), [1.0, 0.0])[0]
    fast = shield(obs_with({0: 1.0}, (1.0, 0.0)), [1.0, 0.0])[0]
    assert calm == pytest.approx(allow(1.0), abs=1e-6)
    assert fast == pytest.approx(allow(1.0, 1.0), abs=1e-6)
    assert fast < calm - 0.2


def test_inside_the_standoff_it_only_allows_moving_away():
    o = obs_with({90: 0.25})  # a trunk to the left, closer than the standoff
    out = shield(o, [0.0, 1.0])
    assert abs(out[1]) < 1e-9
    assert np.allclose(shield(o, [0.0, -1.0]), [0.0, -1.0])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 16.0), min_size=360, max_size=360),
       st.tuples(st.floats(-1, 1), st.floats(-1, 1)), st.tuples(st.floats(-1, 1), st.floats(-1, 1)))
def test_never_lengthens_the_command_and_stays_in_the_box(ranges, action, velocity):
    o = np.concatenate([(np.array(ranges) - H) / H, velocity])[None]
    a = np.array(action, dtype=np.float64)
    out = shield(o, a)
    assert np.hypot(*out) <= np.hypot(*a) + 1e-12
    assert np.all(np.abs(out) <= 1.0 + 1e-12)


def test_torch_module_equals_the_numpy_reference():
    import torch

    class Fixed(torch.nn.Module):
        def forward(self, obs):
            return torch.tanh(obs[:, :2] * 3.0)  # any actor in [−1, 1]

    mod = shield_module(Fixed(), CFG, 360, H, 1.0, True)
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (128, 362)).astype(np.float32)
    obs[:, :360] = np.maximum(obs[:, :360], (CFG.standoff_m + 0.2 - H) / H)
    with torch.no_grad():
        got = mod(torch.from_numpy(obs)).numpy()
        act = Fixed()(torch.from_numpy(obs)).numpy()
    ref = shield_numpy(obs, act, CFG, 360, H, 1.0, True)
    np.testing.assert_allclose(got, ref, atol=1e-6)
    assert np.abs(got - act).max() > 0.1  # it did something


def test_exported_shielded_policy_matches_torch_and_records_its_parameters(tmp_path):
    import json

    import onnxruntime as ort
    from stable_baselines3 import PPO

    from forestsim.learn.export import export_onnx, max_abs_difference
    from forestsim.learn.vecenv import ForestVecEnv
    from forestsim.sim.config import WorldConfig
    from forestsim.sim.world import BatchWorld

    world = WorldConfig(action_repeat=5, observe_velocity=True)
    model = PPO("MlpPolicy", ForestVecEnv(2, world, seed=0), device="cpu", seed=0)
    model.save(str(tmp_path / "m.zip"))
    cfg = ShieldConfig(reaction_s=0.4)
    export_onnx(tmp_path / "m.zip", tmp_path / "s.onnx", world, shield=cfg)
    assert max_abs_difference(tmp_path / "m.zip", tmp_path / "s.onnx", shield=cfg,
                              world=world) <= 1e-5
    sess = ort.InferenceSession(str(tmp_path / "s.onnx"))
    meta = sess.get_modelmeta().custom_metadata_map
    assert json.loads(meta["forestsim.shield"])["reaction_s"] == 0.4
    # on observations of real simulated flights, the file equals actor + numpy shield
    w = BatchWorld(world, 8)
    for i in range(8):
        w.reset_env(i, i)
    plain = tmp_path / "p.onnx"
    export_onnx(tmp_path / "m.zip", plain, world)
    raw = ort.InferenceSession(str(plain))
    for _ in range(20):
        o = w.observation()
        got = sess.run(None, {"obs": o})[0]
        ref = shield_numpy(o, raw.run(None, {"obs": o})[0], cfg, 360, H, 1.0, True)
        np.testing.assert_allclose(got, ref, atol=1e-5)
        w.step(np.tile([1.0, 0.0], (8, 1)))


def test_beam_units_follow_the_body_ccw_convention():
    U = beam_units(360)
    assert np.allclose(U[0], [1, 0]) and np.allclose(U[90], [0, 1], atol=1e-12)


@pytest.mark.parametrize("vehicle", ["paper", "px4"])
def test_a_shielded_world_stops_short_of_a_trunk_the_agent_flies_straight_at(vehicle):
    from forestsim.sim.config import DroneConfig, WorldConfig
    from forestsim.sim.forest import PAD_XY
    from forestsim.sim.world import COLLISION, BatchWorld

    def fly(shield):
        cfg = WorldConfig(action_repeat=5, observe_velocity=True, shield=shield,
                          drone=DroneConfig(vehicle=vehicle, velocity_tau_s=0.3))
        w = BatchWorld(cfg, 1)
        w.reset_env(0, 0)
        w.tree_xy[0], w.tree_r[0] = PAD_XY, 0.0  # one trunk 4 m dead ahead
        ix, iy = w.grid.cell_of(np.array([4.0]), np.array([0.0]))
        c = int(ix[0] * w.grid.ny + iy[0])
        w.tree_xy[0, c, 0], w.tree_r[0, c, 0] = (4.0, 0.0), 0.3
        w._scan(np.array([0]))
        for _ in range(120):  # 12 s of "full speed ahead"
            w.step(np.array([[1.0, 0.0]]))
        return w

    assert fly(None).outcome[0] == COLLISION
    w = fly(CFG)
    assert w.outcome[0] != COLLISION
    assert w.min_clearance[0] > 0.0 and w.pos[0, 0] > 2.5  # it got close, then held off


def test_exporting_a_shielded_training_run_moves_the_shield_into_the_graph(tmp_path):
    import json

    import onnxruntime as ort
    from stable_baselines3 import PPO

    from forestsim.learn.export import export_onnx
    from forestsim.learn.vecenv import ForestVecEnv
    from forestsim.sim.config import WorldConfig

    world = WorldConfig(action_repeat=5, observe_velocity=True, shield=ShieldConfig())
    assert WorldConfig.from_dict(world.to_dict()) == world
    model = PPO("MlpPolicy", ForestVecEnv(2, world, seed=0), device="cpu", seed=0)
    model.save(str(tmp_path / "m.zip"))
    export_onnx(tmp_path / "m.zip", tmp_path / "s.onnx", world)
    meta = ort.InferenceSession(str(tmp_path / "s.onnx")).get_modelmeta().custom_metadata_map
    assert json.loads(meta["forestsim.shield"]) == ShieldConfig().to_dict()
    assert json.loads(meta["forestsim.world"])["shield"] is None  # not applied twice


def test_repulsion_backs_away_inside_the_standoff_at_gain_times_depth():
    cfg = ShieldConfig(repel_gain_per_s=4.0)
    o = obs_with({0: 0.25})  # a trunk dead ahead, 0.05 m inside the 0.3 m standoff
    out = shield(o, [0.0, 0.3], cfg)  # hovering forward, sliding left
    assert out[0] == pytest.approx(-4.0 * 0.05, abs=1e-6)  # backs away at 0.2 m/s
    assert out[1] == pytest.approx(0.3, abs=1e-6)  # across the trunk: untouched
    # off (the default): only the approach is refused, nothing backs away
    assert shield(o, [0.0, 0.3])[0] == pytest.approx(0.0, abs=1e-6)
    # outside the standoff the repulsion changes nothing
    far = obs_with({0: 0.8})
    assert shield(far, [1.0, 0.0], cfg)[0] == pytest.approx(allow(0.8, cfg=cfg), abs=1e-6)


def test_a_reshielded_onnx_policy_is_the_old_one_then_the_new_shield(tmp_path):
    import onnxruntime as ort

    from flightd.policy import Policy
    from forestsim.learn.export import reshield_onnx

    src = "policies/forest_v2.onnx"
    cfg = ShieldConfig(standoff_m=0.4, repel_gain_per_s=2.0)
    out = tmp_path / "reshielded.onnx"
    reshield_onnx(src, out, cfg)
    inner = ort.InferenceSession(src)
    outer = ort.InferenceSession(str(out))
    rng = np.random.default_rng(3)
    obs = rng.uniform(-1, 1, (128, 362)).astype(np.float32)
    obs[:, :360] = np.maximum(obs[:, :360], (0.6 - H) / H)  # away from near-tied beams
    obs[:8, :20] = (0.3 - H) / H  # some inside the new standoff
    want = shield_numpy(obs, inner.run(None, {"obs": obs})[0], cfg, 360, H, 1.0, True)
    got = outer.run(None, {"obs": obs})[0]
    assert np.abs(got - want).max() < 1e-5
    meta = outer.get_modelmeta().custom_metadata_map
    assert "forestsim.shield_outer" in meta and "flightd.n_beams" in meta
    Policy(out)  # the daemon loads it: same contract, same input and output names


def test_export_of_an_onnx_policy_appends_the_shield_and_bad_keys_are_one_line(tmp_path, capsys):
    from forestsim.cli import main

    out = tmp_path / "r.onnx"
    assert main(["export", "policies/forest_v2.onnx", "--out", str(out),
                 "--shield-set", "repel_gain_per_s=4.0"]) == 0
    import onnxruntime as ort

    meta = ort.InferenceSession(str(out)).get_modelmeta().custom_metadata_map
    assert '"repel_gain_per_s": 4.0' in meta["forestsim.shield_outer"]
    assert main(["export", "policies/forest_v2.onnx", "--out", str(out),
                 "--shield-set", "repel=4"]) == 2
    assert "--shield-set repel: unknown shield parameter" in capsys.readouterr().err
