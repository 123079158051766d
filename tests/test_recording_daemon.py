"""The daemon's flight log end to end: a dry-run of the shipped sample through the shipped
policy records a flight (real recorder, real MCAP file), which reads back complete, matches
what the policy computes, and replays as a recording."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from flightd import flightlog
from flightd.cli import main
from flightd.config import SHIPPED_POLICY, config_yaml, load_config, parse_config
from flightd.contract import PolicyContract
from flightd.dryrun import SAMPLE_RECORDING
from flightd.replay import open_replay


def run_cli(capsys: pytest.CaptureFixture[str], *args: str) -> dict:
    assert main(["--dry-run", "--speed", "0", "-q", "--json", *args]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    return {"summary": json.loads(out[-1]), "first_line": out[0]}


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, flightlog.FlightLog]:
    rec_dir = tmp_path_factory.mktemp("flights")
    out = io.StringIO()  # capsys is per test; this fixture is per module
    with contextlib.redirect_stdout(out):
        # chunks flushed often: a file cut in half still holds complete ones
        assert main(["--dry-run", "--speed", "0", "-q", "--json", "--record", str(rec_dir),
                     "--set", "recorder.flush_s=0.05"]) == 0
    lines = out.getvalue().strip().splitlines()
    s = json.loads(lines[-1])
    files = sorted(rec_dir.iterdir())
    assert [str(f) for f in files] == s["flight_logs"] and len(files) == 1
    assert f"flight log {files[0]}" in lines[0]  # the summary line names it
    return s, flightlog.read_flight(files[0])


def test_every_topic_is_recorded_and_counts_match_the_summary(flight) -> None:
    s, log = flight
    assert not log.truncated
    counts = Counter(m.topic for m in log.messages)
    assert set(counts) == set(flightlog.TOPICS), set(flightlog.TOPICS) - set(counts)
    assert counts["/lidar/revolution"] == s["revolutions"] > 100
    assert counts["/command/sent"] == s["commands"]
    assert counts["/safety/event"] == s["transitions"]
    assert counts["/policy/observation"] == counts["/scan"] == s["revolutions"]
    sent = log.topic("/command/sent")
    assert sum(m.data["kind"] == "policy" for m in sent) == s["policy_commands"]
    # the revolution's raw samples, qualities included (the capture goes through the driver)
    angle, dist, quality = flightlog.revolution_arrays(log.topic("/lidar/revolution")[10].data)
    sample = list(open_replay(SAMPLE_RECORDING))[10]
    assert quality is not None and len(quality) == len(angle) > 300
    np.testing.assert_array_equal(angle, sample.angle_cw_deg.astype(np.float32))
    np.testing.assert_array_equal(dist, sample.distance_m.astype(np.float32))
    np.testing.assert_array_equal(quality, sample.quality)
    scan = log.topic("/scan")[10].data
    assert scan["frame_id"] == "base_link" and len(scan["ranges"]) == 360
    assert scan["end_angle"] == pytest.approx(2 * np.pi * 359 / 360)
    # log times follow the daemon clock: in file order per topic
    for topic in flightlog.TOPICS:
        ts = [m.log_time_ns for m in log.topic(topic)]
        assert ts == sorted(ts), topic


def test_policy_output_is_what_the_policy_computes_from_the_recorded_observation(flight) -> None:
    _, log = flight
    sess = ort.InferenceSession(str(SHIPPED_POLICY), providers=["CPUExecutionProvider"])
    c = PolicyContract.from_metadata(dict(sess.get_modelmeta().custom_metadata_map))
    assert c.obs_extra == "body_velocity_xy"
    by_t = {m.data["t"]: m.data for m in log.topic("/policy/observation")}
    outputs = log.topic("/policy/output")
    assert len(outputs) > 100
    for m in outputs:
        o = by_t[m.data["t"]]
        v = np.clip(np.asarray(o["body_velocity"], np.float32) / np.float32(c.action_scale_m_s),
                    -1, 1)
        x = np.concatenate([np.asarray(o["obs"], np.float32), v.astype(np.float32)])[None]
        raw = sess.run([c.action_output], {c.obs_input: x})[0].reshape(-1)[:2]
        # another session's float32 rounding, amplified up to 50× where the shield's square
        # root meets its standoff: 1e-4, not the 1e-6 of the networks alone
        np.testing.assert_allclose(m.data["raw"], raw, atol=1e-4)
        want = np.clip(np.asarray(m.data["raw"], np.float64), c.action_low, c.action_high) \
            * c.action_scale_m_s
        np.testing.assert_allclose([m.data["forward"], m.data["left"]], want, atol=1e-6)
    # a dry-run flies without the LiDAR velocity trim (nothing it replays moves with the
    # dry-run vehicle), and its log says so
    assert all(o["trim"] is None for o in by_t.values())


def test_metadata_has_the_policy_hash_and_the_config(flight) -> None:
    _, log = flight
    pol = log.metadata[flightlog.META_POLICY]
    assert pol["sha256"] == hashlib.sha256(SHIPPED_POLICY.read_bytes()).hexdigest()
    assert pol["path"] == str(SHIPPED_POLICY)
    assert pol["flightd.n_beams"] == "360"  # the contract, as the ONNX metadata map has it
    yaml_text = log.metadata[flightlog.META_CONFIG]["yaml"]
    cfg = load_config(None, overrides={"recorder.flush_s": "0.05"})
    # the config as flown: the acceleration limit left to the policy is the policy's
    assert cfg.vehicle.max_acc_m_s2 is None
    acc = float(pol["flightd.max_acc_m_s2"])
    cfg = dataclasses.replace(cfg, vehicle=dataclasses.replace(cfg.vehicle, max_acc_m_s2=acc))
    # ... and a dry-run flies without the LiDAR velocity trim
    cfg = dataclasses.replace(cfg, odometry=dataclasses.replace(cfg.odometry, enabled=False))
    assert yaml_text == config_yaml(cfg) and parse_config(yaml_text) == cfg


def test_vehicle_attitude_and_battery_are_recorded(flight) -> None:
    _, log = flight
    states = [m.data for m in log.topic("/vehicle/state")]
    assert len(states) > 100
    assert all(s["roll_deg"] == 0.0 and s["pitch_deg"] == 0.0 for s in states)
    charge = [s["battery_remaining"] for s in states]
    assert charge[0] <= 1.0 and charge[-1] < charge[0] and charge == sorted(charge, reverse=True)
    assert all(14.0 < s["battery_v"] <= 16.8 for s in states)
    ts = [s["t"] for s in states]
    assert min(np.diff(ts)) >= 0.05 - 1e-6  # at most 20 Hz


def test_the_flight_log_replays_whole_and_cut_short(flight, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    s, log = flight
    again = run_cli(capsys, "--replay", str(log.path))["summary"]
    assert again["revolutions"] == s["revolutions"]
    cut = tmp_path / "cut.mcap"
    data = log.path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    short = run_cli(capsys, "--replay", str(cut))["summary"]
    assert 0 < short["revolutions"] < s["revolutions"]


def test_flight_log_replay_errors_are_one_line(flight, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    _, log = flight
    stub = tmp_path / "stub.mcap"
    stub.write_bytes(log.path.read_bytes()[:300])  # the header and no complete chunk
    for args, words in ((["--replay", str(stub)], "cut short before its first complete chunk"),
                        (["--replay", str(log.path), "--topic", "/scan"],
                         "revolutions are on /lidar/revolution")):
        assert main(["--dry-run", "--speed", "0", "-q", *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], err


def test_a_dry_run_without_record_writes_nothing(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    r = run_cli(capsys, "--max-revolutions", "20", "--set", f"recorder.dir={tmp_path}")
    assert r["summary"]["flight_logs"] == [] and not list(tmp_path.iterdir())


def test_a_recorder_that_cannot_write_warns_once_and_the_run_goes_on(tmp_path: Path) -> None:
    blocked = tmp_path / "a-file"
    blocked.write_text("not a directory")
    r = subprocess.run([sys.executable, "-m", "flightd.cli", "--dry-run", "--speed", "0", "-q",
                        "--json", "--max-revolutions", "30", "--record", str(blocked / "x")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["revolutions"] == 30 and s["flight_logs"] == []
    warnings = [ln for ln in r.stderr.splitlines() if "recorder" in ln]
    assert len(warnings) == 1 and "WARNING" in warnings[0], r.stderr
    assert "Traceback" not in r.stderr


def test_the_sink_records_every_setpoint_and_the_supervisor_on_change(tmp_path: Path) -> None:
    """VehicleSink → BlackBox → the recorder → a file: the stop setpoint is one too, the
    latency rides on the revolution's setpoint only, the state is written when it changes."""
    import asyncio

    from flightd.blackbox import BlackBox
    from flightd.control import Velocity
    from flightd.dryrun import DryRunVehicle
    from flightd.recorder import Recorder, RecorderConfig
    from flightd.safety import Command, Decision, State, Transition
    from flightd.sink import Stats, VehicleSink

    clock = [10.0]
    rec = Recorder(RecorderConfig(dir=str(tmp_path)), metadata={}, clock=lambda: clock[0])
    bb = BlackBox(rec, 16.0)
    veh = DryRunVehicle(load_config(None), clock=lambda: clock[0])
    stats = Stats()
    sink = VehicleSink(veh, stats, lambda k, p: None, lambda: clock[0], blackbox=bb)
    engaged = Transition(10.1, "engaged", State.STANDBY, State.ENGAGED, "pilot")

    async def go() -> None:
        bb.vehicle(veh._advance())  # armed: the flight is on
        for d, t_rev in ((Decision(State.STANDBY, Command.HOVER, Velocity()), None),
                         (Decision(State.ENGAGED, Command.POLICY, Velocity(0.5, 0.1, 0.0, 0.0),
                                   events=(engaged,)), 1.0),
                         (Decision(State.ENGAGED, Command.POLICY, Velocity(0.5, 0.1, 0.0, 0.0)),
                          None),
                         (Decision(State.IDLE, Command.NONE, None), None)):
            clock[0] += 0.1
            await sink.apply(d, t_rev=t_rev)

    asyncio.run(go())
    (path,) = [Path(p) for p in bb.close()["paths"]]
    log = flightlog.read_flight(path)
    sent = [m.data for m in log.topic("/command/sent")]
    assert [s["kind"] for s in sent] == ["hover", "policy", "stop"] and stats.commands == 3
    assert sent[1]["forward"] == 0.5 and sent[1]["latency_ms"] is not None
    assert sent[0]["latency_ms"] is None and sent[2]["latency_ms"] is None
    assert [m.data["kind"] for m in log.topic("/command/limited")] == ["hover", "policy", "policy"]
    assert [(m.data["state"], m.data["command"]) for m in log.topic("/safety/state")] == [
        ("standby", "hover"), ("engaged", "policy"), ("idle", "none")]
    assert [m.data["kind"] for m in log.topic("/safety/event")] == ["engaged"]
