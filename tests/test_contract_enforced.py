"""Every field of the policy contract is checked against flightd, the sensor and the config,
or listed as informational; a refusal is one line naming the field, exit status 2."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from flightd.contract import INFORMATIONAL, ContractError, PolicyContract

#: fields that ``check_against`` itself checks, with a value that must be refused
BAD_FIELDS = {
    "beam_angle_convention": "sensor_cw",
    "beam0_deg": 1.0,
    "binning": "mean_per_bin",
    "invalid_fill": "zero",
    "obs_extra": "imu",
    "obs_offset_m": 7.0,
    "obs_scale_m": 7.0,
    "action_meaning": "body_acceleration_xy",
    "action_frame": "body_frd",
    "action_low": -2.0,
    "action_high": -1.0,
    "action_scale_m_s": 0.0,
    "decision_rate_hz": 50.0,
    "close_gaps_m": 3.0,
    "close_gaps_window_deg": 120.0,
}
#: fields compared with an argument of ``check_against`` (sensor or config), with a bad one
BAD_ARGUMENTS = {
    "n_beams": 180,
    "range_min_m": 0.3,
    "range_max_m": 12.0,
    "scan_rate_hz": 25.0,
    "max_acc_m_s2": 1.2,
    "close_gaps_m": 0.6,
    "close_gaps_window_deg": 30.0,
}
#: checked when the ONNX file is loaded (:mod:`flightd.policy`)
AT_LOAD = {"schema", "obs_input", "action_output"}


def test_every_field_is_checked_or_informational() -> None:
    names = {f.name for f in dataclasses.fields(PolicyContract)}
    assert names == set(BAD_FIELDS) | set(BAD_ARGUMENTS) | AT_LOAD | set(INFORMATIONAL)


@pytest.mark.parametrize("name", sorted(BAD_FIELDS))
def test_a_bad_field_is_refused_by_name(name: str) -> None:
    c = dataclasses.replace(PolicyContract(), **{name: BAD_FIELDS[name]})
    with pytest.raises(ContractError, match=f"{name}: "):
        c.check_against()


@pytest.mark.parametrize("name", sorted(BAD_ARGUMENTS))
def test_a_mismatch_with_sensor_or_config_is_refused_by_name(name: str) -> None:
    c = PolicyContract()
    c.check_against(**{name: getattr(c, name)})
    with pytest.raises(ContractError, match=f"{name}: "):
        c.check_against(**{name: BAD_ARGUMENTS[name]})


def _write(path: Path, contract: PolicyContract, n_out: int = 2) -> Path:
    """obs (batch, obs_size) → action (batch, n_out) = obs · 0."""
    w = np.zeros((contract.obs_size, n_out), dtype=np.float32)
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["obs", "W"], ["action"])], "g",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", contract.obs_size])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", n_out])],
        initializer=[numpy_helper.from_array(w, "W")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    helper.set_model_props(model, contract.to_metadata())
    onnx.save(model, str(path))
    return path


def _flightd(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flightd.cli", "--dry-run", "--quiet",
                           "--max-revolutions", "1", *args],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("how,words", [
    ("three_outputs", "action_output: output 'action' has shape ['batch', 3]"),
    ("decision_rate", "decision_rate_hz: policy decides at 50.0 Hz"),
    ("max_acc", "max_acc_m_s2: policy was trained with max_acc 0.6 m/s², config "
                "vehicle.max_acc_m_s2 says 1.2"),
    ("scan_rate", "scan_rate_hz: sensor scans at 30.0 Hz, policy was trained at 10.0 Hz"),
])
def test_the_daemon_refuses_in_one_line_with_exit_2(tmp_path: Path, how: str,
                                                    words: str) -> None:
    c, n_out, extra = PolicyContract(), 2, []
    if how == "three_outputs":
        n_out = 3
    elif how == "decision_rate":
        c = dataclasses.replace(c, decision_rate_hz=50.0)
    elif how == "max_acc":
        extra = ["--set", "vehicle.max_acc_m_s2=1.2"]
    else:
        extra = ["--set", "lidar.scan_rate_hz=30"]
    path = _write(tmp_path / "p.onnx", c, n_out)
    r = _flightd("--policy", str(path), *extra)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], r.stderr


def test_a_fitting_policy_written_on_the_fly_flies(tmp_path: Path) -> None:
    r = _flightd("--policy", str(_write(tmp_path / "p.onnx", PolicyContract())), "--json")
    assert r.returncode == 0, r.stderr


def test_the_acceleration_limit_is_the_policys_unless_the_config_names_one(tmp_path: Path):
    """``vehicle.max_acc_m_s2: null`` (the default): the supervisor ramps commands at the
    policy's trained limit; a config that names the same value is accepted, another refused."""
    from flightd.app import Pipeline
    from flightd.config import DEFAULT_MAX_ACC_M_S2, defaults
    from flightd.policy import Policy

    c = dataclasses.replace(PolicyContract(), max_acc_m_s2=1.5)
    path = _write(tmp_path / "p.onnx", c)
    cfg = defaults()
    assert cfg.vehicle.max_acc_m_s2 is None
    assert cfg.vehicle.acc_limit_m_s2 == DEFAULT_MAX_ACC_M_S2  # no policy: bridge mode
    pol = Policy(path, cfg.perception_config(), max_acc_m_s2=cfg.vehicle.max_acc_m_s2)
    p = Pipeline(cfg, pol)
    assert p.cfg.vehicle.max_acc_m_s2 == 1.5 and p.supervisor.cfg.vehicle.acc_limit_m_s2 == 1.5
    assert _flightd("--policy", str(path), "--set", "vehicle.max_acc_m_s2=1.5").returncode == 0
    r = _flightd("--policy", str(path), "--set", "vehicle.max_acc_m_s2=0.6")
    assert r.returncode == 2 and "max_acc_m_s2: policy was trained with max_acc 1.5" in r.stderr
