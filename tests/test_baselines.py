"""The reference pilots (``forestsim.baselines``): real ONNX files with the flightd contract,
flown through flightd's Policy, the daemon, and forestsim's own shield as the reference."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
from testlib import place_trees

from flightd.perception import PerceptionConfig
from flightd.policy import Policy
from forestsim.baselines import export_baseline, reference_shield
from forestsim.runs import load_policy, world_for
from forestsim.sim.shield import ShieldConfig, shield_numpy
from forestsim.sim.world import BatchWorld

ROOT = Path(__file__).resolve().parents[1]
V2 = ROOT / "policies" / "forest_v2.onnx"
SHIPPED = ROOT / "policies" / "forest_v5.onnx"  # the reference pilots' default reference
PPO = ROOT / "policies" / "forest_ppo_v1.onnx"


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("baselines")
    out = {}
    for name in ("forward", "shield"):
        out[name] = d / f"{name}.onnx"
        export_baseline(name, out[name])
    return out


def meta_of(path: Path) -> dict[str, str]:
    return dict(ort.InferenceSession(str(path)).get_modelmeta().custom_metadata_map)


@pytest.mark.parametrize("name", ["forward", "shield"])
def test_the_files_pass_flightds_contract_check(files, name):
    p = Policy(files[name], PerceptionConfig(), max_speed_m_s=1.0, scan_rate_hz=10.0,
               max_acc_m_s2=1.2)
    assert p.contract.obs_size == 362 and p.needs_velocity
    meta = meta_of(files[name])
    assert json.loads(meta["forestsim.baseline"]) == name
    assert json.loads(meta["forestsim.reference"]) == SHIPPED.name
    # the world it flies in is the shipped policy's, not the defaults: forest_v2's, seen
    # through the shipped policy's gap closing, its commands ramped at 1.2 m/s²
    v2 = world_for(str(V2))
    assert world_for(str(files[name])) == world_for(str(SHIPPED)) \
        == replace(v2, close_gaps_m=0.6, drone=replace(v2.drone, max_acc_m_s2=1.2))


def test_forward_only_asks_for_full_speed_ahead_on_any_observation(files):
    act = load_policy(files["forward"])
    rng = np.random.default_rng(3)
    obs = np.concatenate([rng.uniform(-1, 1, (64, 362)), np.full((1, 362), -1.0)])
    np.testing.assert_array_equal(act(obs), np.tile([1.0, 0.0], (65, 1)))
    # through the daemon's own call, in m/s: the contract's scale (1 m/s)
    assert Policy(files["forward"]).act(obs[0, :360], (0.3, -0.2)) == (1.0, 0.0)


def test_shield_only_is_forestsims_shield_on_a_trunk_ahead(files):
    world = world_for(str(V2), clean_sensor=True)
    w = BatchWorld(world, 1)
    w.reset_env(0, np.random.SeedSequence(0))
    place_trees(w, 0, [(1.4, 0.15, 0.3)], vel=(0.8, 0.0))
    obs = w.observation()[:1]
    cfg = reference_shield(V2)
    assert cfg == ShieldConfig(**json.loads(meta_of(V2)["forestsim.shield"]))
    want = shield_numpy(obs, np.array([[1.0, 0.0]]), cfg, 360, world.sensor.range_max_m / 2,
                        world.drone.max_speed_m_s, world.observe_velocity)
    got = load_policy(files["shield"])(obs)
    assert want[0, 0] < 0.7  # the bark 1.1 m ahead cuts the forward command
    np.testing.assert_allclose(got, want, atol=1e-5)
    # with nothing near, it is forward-only
    place_trees(w, 0, [], vel=(0.8, 0.0))
    np.testing.assert_allclose(load_policy(files["shield"])(w.observation()[:1]),
                               [[1.0, 0.0]], atol=1e-6)


def test_a_reference_policy_lends_its_world_and_shield(tmp_path):
    out = tmp_path / "s.onnx"
    export_baseline("shield", out, PPO)
    meta, ref = meta_of(out), meta_of(PPO)
    assert ShieldConfig(**json.loads(meta["forestsim.shield"])) == \
        ShieldConfig(**json.loads(ref["forestsim.shield"]))
    assert world_for(str(out)) == world_for(str(PPO))
    assert json.loads(meta["forestsim.reference"]) == "forest_ppo_v1.onnx"


def test_an_unknown_baseline_is_a_value_error(tmp_path):
    with pytest.raises(ValueError, match="unknown baseline 'hover'"):
        export_baseline("hover", tmp_path / "x.onnx")


@pytest.mark.parametrize("name", ["forward", "shield"])
def test_the_daemon_flies_them(files, name):
    r = subprocess.run([sys.executable, "-m", "flightd.cli", "--dry-run", "--policy",
                        str(files[name]), "--speed", "0", "--json", "-q"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["policy_commands"] > 0 and s["policy_failures"] == 0
    assert s["distance_m"] > 1.0
