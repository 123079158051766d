"""The ONNX policy runner: real onnxruntime on small ONNX files built here with onnx.helper."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
from testlib import write_model

from flightd.config import SHIPPED_POLICY
from flightd.contract import PREFIX, PolicyContract
from flightd.perception import PerceptionConfig
from flightd.policy import Policy, PolicyError, PolicyFailure


def test_shipped_policy_loads_and_acts() -> None:
    p = Policy(SHIPPED_POLICY, PerceptionConfig())
    vel = (0.8, 0.0) if p.needs_velocity else None
    f, left = p.act(np.ones(360, dtype=np.float32), vel)  # all open: fly forward
    assert f > 0.5 and abs(left) < 0.25
    assert p.timing()["inference_ms_p50"] > 0


def test_a_policy_that_needs_the_velocity_refuses_to_guess(tmp_path: Path) -> None:
    c = PolicyContract(obs_extra="body_velocity_xy")
    path = write_model(tmp_path / "v.onnx", c, n_in=362)
    p = Policy(path, PerceptionConfig())
    assert p.needs_velocity
    with pytest.raises(PolicyFailure, match="body velocity"):
        p.act(np.zeros(360))
    with pytest.raises(PolicyFailure, match="body velocity"):
        p.act(np.zeros(360), (float("nan"), 0.0))
    f, left = p.act(np.zeros(360), (0.5, 0.0))
    assert np.isfinite(f) and np.isfinite(left)
    # and a 360-input model claiming the velocity input is refused at start-up
    bad = write_model(tmp_path / "bad.onnx", c)
    with pytest.raises(PolicyError, match="2 extra inputs"):
        Policy(bad, PerceptionConfig())


def test_action_is_clipped_and_scaled(tmp_path: Path) -> None:
    c = PolicyContract(action_scale_m_s=2.0)
    path = write_model(tmp_path / "p.onnx", c, bias=(10.0, -0.5), scale_out=3.0)
    f, left = Policy(path, PerceptionConfig()).act(np.zeros(360))
    assert f == pytest.approx(2.0)  # tanh(10)·3 → clipped to 1 → ×2 m/s
    assert left == pytest.approx(np.clip(np.tanh(-0.5) * 3, -1, 1) * 2.0, rel=1e-5)


def test_beam_mismatch_is_refused_naming_it(tmp_path: Path) -> None:
    path = write_model(tmp_path / "p180.onnx", PolicyContract(n_beams=180))
    with pytest.raises(PolicyError, match="policy expects 180 beams, perception gives 360"):
        Policy(path, PerceptionConfig(n_beams=360))
    assert Policy(path, PerceptionConfig(n_beams=180)).contract.n_beams == 180


def test_range_mismatch_is_refused(tmp_path: Path) -> None:
    path = write_model(tmp_path / "p.onnx", PolicyContract())
    with pytest.raises(PolicyError, match=r"range_max 16\.0 m, config says 12\.0 m"):
        Policy(path, PerceptionConfig(range_max_m=12.0))
    with pytest.raises(PolicyError, match=r"range_min 0\.15 m, config says 0\.3 m"):
        Policy(path, PerceptionConfig(range_min_m=0.3))


def test_missing_contract_is_refused(tmp_path: Path) -> None:
    path = write_model(tmp_path / "bare.onnx", None)
    with pytest.raises(PolicyError, match="no flightd contract"):
        Policy(path, PerceptionConfig())


def test_malformed_contract_names_the_keys(tmp_path: Path) -> None:
    meta = PolicyContract().to_metadata()
    meta[PREFIX + "n_beams"] = '"many"'
    del meta[PREFIX + "range_max_m"]
    path = write_model(tmp_path / "bad.onnx", None, meta=meta)
    with pytest.raises(PolicyError) as e:
        Policy(path, PerceptionConfig())
    assert "flightd.n_beams" in str(e.value) and "flightd.range_max_m" in str(e.value)


def test_contract_that_lies_about_the_input_shape(tmp_path: Path) -> None:
    path = write_model(tmp_path / "lie.onnx", PolicyContract(n_beams=360), n_in=180)
    with pytest.raises(PolicyError, match="shape"):
        Policy(path, PerceptionConfig())


def test_nan_output_raises_policy_failure(tmp_path: Path) -> None:
    path = write_model(tmp_path / "nan.onnx", PolicyContract(), add_nan=True)
    p = Policy(path, PerceptionConfig())
    with pytest.raises(PolicyFailure, match="not finite"):
        p.act(np.zeros(360))
    assert p.failures == 1


def test_wrong_observation_size_is_a_policy_failure(tmp_path: Path) -> None:
    p = Policy(write_model(tmp_path / "p.onnx", PolicyContract()), PerceptionConfig())
    with pytest.raises(PolicyFailure, match="inference failed"):
        p.act(np.zeros(100))


def test_not_a_model_and_missing_file(tmp_path: Path) -> None:
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a protobuf at all")
    with pytest.raises(PolicyError, match="not a loadable ONNX model"):
        Policy(junk)
    with pytest.raises(PolicyError, match="not found"):
        Policy(tmp_path / "nope.onnx")


def test_placeholder_tool_writes_a_loadable_reflex_policy(tmp_path: Path) -> None:
    """The placeholder tool (a hand-written reflex, for tests and bring-up) still works."""
    import subprocess
    import sys

    out = tmp_path / "p.onnx"
    repo = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, str(repo / "tools" / "make_placeholder_policy.py"), str(out)],
                   check=True, capture_output=True, timeout=60)
    p = Policy(out, PerceptionConfig())
    assert p.contract.created_by == "placeholder"
    f, _ = p.act(np.ones(360, dtype=np.float32))
    assert f > 0.5
    shipped = Policy(SHIPPED_POLICY, PerceptionConfig())
    assert shipped.contract.created_by == "forestsim"  # the drone flies the trained one


def test_the_shipped_policy_is_one_file_in_the_source_tree() -> None:
    """flightd/data/policy.onnx links policies/forest_v5.onnx (the wheel copies its bytes)."""
    repo = Path(__file__).resolve().parents[1]
    link = repo / "flightd" / "data" / "policy.onnx"
    assert link == SHIPPED_POLICY and link.is_symlink()
    assert link.resolve() == (repo / "policies" / "forest_v5.onnx").resolve()


def test_shipped_metadata_names_no_path() -> None:
    """The ONNX metadata of the shipped policies carries no file paths of the training machine."""
    for path in sorted((Path(__file__).resolve().parents[1] / "policies").glob("*.onnx")):
        meta = {p.key: p.value for p in onnx.load(str(path), load_external_data=False)
                .metadata_props}
        meta.pop("flightd.schema")  # "flightd.policy/1": a schema name
        assert not [k for k, v in meta.items() if "/" in v], path.name
