"""World presets (``forestsim --preset``): ``paper`` is the policy's world unchanged,
``field`` turns world switches on, a preset's estimate preset is not overridden by a
policy's explicit zeros, and a bad preset is one line with exit status 2."""

import subprocess
import sys
from pathlib import Path

import pytest

from forestsim.presets import PresetError, apply_preset, load_preset, preset_names
from forestsim.runs import world_for
from forestsim.sim.config import EstimateConfig, WorldConfig, estimate_from_dict

ROOT = Path(__file__).resolve().parents[1]
POLICY = str(ROOT / "policies" / "forest_v2.onnx")


def test_paper_is_the_policys_world_unchanged():
    assert load_preset("paper") == {}
    assert world_for(POLICY, preset="paper") == world_for(POLICY)


def test_field_turns_world_switches_on_and_keeps_the_policys_sensor_realism():
    paper, field = world_for(POLICY), world_for(POLICY, preset="field")
    assert field != paper
    assert field.sensor.ground_returns and field.forest.terrain_grade > 0
    assert field.sensor.noise_std_m == paper.sensor.noise_std_m > 0  # the policy's own
    assert field.drone == paper.drone and field.action_repeat == paper.action_repeat


def test_every_shipped_preset_is_a_valid_world():
    assert {"paper", "field"} <= set(preset_names())
    for name in preset_names():
        WorldConfig.from_dict(apply_preset(WorldConfig().to_dict(), load_preset(name)))


def test_world_overrides_come_after_the_preset():
    w = world_for(POLICY, ["forest.terrain_grade=0.01"], preset="field")
    assert w.forest.terrain_grade == 0.01


def test_an_estimate_preset_replaces_the_explicit_zeros_of_a_world():
    world = WorldConfig().to_dict()  # spells out every estimate field as 0
    out = apply_preset(world, {"estimate": {"preset": "px4_stock"}})
    assert estimate_from_dict(out["estimate"]) == estimate_from_dict({"preset": "px4_stock"})
    assert estimate_from_dict(out["estimate"]) != EstimateConfig()
    # other sections merge key by key
    out = apply_preset(world, {"sensor": {"ground_returns": True}})
    assert out["sensor"]["ground_returns"] and out["sensor"]["samples_per_rev"] == 360


def test_a_preset_file_of_the_users_own(tmp_path):
    f = tmp_path / "mine.yaml"
    f.write_text("forest:\n  trees_per_cell: [5, 5]\n")
    assert world_for(POLICY, preset=str(f)).forest.trees_per_cell == (5, 5)
    f.write_text("- a list\n")
    with pytest.raises(PresetError, match="mapping of world sections"):
        load_preset(str(f))
    with pytest.raises(PresetError, match="not found"):
        load_preset(str(tmp_path / "missing.yaml"))


@pytest.mark.parametrize("preset, needle", [("nope", "unknown preset 'nope' (known: "),
                                            ("/nonexistent/x.yaml", "preset file not found")])
def test_a_bad_preset_is_one_line_with_exit_status_2(preset, needle):
    out = subprocess.run([sys.executable, "-m", "forestsim.cli", "evaluate", POLICY,
                          "--episodes", "1", "--preset", preset], capture_output=True,
                         text=True, timeout=120, cwd=ROOT)
    lines = [ln for ln in out.stderr.strip().splitlines() if ln.startswith("forestsim: error")]
    assert out.returncode == 2 and len(lines) == 1 and needle in lines[0], out.stderr


def test_evaluate_flies_the_field_preset():
    out = subprocess.run([sys.executable, "-m", "forestsim.cli", "evaluate", POLICY,
                          "--episodes", "2", "--batch", "2", "--preset", "field", "--json"],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "preset field" in out.stderr
    import json

    assert json.loads(out.stdout)["episodes"] == 2


def test_train_takes_the_preset_into_its_world_and_refuses_it_on_resume(tmp_path):
    from forestsim.cli import _train_config, build_parser

    a = build_parser().parse_args(["train", "--preset", "field",
                                   "--set", "world.forest.terrain_grade=0.02"])
    world = _train_config(a).world_config()
    assert world.sensor.ground_returns and world.forest.terrain_grade == 0.02
    assert world.sensor.noise_std_m == 0.02 and world.action_repeat == 5  # ppo.yaml's world
    (tmp_path / "latest.zip").write_bytes(b"")
    out = subprocess.run([sys.executable, "-m", "forestsim.cli", "train", "--resume",
                          str(tmp_path), "--preset", "field"], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    assert out.returncode == 2 and "a resumed run keeps its own" in out.stderr
