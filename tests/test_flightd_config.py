"""Configuration: defaults documented in the example, errors naming key and line, exit 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from flightd.config import (
    EXAMPLE_CONFIG,
    SHIPPED_POLICY,
    ConfigError,
    config_yaml,
    defaults,
    load_config,
    parse_config,
)

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "flightd.example.yaml"


def test_example_is_shipped_identically_and_loads_to_the_defaults() -> None:
    assert EXAMPLE.read_bytes() == EXAMPLE_CONFIG.read_bytes()
    assert load_config(EXAMPLE) == defaults()
    assert load_config(EXAMPLE_CONFIG) == defaults()


def test_every_default_is_documented_in_the_example() -> None:
    """Each field of each section appears as a key in the example (checked by the loader:
    dropping it from the example would still load, so compare the key sets directly)."""
    import dataclasses

    import yaml

    from flightd.config import Config

    doc = yaml.safe_load(EXAMPLE.read_text())
    cfg = defaults()
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            keys = {g.name for g in dataclasses.fields(value)} - set(Config.DERIVED.get(f.name, ()))
            assert set(doc[f.name]) == keys, f.name
        else:
            assert f.name in doc


def test_config_yaml_loads_back_to_the_same_config() -> None:
    cfg = load_config(None, overrides={"lidar.blanked_sectors_deg": "[[170, 190]]",
                                       "recorder.max_mb": "100", "vehicle_id": "d7"})
    text = config_yaml(cfg)
    assert "mount_yaw_deg" in text and "recorder:" in text and "max_mb: 100.0" in text
    assert parse_config(text) == cfg and config_yaml(parse_config(text)) == text


def test_empty_file_and_none_are_defaults(tmp_path: Path) -> None:
    p = tmp_path / "empty.yaml"
    p.write_text("")
    assert load_config(p) == defaults() == load_config(None)
    assert defaults().policy.resolved_path == SHIPPED_POLICY


def err(text: str) -> ConfigError:
    with pytest.raises(ConfigError) as e:
        parse_config(text, source="f.yaml")
    return e.value


@pytest.mark.parametrize(
    "text,key,line,words",
    [
        ("vehicle:\n  url: udpin://0.0.0.0:14540\n  max_sped_m_s: 2\n", "vehicle.max_sped_m_s",
         3, "unknown key"),
        ("lidar:\n  stale_timeout_s: -1\n", "lidar.stale_timeout_s", 2, "[0.05, 5]"),
        ("lidar:\n  baud: fast\n", "lidar.baud", 2, "'auto'"),
        ("lidar:\n  upside_down: maybe\n", "lidar.upside_down", 2, "true or false"),
        ("lidar:\n  blanked_sectors_deg: [[10, 20], [30]]\n",
         "lidar.blanked_sectors_deg[1]", 2, "2 items"),
        ("vehicle:\n  engagement: yolo\n", "vehicle.engagement", 2, "'pilot', 'auto'"),
        ("vehicle:\n  url: http://x\n", "vehicle.url", 2, "MAVSDK URL"),
        ("\n\nvehicle:\n  max_speed_m_s: .nan\n", "vehicle.max_speed_m_s", 4, "finite"),
        ("geofence:\n  shape: polygon\n  polygon: [[0, 0], [1, 1]]\n", "geofence.polygon", 3,
         ">= 3"),
        ("geofence:\n  shape: polygon\n  polygon: [[5, 5], [9, 5], [9, 9]]\n",
         "geofence.polygon", 3, "engage point"),
        ("geofence:\n  forward_min_m: 1\n", "geofence.forward_min_m", 2, "engage point"),
        ("geofence:\n  breach_action: explode\n", "geofence.breach_action", 2, "'hold'"),
        ("geofence:\n  min_altitude_m: 3\n  max_altitude_m: 4\n", "geofence.max_altitude_m", 3,
         "too narrow"),
        ("vehicle:\n  target_altitude_m: 4.5\n", "vehicle.target_altitude_m", 2,
         "altitude band"),
        ("goal:\n  distance_m: -3\n", "goal.distance_m", 2, ">= 0"),
        ("telemetry:\n  connect: tcp/1.2.3.4:7447\n", "telemetry.connect", 2, "a list"),
        ("telemetry:\n  listen: [http://x]\n", "telemetry.listen", 2, "zenoh endpoint"),
        ("vehicle_id: 'my drone'\n", "vehicle_id", 1, "Zenoh key"),
        ("vehicle_id: dröhne\n", "vehicle_id", 1, "Zenoh key"),
        ("lidar: 3\n", "lidar", 1, "mapping"),
        ("perception:\n  n_beams: 360.5\n", "perception.n_beams", 2, "integer"),
        ("vehicle:\n  max_speed_m_s: 1\n  max_speed_m_s: 2\n", "vehicle.max_speed_m_s", 3,
         "duplicate"),
        ("vehicle:\n  url: udp://:14540\n", "vehicle.url", 2, "MAVSDK URL"),
        ("vehicle:\n  url: tcp://1.2.3.4:5760\n", "vehicle.url", 2, "MAVSDK URL"),
        ("perception:\n  n_beams: 2\n", "perception.n_beams", 2, ">= 4"),
        ("perception:\n\n  range_max_m: 0.1\n", "perception.range_max_m", 3, "range_min_m <"),
        ("perception:\n  mount_yaw_deg: 90\n", "perception.mount_yaw_deg", 2,
         "lidar.mount_yaw_deg"),
        ("telemetry:\n  scan_every: 0\n", "telemetry.scan_every", 2, ">= 1"),
        ("telemetry:\n  mode: client\n", "telemetry.connect", 2, "needs at least one"),
        ("telemetry:\n  vehicle_id: x\n", "telemetry.vehicle_id", 2, "as vehicle_id"),
    ],
)
def test_errors_name_key_and_line(text: str, key: str, line: int, words: str) -> None:
    e = err(text)
    assert e.key == key and e.line == line, str(e)
    assert words in str(e) and str(e).startswith(f"f.yaml:{line}: {key}: ")


def test_invalid_yaml_names_the_line() -> None:
    e = err("vehicle:\n  url: [udpin\n\n")
    assert e.line is not None and "invalid YAML" in str(e)
    assert err("- a\n- b\n").line == 1


def test_overrides_win_and_are_validated() -> None:
    cfg = parse_config("vehicle:\n  max_speed_m_s: 2.0\n",
                       overrides={"vehicle.max_speed_m_s": "0.5", "goal.action": "land",
                                  "lidar.blanked_sectors_deg": "[[40, 50]]"})
    assert cfg.vehicle.max_speed_m_s == 0.5 and cfg.goal.action == "land"
    assert cfg.lidar.blanked_sectors_deg == ((40.0, 50.0),)
    assert cfg.perception_config().blanked_sectors_deg == ((40.0, 50.0),)
    with pytest.raises(ConfigError, match=r"command line \(--set\): vehicle.max_speed_m_s"):
        parse_config("", overrides={"vehicle.max_speed_m_s": "fast"})
    with pytest.raises(ConfigError, match="unknown key"):
        parse_config("", overrides={"vehicle.nope": "1"})


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")


@pytest.mark.parametrize("text,expect", [
    ("vehicle:\n  max_speed_m_s: 0\n", "f.yaml:2: vehicle.max_speed_m_s"),
    ("lidar:\n  mode: [a\n", "invalid YAML"),
])
def test_cli_exits_2_with_one_line_and_no_traceback(tmp_path: Path, text: str,
                                                   expect: str) -> None:
    p = tmp_path / "f.yaml"
    p.write_text(text)
    r = subprocess.run([sys.executable, "-m", "flightd.cli", "--config", str(p), "--dry-run"],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    assert expect.replace("f.yaml", str(p)) in r.stderr or expect in r.stderr


def test_cli_bad_override_exits_2(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "flightd.cli", "--dry-run", "--set",
                        "vehicle.engagement=yolo"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "vehicle.engagement" in r.stderr
    assert "Traceback" not in r.stderr


def test_sections_are_the_modules_own_dataclasses() -> None:
    from flightd.perception import PerceptionConfig
    from flightd.telemetry import TelemetryConfig

    cfg = parse_config("vehicle_id: d7\nlidar:\n  mount_yaw_deg: 90\n  upside_down: true\n"
                       "perception:\n  n_beams: 180\ntelemetry:\n  scan_every: 3\n")
    assert type(cfg.perception) is PerceptionConfig and type(cfg.telemetry) is TelemetryConfig
    assert cfg.perception == PerceptionConfig(n_beams=180, mount_yaw_deg=90.0, upside_down=True)
    assert cfg.telemetry == TelemetryConfig(vehicle_id="d7", scan_every=3)


def test_vehicle_url_schemes_are_the_ones_the_vehicle_link_accepts() -> None:
    """A URL the config accepts is one ``Vehicle.connect`` accepts (one list, both use it)."""
    import asyncio

    from flightd import config, vehicle

    assert vehicle.URL_SCHEMES is config.URL_SCHEMES
    for url in ("udp://:14540", "tcp://127.0.0.1:5760"):
        with pytest.raises(ConfigError, match="MAVSDK URL"):
            parse_config(f"vehicle:\n  url: {url}\n")
        with pytest.raises(vehicle.VehicleConnectError, match="not a MAVSDK connection URL"):
            asyncio.run(vehicle.Vehicle().connect(url))
    for scheme in config.URL_SCHEMES:
        assert parse_config(f"vehicle:\n  url: {scheme}x:1\n").vehicle.url == f"{scheme}x:1"
