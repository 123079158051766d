"""``init_from=P.onnx#MEMBER``: a student starts from an actor inside a shipped ONNX policy —
exactly its weights, by index or name, and a mismatch is one line naming it."""

from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import numpy_helper

from forestsim.learn.train import TrainConfig, policy_class, policy_kwargs
from forestsim.learn.vecenv import ForestVecEnv
from forestsim.learn.warmstart import is_onnx_spec, load_onnx_actor

POLICY = str(Path(__file__).resolve().parents[1] / "policies" / "forest_v2.onnx")
WORLD = ["world.observe_velocity=true", "world.critic_state=true", "world.shield=null"]


def _student(sets):
    from stable_baselines3 import PPO

    cfg = TrainConfig.load(None, sets)
    venv = ForestVecEnv(2, cfg.world_config(), seed=0)
    return PPO(policy_class(cfg), venv, device="cpu", policy_kwargs=policy_kwargs(cfg)).policy


def _member_forward(k: int, x: np.ndarray) -> np.ndarray:
    w = {t.name: numpy_helper.to_array(t) for t in onnx.load(POLICY).graph.initializer}
    p = f"actor.actors.{k}."
    # the members share one mask (stored once, as actors.0's)
    h = x * w["actor.actors.0.features.mask"]
    h = np.maximum(h @ w[p + "body.0.weight"].T + w[p + "body.0.bias"], 0)
    h = np.maximum(h @ w[p + "body.2.weight"].T + w[p + "body.2.bias"], 0)
    return h @ w[p + "head.weight"].T + w[p + "head.bias"]


@pytest.mark.parametrize("member, k", [("4", 4), ("q1", 4), ("dagger_c", 0)])
def test_the_student_acts_as_the_member_it_was_started_from(member, k):
    pol = _student(WORLD)
    assert load_onnx_actor(pol, f"{POLICY}#{member}").endswith(f"#{member}")
    x = np.random.default_rng(1).uniform(-1, 1, (16, 365)).astype(np.float32)
    with torch.no_grad():
        got = pol.action_net(pol.mlp_extractor.forward_actor(
            pol.pi_features_extractor(torch.as_tensor(x)))).numpy()
    np.testing.assert_allclose(got, _member_forward(k, x), rtol=1e-5, atol=1e-5)


def test_mismatches_are_one_line_each(tmp_path):
    pol = _student(WORLD)
    with pytest.raises(ValueError, match=r"ensemble of 6 actors .*name one with #INDEX"):
        load_onnx_actor(pol, POLICY)
    with pytest.raises(ValueError, match="no member 'nope'"):
        load_onnx_actor(pol, POLICY + "#nope")
    with pytest.raises(ValueError, match="no member #9"):
        load_onnx_actor(pol, POLICY + "#9")
    with pytest.raises(FileNotFoundError, match="not found"):
        load_onnx_actor(pol, str(tmp_path / "x.onnx#1"))
    # a student without the velocity input and critic state takes 360 inputs, not 365
    with pytest.raises(ValueError, match=r"\(128, 365\) in .* the student's is \(128, 360\)"):
        load_onnx_actor(_student(["world.shield=null"]), POLICY + "#1")


def test_only_onnx_specs_take_this_path():
    assert is_onnx_spec("a/b.onnx#3") and is_onnx_spec("p.onnx")
    assert not is_onnx_spec("runs/x/best.zip") and not is_onnx_spec(None)


def test_a_shipped_ensembles_members_written_out_export_back_to_the_same_policy(tmp_path):
    import json
    import subprocess
    import sys

    import onnxruntime as ort

    from forestsim.learn.members import extract_member, main
    from forestsim.runs import onnx_metadata

    names = json.loads(onnx_metadata(POLICY)["forestsim.ensemble"])
    zips = [str(extract_member(f"{POLICY}#{n}", tmp_path / n) / "best.zip") for n in names]
    out = tmp_path / "again.onnx"
    res = subprocess.run([sys.executable, "-m", "forestsim.cli", "export", *zips, "--out",
                          str(out), "--shield"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    x = np.random.default_rng(0).uniform(-1, 1, (256, 362)).astype(np.float32)
    a = ort.InferenceSession(POLICY).run(None, {"obs": x})[0]
    b = ort.InferenceSession(str(out)).run(None, {"obs": x})[0]
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert json.loads(onnx_metadata(str(out))["forestsim.ensemble"]) == names
    assert json.loads((tmp_path / names[0] / "best.json").read_text())["samples"] == 0
    assert main([f"{POLICY}#nope", "--out", str(tmp_path / "x")]) == 2


def test_export_world_of_records_the_reference_policys_world_not_the_runs(tmp_path):
    import json

    import yaml

    from forestsim.cli import main
    from forestsim.learn.members import extract_member
    from forestsim.runs import onnx_metadata, world_for

    run = extract_member(f"{POLICY}#q1", tmp_path / "q1")
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    cfg["train"]["world"].setdefault("forest", {})["branch_prob"] = 0.2  # trained elsewhere
    (run / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    own, kept = tmp_path / "own.onnx", tmp_path / "kept.onnx"
    assert main(["export", str(run / "best.zip"), "--out", str(own), "--shield"]) == 0
    assert main(["export", str(run / "best.zip"), "--out", str(kept), "--shield",
                 "--world-of", POLICY]) == 0
    assert json.loads(onnx_metadata(str(own))["forestsim.world"])["forest"]["branch_prob"] == 0.2
    assert world_for(str(kept)) == world_for(POLICY) != world_for(str(own))
    assert main(["export", str(run / "best.zip"), "--out", str(kept),
                 "--world-of", str(tmp_path / "none.onnx")]) == 2
    assert main(["export", POLICY, "--out", str(kept), "--world-of", POLICY]) == 2


def test_export_world_changes_the_recorded_world_and_the_contract_with_it(tmp_path):
    import json

    from flightd.contract import PolicyContract
    from forestsim.cli import main
    from forestsim.learn.members import extract_member
    from forestsim.runs import onnx_metadata, world_for

    run = extract_member(f"{POLICY}#q1", tmp_path / "q1")
    out = tmp_path / "closed.onnx"
    assert main(["export", str(run / "best.zip"), "--out", str(out), "--shield",
                 "--world-of", POLICY, "--world", "close_gaps_m=0.6"]) == 0
    meta = onnx_metadata(str(out))
    assert PolicyContract.from_metadata(meta).close_gaps_m == 0.6
    assert json.loads(meta["forestsim.world"])["close_gaps_m"] == 0.6
    assert world_for(str(out)).close_gaps_m == 0.6 and world_for(POLICY).close_gaps_m == 0.0
    assert main(["export", POLICY, "--out", str(out), "--world", "close_gaps_m=0.6"]) == 2
    assert main(["export", str(run / "best.zip"), "--out", str(out),
                 "--world", "close_gaps_m=9"]) == 2
