"""flightd's command line: ``--set`` through the one override parser, flags over the file."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from flightd.cli import _overrides, build_parser
from flightd.config import ConfigError, load_config


def _load(argv: list[str]):
    args = build_parser().parse_args(argv)
    return load_config(args.config, overrides=_overrides(args))


def test_telemetry_flag_wins_over_the_file(tmp_path: Path) -> None:
    p = tmp_path / "f.yaml"
    p.write_text("telemetry:\n  enabled: false\n")
    assert not _load(["-c", str(p)]).telemetry.enabled
    assert _load(["-c", str(p), "--telemetry"]).telemetry.enabled
    p.write_text("telemetry:\n  enabled: true\n")
    assert not _load(["-c", str(p), "--no-telemetry"]).telemetry.enabled


def test_set_values_are_yaml_and_shorthands_stay_strings() -> None:
    cfg = _load(["--set", "vehicle.max_speed_m_s=0.5",
                 "--set", "lidar.blanked_sectors_deg=[[1, 2]]", "--lidar-port", "123",
                 "--set", "lidar.port=ignored"])
    assert cfg.vehicle.max_speed_m_s == 0.5 and cfg.lidar.blanked_sectors_deg == ((1.0, 2.0),)
    assert cfg.lidar.port == "123"


@pytest.mark.parametrize("item,words", [
    ("vehicle.max_speed_m_s", "expected KEY=VALUE"),
    ("=3", "expected KEY=VALUE"),
    ("vehicle..x=3", "expected KEY=VALUE"),
    ("vehicle.nope=1", "command line (--set): vehicle.nope: unknown key (known keys here: "
                       "altitude_gain_per_s, engagement,"),
    ("nonsense=1", "nonsense: unknown key (known keys here: collision_prevention, geofence, "
                   "goal, lidar,"),
    ("vehicle_id.x=1", "vehicle_id: must be a string"),
    ("vehicle.max_speed_m_s=fast", "command line (--set): vehicle.max_speed_m_s: must be a finite"),
])
def test_bad_set_names_the_key(item: str, words: str) -> None:
    with pytest.raises(ConfigError) as e:
        _load(["--set", item])
    assert words in str(e.value)


def test_bad_set_is_one_line_and_exit_2() -> None:
    r = subprocess.run([sys.executable, "-m", "flightd.cli", "--dry-run", "--set", "goal.nope=1"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [
        "flightd: config error: command line (--set): goal.nope: unknown key (known keys here: "
        "action, distance_m)"]
