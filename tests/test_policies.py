"""The shipped policy: the file the drone flies, its contract, its card, and a guard
that it still flies the simulator (a small, fresh evaluation that can fail)."""

import json
from pathlib import Path

import onnxruntime as ort
import pytest

from flightd.config import SHIPPED_POLICY
from flightd.contract import PolicyContract
from forestsim import modelcard
from forestsim.evaluate import evaluate
from forestsim.runs import load_policy, world_for

POLICY = Path(__file__).resolve().parents[1] / "policies" / "forest_v5.onnx"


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
    # the policy's worlds, each with both reference pilots (cards written before the PX4
    # fitted world was added have the four others)
    n = table.count("| shield only:")
    assert n in (len(modelcard.CONDITIONS) - 1, len(modelcard.CONDITIONS))
    assert table.count("| forward only:") == n
    assert "`--preset field`" in table
    assert f"{policy.stem} adds over shield-only: " in table and "not measured here" in table


def test_it_still_flies_held_out_forests():
    act = load_policy(POLICY)
    res = evaluate(act, world_for(str(POLICY), [], False), episodes=40, seed=99)
    assert res["episodes"] == 40
    assert res["success_rate"] >= 0.8, res


def test_the_card_writer_puts_the_reference_pilots_beside_the_policy(tmp_path, capsys):
    card = tmp_path / "card.md"
    original = POLICY.with_suffix(".md").read_text()
    card.write_text(original)
    assert modelcard.main([str(POLICY), "--episodes", "6", "--seed", "5",
                           "--card", str(card)]) == 0
    rows = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    text = card.read_text()
    assert text.split(modelcard.BEGIN)[0] == original.split(modelcard.BEGIN)[0]
    table = text.split(modelcard.BEGIN)[1].split(modelcard.END)[0]
    assert "--episodes 6 --seed 5" in table and "| 6 |" in table
    n = len(modelcard.CONDITIONS)
    assert n == 5 and any(c[4] == "field" for c in modelcard.CONDITIONS)
    assert any("estimate.preset=px4_matched" in c[3] for c in modelcard.CONDITIONS)
    assert [r.get("pilot") for r in rows] == [None] * n + ["shield"] * n + ["forward"] * n
    for r in rows[n:]:  # the same worlds as the policy's rows
        line = next(ln for ln in table.splitlines()
                    if ln.startswith(f"| {r['pilot']} only:") and f"| {r['label']} |" in ln)
        assert f"**{100 * r['success_rate']:.1f} %**" in line
    assert all(r["collision"] == 6 for r in rows[2 * n:])  # forward-only hits a trunk in each
    d30 = 100 * (rows[0]["success_rate"] - rows[n]["success_rate"])
    d48 = 100 * (rows[0]["success_rate_48m"] - rows[n]["success_rate_48m"])
    assert f"adds over shield-only: {d30:+.1f} points at 30 m, {d48:+.1f} at 48 m" in table
    for quoted in ("91 %", "52 %", "37 % / 64 %"):
        assert f"| {quoted} |" in table
