"""The shipped policy: the file the drone flies, its contract, its card, and a guard
that it still flies the simulator (a small, fresh evaluation that can fail)."""

from pathlib import Path

import onnxruntime as ort
import pytest

from flightd.config import SHIPPED_POLICY
from flightd.contract import PolicyContract
from forestsim.evaluate import evaluate
from forestsim.runs import load_policy, world_for

POLICY = Path(__file__).resolve().parents[1] / "policies" / "forest_v2.onnx"


def test_the_daemon_ships_the_released_policy():
    assert POLICY.read_bytes() == SHIPPED_POLICY.read_bytes()


ALL = sorted(POLICY.parent.glob("*.onnx"))


@pytest.mark.parametrize("policy", ALL, ids=[p.stem for p in ALL])
def test_contract_describes_a_trained_forestsim_policy(policy):
    meta = dict(ort.InferenceSession(str(policy)).get_modelmeta().custom_metadata_map)
    c = PolicyContract.from_metadata(meta)
    c.check_against(n_beams=360, range_max_m=16.0, scan_rate_hz=10.0, max_speed_m_s=1.0)
    assert c.created_by == "forestsim" and c.training_steps > 0
    assert c.obs_extra == "body_velocity_xy" and c.decision_rate_hz == 10.0
    assert "forestsim.world" in meta and "forestsim.train" in meta


@pytest.mark.parametrize("policy", ALL, ids=[p.stem for p in ALL])
def test_model_card_carries_a_measured_table(policy):
    text = policy.with_suffix(".md").read_text()
    assert "<!-- eval:begin -->" in text and "<!-- eval:end -->" in text
    table = text.split("<!-- eval:begin -->")[1].split("<!-- eval:end -->")[0]
    assert "| 1000 |" in table and "success @30 m" in table


def test_it_still_flies_held_out_forests():
    act = load_policy(POLICY)
    res = evaluate(act, world_for(str(POLICY), [], False), episodes=40, seed=99)
    assert res["episodes"] == 40
    assert res["success_rate"] >= 0.8, res
