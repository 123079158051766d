"""The policy contract that travels in the ONNX metadata."""

import json

import pytest

from flightd.contract import PREFIX, ContractError, PolicyContract


def test_round_trip_through_metadata_strings():
    c = PolicyContract(n_beams=180, training_commit="abc123", training_seed=7)
    meta = c.to_metadata()
    assert all(isinstance(k, str) and isinstance(v, str) for k, v in meta.items())
    assert PolicyContract.from_metadata(meta) == c


def test_missing_contract_names_the_key_and_the_fix():
    with pytest.raises(ContractError, match=r"flightd\.schema.*forestsim export"):
        PolicyContract.from_metadata({"producer": "someone"})


def test_malformed_values_are_each_named():
    meta = PolicyContract().to_metadata()
    meta[PREFIX + "n_beams"] = json.dumps("many")
    meta[PREFIX + "range_max_m"] = "{not json"
    del meta[PREFIX + "action_frame"]
    with pytest.raises(ContractError) as e:
        PolicyContract.from_metadata(meta)
    text = str(e.value)
    assert "flightd.n_beams" in text and "flightd.range_max_m" in text
    assert "flightd.action_frame" in text


def test_wrong_schema_is_refused():
    meta = PolicyContract().to_metadata()
    meta[PREFIX + "schema"] = json.dumps("flightd.policy/99")
    with pytest.raises(ContractError, match="schema"):
        PolicyContract.from_metadata(meta)


def test_check_against_names_each_mismatch():
    c = PolicyContract()
    c.check_against(n_beams=360, range_max_m=16.0, scan_rate_hz=10.0, max_speed_m_s=1.0)
    with pytest.raises(ContractError, match="expects 360 beams, perception gives 180"):
        c.check_against(n_beams=180)
    with pytest.raises(ContractError, match=r"range_max 16\.0 m, config says 12\.0 m"):
        c.check_against(range_max_m=12.0)
    with pytest.raises(ContractError, match=r"scans at 2\.0 Hz"):
        c.check_against(scan_rate_hz=2.0)


def test_unknown_action_frame_is_refused():
    c = PolicyContract(action_frame="body_frd")
    with pytest.raises(ContractError, match="body_frd"):
        c.check_against()
