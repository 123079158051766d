"""``flightd --dry-run`` end to end, as a user runs it (a real subprocess, real onnxruntime)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from testlib import LASERSCAN, TS, laserscan, write_model

from flightd.contract import PolicyContract

KEYS = {"revolutions", "commands", "safety_events", "latency_ms_p50", "latency_ms_p99"}


def flightd(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flightd.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


def summary(r: subprocess.CompletedProcess) -> dict:
    assert r.returncode == 0, r.stderr
    last = r.stdout.strip().splitlines()[-1]
    s = json.loads(last)
    assert set(s) >= KEYS
    return s


def test_shipped_recording_through_shipped_policy() -> None:
    r = flightd("--dry-run", "--speed", "0", "--json")
    s = summary(r)
    assert s["revolutions"] >= 100
    assert s["policy_commands"] > 0 and s["commands"] >= s["revolutions"]
    # standby and engaged are the normal course of a flight, not safety events
    assert s["transitions"] >= 2 and s["safety_events"] == 0 and s["final_state"] == "engaged"
    assert 0 < s["latency_ms_p50"] <= s["latency_ms_p99"]
    assert s["distance_m"] > 1.0  # the simulated drone flew forward under the policy
    assert "standby → engaged" in r.stdout
    assert "flightd dry-run |" in r.stderr  # the status line (stderr: not a tty here)
    assert "Traceback" not in r.stderr


def test_real_time_pace_runs_the_task_group() -> None:
    r = flightd("--dry-run", "--max-revolutions", "35", "--json")
    s = summary(r)
    assert s["revolutions"] == 35 and s["wall_s"] >= 2.8  # paced at 10 Hz
    # the simulated pilot engaged after 2.5 s of hover stream (pilot_switch_after_s + 0.5)
    assert s["policy_commands"] > 0


def write_forest_bag(path: Path, n: int = 40) -> Path:
    from rosbags.rosbag1 import Writer

    rng = np.random.default_rng(1)
    with Writer(path) as w:
        conn = w.add_connection("/scan", LASERSCAN, typestore=TS)
        for k in range(n):
            t = 50.0 + 0.1 * k
            r = np.full(360, np.inf, dtype=np.float32)
            r[rng.integers(0, 360, 20)] = rng.uniform(1.0, 10.0, 20)
            w.write(conn, int(t * 1e9), TS.serialize_ros1(laserscan(t, r), LASERSCAN))
    return path


def test_ros1_bag_dry_run(tmp_path: Path) -> None:
    bag = write_forest_bag(tmp_path / "forest.bag")
    s = summary(flightd("--dry-run", "--replay", str(bag), "--speed", "0", "--json", "-q"))
    assert s["revolutions"] == 40 and s["policy_commands"] > 0


def test_geofence_breach_in_dry_run_requests_hold(tmp_path: Path) -> None:
    r = flightd("--dry-run", "--speed", "0", "--json", "-q",
                "--set", "geofence.forward_max_m=3.5", "--set", "geofence.margin_m=0.5")
    s = summary(r)
    assert "geofence_breach" in r.stdout and s["requests"] >= 1
    assert s["final_state"] == "standby"  # handed back after the simulated HOLD
    assert "engaged → stopping" in r.stdout and "handing_back → standby" in r.stdout


def test_nan_policy_hovers_then_holds(tmp_path: Path) -> None:
    bad = write_model(tmp_path / "nan.onnx", PolicyContract(), add_nan=True)
    r = flightd("--dry-run", "--speed", "0", "--json", "-q", "--policy", str(bad))
    s = summary(r)
    assert s["policy_commands"] == 0 and s["policy_failures"] == s["revolutions"]
    assert "policy_failure" in r.stdout and s["requests"] >= 1


def test_input_errors_exit_2_without_traceback(tmp_path: Path) -> None:
    cases = [
        (("--dry-run", "--replay", str(tmp_path / "missing.bag")), "recording not found"),
        (("--dry-run", "--set", "perception.n_beams=180"),
         "policy expects 360 beams, perception gives 180"),
        (("--dry-run", "--policy", str(tmp_path / "nope.onnx")), "policy file not found"),
        (("--replay", "x.bag"), "--dry-run"),
        (("--dry-run", "--speed", "-1"), "--speed"),
    ]
    for args, words in cases:
        r = flightd(*args)
        assert r.returncode == 2 and words in r.stderr, (args, r.stderr)
        assert "Traceback" not in r.stderr


def test_dry_run_never_loads_the_vehicle_link() -> None:
    code = ("import sys\nfrom flightd.cli import main\n"
            "rc = main(['--dry-run', '--speed', '0', '-q', '--max-revolutions', '30'])\n"
            "print('VEHICLE' if 'flightd.vehicle' in sys.modules or 'mavsdk' in sys.modules "
            "else 'NO_VEHICLE', rc)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip().splitlines()[-1] == "NO_VEHICLE 0", r.stderr


def test_ctrl_c_exits_130_says_so_and_still_writes_the_summary() -> None:
    import signal
    import time

    p = subprocess.Popen([sys.executable, "-m", "flightd.cli", "--dry-run", "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        assert p.stderr is not None
        while "flightd dry-run |" not in p.stderr.readline():  # the first status line
            assert time.monotonic() < deadline and p.poll() is None
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=30)
    finally:
        p.kill()
    assert p.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    s = json.loads(out.strip().splitlines()[-1])
    assert s["interrupted"] is True and s["revolutions"] > 0
