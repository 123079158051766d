"""Capture files (format, errors) and replay through the real decoder; the CLI."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rplidar_driver import Lidar
from rplidar_driver.capture import (
    MAGIC,
    META,
    RX,
    TX,
    CaptureWriter,
    read_capture,
    replay_scans,
)
from rplidar_driver.cli import main, room_range_fn
from rplidar_driver.emulator import Emulator
from rplidar_driver.errors import CaptureFormatError

DATA = Path(__file__).parent / "data" / "rplidar"


def test_capture_roundtrip_and_replay_equals_live(tmp_path: Path) -> None:
    path = tmp_path / "live.rplcap"
    room = room_range_fn()
    with Emulator(room, personality="A2M12") as emu, CaptureWriter(path, {"note": "t"}) as cap, \
            Lidar(emu.path, baud=256000, mode="Boost", capture=cap) as lidar:
        live = list(lidar.iter_scans(max_count=3))
    c = read_capture(path)
    assert c.header["format"] == "rplcap" and c.header["note"] == "t"
    assert {r.direction for r in c.records} == {RX, TX, META}
    assert c.records[0].direction == TX and c.records[0].data[:2] == b"\xa5\x25"  # STOP first
    stats: dict = {}
    replayed = list(replay_scans(path, stats_out=stats))
    assert len(replayed) >= 3 and stats["revolutions"] == len(replayed)
    for a, b in zip(live, replayed[:3]):
        np.testing.assert_array_equal(a.angle_deg, b.angle_deg)
        np.testing.assert_array_equal(a.distance_m, b.distance_m)
        np.testing.assert_array_equal(a.t_sample, b.t_sample)
        assert a.mode == b.mode == "Boost"


def test_replay_realtime_follows_recorded_timing(tmp_path: Path) -> None:
    raw = (DATA / "pyrplidar_express_legacy_0x82_5capsules.bin").read_bytes()
    path = tmp_path / "rt.rplcap"
    with CaptureWriter(path) as w:
        w.write_rx(b"\xa5\x5a\x54\x00\x00\x40\x82", t=100.0)
        for i in range(5):
            w.write_rx(raw[i * 84:(i + 1) * 84], t=100.0 + 0.1 * (i + 1))
    t0 = time.monotonic()
    stats: dict = {}
    assert list(replay_scans(path, realtime=True, stats_out=stats)) == []  # < 1 revolution
    assert time.monotonic() - t0 >= 0.45
    assert stats["samples"] == 128 and stats["bytes_skipped"] == 0


def test_raw_dump_without_descriptor_via_answer_type(tmp_path: Path) -> None:
    raw = (DATA / "pyrplidar_ultra_0x84_5capsules.bin").read_bytes()
    path = tmp_path / "raw.rplcap"
    with CaptureWriter(path) as w:
        w.write_rx(raw, t=1.0)
    stats: dict = {}
    list(replay_scans(path, answer_type=0x84, stats_out=stats))
    assert stats["samples"] == 384


@pytest.mark.parametrize(("content", "match"), [
    (b"", "bad magic"), (b"NOTACAPTURE_FILE", "bad magic"),
    (MAGIC[:7] + b"\x09" + struct.pack("<I", 2) + b"{}", "version 9"),
    (MAGIC + struct.pack("<I", 99) + b"{}", "past the end"),
    (MAGIC + struct.pack("<I", 2) + b"[]", "not a JSON object"),
    (MAGIC + struct.pack("<I", 1) + b"{", "not JSON"),
    (MAGIC + struct.pack("<I", 2) + b"{}" + struct.pack("<dBI", 1.0, 7, 0), "direction 7"),
])
def test_capture_format_errors_are_precise(tmp_path: Path, content: bytes, match: str) -> None:
    p = tmp_path / "bad.rplcap"
    p.write_bytes(content)
    with pytest.raises(CaptureFormatError, match=match):
        read_capture(p)
    with pytest.raises(CaptureFormatError, match="cannot read"):
        read_capture(tmp_path / "missing.rplcap")


def test_truncated_last_record_is_ignored(tmp_path: Path) -> None:
    p = tmp_path / "cut.rplcap"
    with CaptureWriter(p) as w:
        w.write_rx(b"abc", t=1.0)
        w.write_rx(b"defgh", t=2.0)
    p.write_bytes(p.read_bytes()[:-2])
    assert [r.data for r in read_capture(p).records] == [b"abc"]


# --- CLI ------------------------------------------------------------------------------------
def test_cli_device_commands_scan_json_record_replay(tmp_path: Path, capsys) -> None:
    with Emulator(room_range_fn(), personality="A2M8") as emu:
        assert main(["info", "--port", emu.path, "--json"]) == 0
        info = json.loads(capsys.readouterr().out)
        assert info["model_name"] == "A2M8" and info["baud"] == 115200
        assert main(["health", "--port", emu.path, "--baud", "115200"]) == 0
        assert "status_name: Good" in capsys.readouterr().out
        assert main(["modes", "--port", emu.path, "--baud", "115200", "--json"]) == 0
        modes = json.loads(capsys.readouterr().out)
        assert [m["name"] for m in modes["modes"]][-1] == "Sensitivity"
        assert main(["scan", "--port", emu.path, "--baud", "115200", "--mode", "Express",
                     "--count", "2", "--json"]) == 0
        lines = capsys.readouterr().out.strip().splitlines()
        assert len(lines) == 2
        obj = json.loads(lines[0])
        assert set(obj) == {"t", "angle_deg", "distance_m", "quality"}
        assert len(obj["angle_deg"]) == len(obj["distance_m"]) == len(obj["quality"]) == 400
        assert all(0 <= a < 360 for a in obj["angle_deg"])
        cap = tmp_path / "rec.rplcap"
        assert main(["record", str(cap), "--port", emu.path, "--baud", "115200",
                     "--mode", "Boost", "--count", "2"]) == 0
        capsys.readouterr()
    assert main(["replay", str(cap), "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) >= 2
    assert len(json.loads(lines[0])["distance_m"]) == 800


def test_cli_errors_are_one_line(tmp_path: Path, capsys) -> None:
    assert main(["info", "--port", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rplidar: error: cannot open") and "Traceback" not in err
    (tmp_path / "x.rplcap").write_bytes(b"junk")
    assert main(["replay", str(tmp_path / "x.rplcap")]) == 2
    assert "not an RPLCAP capture" in capsys.readouterr().err
    assert main(["emulate", "--personality", "A9"]) == 2
    assert "unknown personality" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["scan", "--count", "0"])


def test_cli_emulate_prints_path_and_stops_on_sigterm() -> None:
    proc = subprocess.Popen([sys.executable, "-m", "rplidar_driver.cli", "emulate",
                             "--personality", "A2M8", "--range", "2.0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        path = proc.stdout.readline().strip()
        assert os.path.exists(path)
        with Lidar(path, baud=115200, mode="Standard") as lidar:
            s = next(lidar.iter_scans())
        np.testing.assert_allclose(s.distance_m[s.valid], 2.0, atol=0.002)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert not os.path.exists(path)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
