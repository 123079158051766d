"""Replay as an experiment (flightd.compare): a recorded flight through another policy, open loop.

The flight logs are written as the daemon records them, from a real run: the shipped sample
recording through flightd's perception and the shipped policy (real onnxruntime), the policy's
commands followed by the dry-run vehicle's velocity lag, written with FlightLogWriter.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from testlib import write_model

from flightd import flightlog
from flightd.compare import (
    CompareError,
    Comparison,
    compare_flight,
    compare_replay,
    comparison_json,
    print_comparison,
    recorded_perception,
)
from flightd.config import SHIPPED_POLICY, parse_config
from flightd.contract import PolicyContract
from flightd.control import lag_alpha
from flightd.dryrun import SAMPLE_RECORDING, VELOCITY_LAG_S
from flightd.perception import PerceptionConfig, normalise, scan_to_ranges
from flightd.policy import Policy
from flightd.replay import open_replay

ROOT = Path(__file__).resolve().parents[1]
OTHER = ROOT / "policies" / "forest_ppo_v1.onnx"
#: Revolutions before the first vehicle state: the policy (it needs the velocity) does not act.
NO_STATE_YET = 2
CLOCK0 = 1000.0  # the daemon's monotonic clock at the first revolution


def write_flight(path: Path, config_yaml: str | None = "{}\n", *,
                 policy_path: Path = SHIPPED_POLICY) -> Path:
    """A flight log of the sample recording flown by ``policy_path`` under ``config_yaml``
    (``None``: no config metadata recorded)."""
    pcfg = parse_config(config_yaml or "{}").perception_config()
    policy = Policy(policy_path, pcfg)
    pcfg = policy.contract.perception(pcfg)  # as the daemon's pipeline does
    w = flightlog.FlightLogWriter(path)
    w.metadata(flightlog.META_FLIGHT, {"format": flightlog.FORMAT, "started_by": "test"})
    if config_yaml is not None:
        w.metadata(flightlog.META_CONFIG, {"yaml": config_yaml})
    w.metadata(flightlog.META_POLICY, {  # the contract too, as the daemon records it
        **policy.session.get_modelmeta().custom_metadata_map, "path": str(policy_path),
        "sha256": hashlib.sha256(Path(policy_path).read_bytes()).hexdigest()})
    v = (0.0, 0.0)
    revs = list(open_replay(SAMPLE_RECORDING))
    for i, rev in enumerate(revs):
        t = CLOCK0 + rev.t - revs[0].t
        ns = int(t * 1e9)
        w.write("/lidar/revolution", ns, flightlog.pack_revolution(t, rev.angle_cw_deg,
                                                                  rev.distance_m, None))
        obs = normalise(scan_to_ranges(rev.angle_cw_deg, rev.distance_m, pcfg), pcfg.range_max_m)
        bv = None if i < NO_STATE_YET else v
        w.write("/policy/observation", ns, {"t": t, "obs": obs.tolist(),
                                            "body_velocity": None if bv is None else list(bv)})
        if bv is None:
            continue
        forward, left = policy.act(obs, bv)
        w.write("/policy/output", ns, {"t": t, "raw": [forward, left], "forward": forward,
                                       "left": left})
        if i + 1 < len(revs):  # the vehicle follows the command until the next revolution
            k = lag_alpha(revs[i + 1].t - rev.t, VELOCITY_LAG_S)
            v = (v[0] + (forward - v[0]) * k, v[1] + (left - v[1]) * k)
    w.close()
    return path


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    return write_flight(tmp_path_factory.mktemp("flight") / "flight.mcap")


@pytest.fixture(scope="module")
def other(flight: Path) -> Comparison:
    return compare_flight(flightlog.read_flight(flight), OTHER)


def test_the_policy_that_flew_gives_zero_difference_on_every_revolution(flight: Path) -> None:
    log = flightlog.read_flight(flight)
    c = compare_flight(log, SHIPPED_POLICY)
    n_revs = len(log.topic("/lidar/revolution"))
    assert n_revs > 100
    assert len(c.t) == n_revs - NO_STATE_YET and c.skipped == NO_STATE_YET and c.failed == 0
    assert c.rebuilt_differs == 0
    assert float(c.dv().max()) <= 1e-6
    assert c.segments == [] and c.summary()["n_differ"] == 0
    assert c.recorded_policy == SHIPPED_POLICY.name
    assert any(abs(f) > 0.1 for f, _ in c.recorded)  # it flew: the commands are not all zero


def test_another_policy_differs_in_segments(flight: Path, other: Comparison) -> None:
    s = other.summary()
    dv = other.dv()
    assert s["policy"] == OTHER.name and s["n"] == len(other.t) == len(dv)
    assert 0 < s["n_differ"] <= s["n"] and s["segments"] == len(other.segments) >= 1
    assert 0 < s["mean_dv_m_s"] <= s["p95_dv_m_s"] <= s["max_dv_m_s"] == pytest.approx(dv.max())
    # every differing revolution lies in exactly one segment, and each segment's max is its own
    t = np.asarray(other.t)
    differ = dv > other.threshold_m_s
    covered = np.zeros(len(t), dtype=int)
    for t0, t1, mx in other.segments:
        inside = (t >= t0) & (t < t1)
        assert t1 > t0 and differ[inside].all() and mx == pytest.approx(dv[inside].max())
        covered += inside
    assert (covered == differ).all()


def test_print_and_json_of_a_comparison(other: Comparison) -> None:
    buf = io.StringIO()
    print_comparison(other, buf)
    lines = buf.getvalue().splitlines()
    s = other.summary()
    assert lines[0] == (f"comparison, open loop: {OTHER.name} vs the recorded "
                        f"{SHIPPED_POLICY.name}: {s['n']} revolutions compared, "
                        f"{s['n_differ']} differ by > 0.20 m/s")
    assert lines[1] == f"  not compared: {NO_STATE_YET} where the recorded policy did not act"
    assert f"max {s['max_dv_m_s']:.3f} m/s; {s['segments']} segments" in lines[2]
    segs = [ln for ln in lines if ln.startswith("  differ t+")]
    assert len(segs) == min(len(other.segments), 20)
    j = json.loads(json.dumps(comparison_json(other)))
    assert j["n"] == s["n"] and j["n_differ"] == s["n_differ"]
    assert len(j["segment_list"]) == len(other.segments)
    first = j["segment_list"][0]
    t0, t1, mx = other.segments[0]
    assert first["t_s"] == pytest.approx(t0 - CLOCK0, abs=1e-4)
    assert first["duration_s"] == pytest.approx(t1 - t0, abs=1e-4)
    assert first["max_dv_m_s"] == pytest.approx(mx, abs=1e-4)
    rec, rep = other.segment_means(other.segments[0])
    assert math.hypot(rep[0] - rec[0], rep[1] - rec[1]) <= mx + 1e-9
    assert f"t+{t0 - CLOCK0:7.2f} s for {t1 - t0:5.2f} s: max |Δv| {mx:.2f} m/s" in segs[0]


MOUNTED = "lidar:\n  mount_yaw_deg: 30.0\n  blanked_sectors_deg: [[150, 210]]\n"


def test_the_recorded_perception_config_is_the_one_used(tmp_path: Path) -> None:
    log = flightlog.read_flight(write_flight(tmp_path / "mounted.mcap", MOUNTED))
    assert recorded_perception(log) == PerceptionConfig(
        mount_yaw_deg=30.0, blanked_sectors_deg=((150.0, 210.0),))
    c = compare_flight(log, SHIPPED_POLICY)
    assert float(c.dv().max()) <= 1e-6
    # the same scans under the default perception are other observations: other commands
    assert c.rebuilt_differs == 0
    with pytest.MonkeyPatch.context() as mp:
        mp.delitem(log.metadata, flightlog.META_CONFIG)
        wrong = compare_flight(log, SHIPPED_POLICY)
    assert float(wrong.dv().max()) > 0.01 and wrong.rebuilt_differs == len(wrong.t)
    buf = io.StringIO()
    print_comparison(wrong, buf)
    assert f"warning: on {len(wrong.t)} revolutions the observation rebuilt" in buf.getvalue()


def _with_config(text: str) -> flightlog.FlightLog:
    return flightlog.FlightLog(Path("f.mcap"), metadata={flightlog.META_CONFIG: {"yaml": text}})


def test_the_recorded_perception_config_read_from_a_full_dump() -> None:
    # a dump of every section: the perception section with its copied fields, keys of
    # other sections this flightd may not know
    dump = ("vehicle_id: d1\nlidar: {port: /dev/x, mount_yaw_deg: 90.0, upside_down: true}\n"
            "perception: {n_beams: 180, mount_yaw_deg: 90.0, max_fill_gap_beams: 3}\n"
            "newer_section: {x: 1}\n")
    assert recorded_perception(_with_config(dump)) == PerceptionConfig(
        n_beams=180, mount_yaw_deg=90.0, upside_down=True, max_fill_gap_beams=3)


@pytest.mark.parametrize("text,words", [
    ("lidar: [1, 2\n", r"f\.mcap \(flightd\.config\): the recorded config is not YAML"),
    ("- 1\n", "not a mapping of sections"),
    ("perception: 3\n", "not a mapping of sections"),
    ("perception: {n_beams: 2}\n",
     r"^f\.mcap \(flightd\.config\): the recorded config: perception\.n_beams: must be >= 4"),
])
def test_a_bad_recorded_config_is_one_error(text: str, words: str) -> None:
    with pytest.raises(CompareError, match=words) as e:
        recorded_perception(_with_config(text))
    assert "\n" not in str(e.value)


def test_no_recorded_config_means_the_defaults_with_a_warning(tmp_path: Path, caplog) -> None:
    log = flightlog.read_flight(write_flight(tmp_path / "noconf.mcap", None))
    with caplog.at_level(logging.WARNING, logger="flightd.compare"):
        c = compare_flight(log, SHIPPED_POLICY)
    assert "records no config" in caplog.text and float(c.dv().max()) <= 1e-6


def test_a_policy_that_does_not_fit_is_one_error(flight: Path, tmp_path: Path) -> None:
    model = write_model(tmp_path / "p180.onnx", PolicyContract(n_beams=180))
    with pytest.raises(CompareError, match=r"n_beams.*180.*360|180.*360") as e:
        compare_flight(flightlog.read_flight(flight), model)
    assert "\n" not in str(e.value) and "flight.mcap" in str(e.value)


NARROW = "perception:\n  n_beams: 180\n"


@pytest.fixture(scope="module")
def narrow_flight(tmp_path_factory) -> Path:
    """A flight flown with 180 beams by a 180-beam policy."""
    d = tmp_path_factory.mktemp("narrow")
    model = write_model(d / "p180.onnx", PolicyContract(n_beams=180))
    return write_flight(d / "narrow.mcap", NARROW, policy_path=model)


def test_the_contract_is_checked_against_the_recorded_config(narrow_flight: Path) -> None:
    log = flightlog.read_flight(narrow_flight)
    with pytest.raises(CompareError, match=r"n_beams: policy expects 360 beams, perception "
                                           r"gives 180 \(against the perception config of "
                                           r"narrow\.mcap\)"):
        compare_flight(log, SHIPPED_POLICY)
    c = compare_flight(log, narrow_flight.parent / "p180.onnx")
    assert len(c.t) == len(log.topic("/policy/output")) > 100 and float(c.dv().max()) <= 1e-6


def test_a_flight_log_without_revolutions_is_one_error(tmp_path: Path) -> None:
    p = tmp_path / "empty.mcap"
    w = flightlog.FlightLogWriter(p)
    w.metadata(flightlog.META_FLIGHT, {"format": flightlog.FORMAT})
    w.write("/safety/state", 1, {"t": 1.0, "state": "IDLE", "command": "none"})
    w.close()
    with pytest.raises(CompareError, match=r"empty\.mcap: no /lidar/revolution messages"):
        compare_flight(flightlog.read_flight(p), SHIPPED_POLICY)
    with pytest.raises(CompareError, match="no /lidar/revolution"):
        compare_replay(p, SHIPPED_POLICY, io.StringIO())


def test_a_log_where_the_policy_never_acted_is_one_error(flight: Path) -> None:
    log = flightlog.read_flight(flight)
    log.messages = [m for m in log.messages if m.topic != "/policy/output"]
    with pytest.raises(CompareError, match="the recorded policy acted on none of its"):
        compare_flight(log, SHIPPED_POLICY)


def test_compare_replay_ignores_other_recordings_and_limits_revolutions(flight: Path) -> None:
    assert compare_replay(SAMPLE_RECORDING, OTHER, io.StringIO()) == {}
    buf = io.StringIO()
    j = compare_replay(flight, OTHER, buf, max_revolutions=30)["comparison"]
    assert j["n"] == 30 - NO_STATE_YET and buf.getvalue().startswith("comparison, open loop:")


def test_a_bad_threshold_is_refused(flight: Path) -> None:
    with pytest.raises(CompareError, match="threshold must be > 0"):
        compare_flight(flightlog.read_flight(flight), OTHER, threshold_m_s=0.0)


def _flightd(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flightd.cli", *args], capture_output=True,
                          text=True, timeout=120)


def _replays_flight_logs(flight: Path) -> bool:
    try:
        return next(iter(open_replay(flight)), None) is not None
    except ValueError:
        return False


def test_cli_prints_the_comparison_after_the_dry_run(flight: Path) -> None:
    if not _replays_flight_logs(flight):
        pytest.skip("flightd.replay reads no revolutions from a flight log")
    r = _flightd("--dry-run", "--speed", "0", "--quiet", "--json", "--replay", str(flight),
                 "--policy", str(OTHER))
    assert r.returncode == 0, r.stderr
    out = r.stdout.splitlines()
    summary = next(i for i, ln in enumerate(out) if ln.startswith("flightd dry-run summary:"))
    start = next(i for i, ln in enumerate(out) if ln.startswith("comparison, open loop:"))
    assert summary < start
    j = json.loads(out[-1])["comparison"]
    assert j["policy"] == OTHER.name and j["n"] > 100 and j["n_differ"] > 0
    # without --policy, a flight log is only replayed
    r = _flightd("--dry-run", "--speed", "0", "--quiet", "--json", "--replay", str(flight))
    assert r.returncode == 0 and "comparison" not in json.loads(r.stdout.splitlines()[-1])


def test_cli_bad_comparisons_are_one_line(flight: Path, narrow_flight: Path,
                                          tmp_path: Path) -> None:
    if not _replays_flight_logs(flight):
        pytest.skip("flightd.replay reads no revolutions from a flight log")
    # the shipped policy fits today's config (the dry-run flies it) but not the recorded one
    r = _flightd("--dry-run", "--speed", "0", "--quiet", "--replay", str(narrow_flight),
                 "--policy", str(SHIPPED_POLICY))
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "policy expects 360 beams, perception gives 180" in r.stderr
    empty = tmp_path / "empty.mcap"
    w = flightlog.FlightLogWriter(empty)
    w.metadata(flightlog.META_FLIGHT, {"format": flightlog.FORMAT})
    w.write("/safety/state", 1, {"t": 1.0, "state": "IDLE", "command": "none"})
    w.close()
    r = _flightd("--dry-run", "--speed", "0", "--quiet", "--replay", str(empty),
                 "--policy", str(OTHER))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "empty.mcap" in r.stderr
