"""flightd.recorder: real flight logs in tmp_path written by the real writer thread — pre-roll,
linger, one file per flight, the size budget, disk errors, a full queue, a kill -9 mid-flight."""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import threading
from datetime import datetime
from pathlib import Path

import pytest
from test_flightlog import sample_payloads
from testlib import wait_for

from flightd import __version__, flightlog
from flightd.flightlog import TOPICS, read_flight
from flightd.recorder import (
    FILE_GLOB,
    NullRecorder,
    Recorder,
    RecorderConfig,
    RecorderConfigError,
    flight_logs,
)

ROOT = Path(__file__).resolve().parents[1]
META = {flightlog.META_CONFIG: {"yaml": "recorder:\n  max_mb: 10\n"},
        flightlog.META_POLICY: {"path": "policy.onnx", "sha256": "ab" * 32}}


class FakeClock:
    """The daemon clock, moved by the test (the writer's flush and linger deadlines use it)."""

    def __init__(self, now: float = 100.0) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


def make(tmp_path, clock=None, **kw) -> Recorder:
    kw.setdefault("linger_s", 0.0)
    cfg = RecorderConfig(dir=str(tmp_path / "flights"), **kw)
    return Recorder(cfg, metadata=META, **({"clock": clock} if clock else {}))


def idle(rec: Recorder) -> None:
    """Wait until the writer has taken every queued message."""
    assert wait_for(lambda: rec.stats["queued"] == 0, 10), rec.stats


def state(t: float, s: str = "ENGAGED") -> dict:
    return {"t": t, "state": s, "command": "policy"}


# ---------------------------------------------------------------------------- config
def test_default_dir_is_the_service_state_directory_then_xdg_then_home():
    cfg = RecorderConfig()
    assert cfg.resolved_dir({"STATE_DIRECTORY": "/var/lib/flightd", "HOME": "/h"}) == Path(
        "/var/lib/flightd/flights")
    assert cfg.resolved_dir({"STATE_DIRECTORY": "/var/lib/flightd:/var/lib/other"}) == Path(
        "/var/lib/flightd/flights")
    assert cfg.resolved_dir({"XDG_STATE_HOME": "/x", "HOME": "/h"}) == Path("/x/flightd/flights")
    assert cfg.resolved_dir({"HOME": "/h"}) == Path("/h/.local/state/flightd/flights")
    assert RecorderConfig(dir="/data/f").resolved_dir({"STATE_DIRECTORY": "/s"}) == Path("/data/f")


@pytest.mark.parametrize("field,value", [("max_mb", 0.0), ("flush_s", 0.0), ("preroll_s", -1.0),
                                         ("linger_s", 500.0), ("queue_size", 1)])
def test_bad_settings_name_their_field(field, value):
    with pytest.raises(RecorderConfigError) as e:
        RecorderConfig(**{field: value})
    assert e.value.field_name == field and str(value) in str(e.value)


def test_null_recorder_has_the_interface(tmp_path):
    n = NullRecorder()
    n.record("/scan", 1.0, {})
    n.set_active(True, 1.0, "armed")
    n.close()
    rec = make(tmp_path)
    rec.close()
    assert n.stats == rec.stats == {"files": 0, "paths": [], "messages": 0, "dropped": 0,
                                    "bytes": 0, "errors": 0, "current": None, "queued": 0}


# ---------------------------------------------------------------------------- one flight
def test_a_flight_holds_every_topic_its_metadata_and_opens_in_the_indexed_reader(tmp_path):
    from mcap.reader import make_reader

    rec = make(tmp_path, FakeClock(0.0))
    rec.set_active(True, 0.0, "armed")
    sent = []
    for i in range(5):
        for topic, payload in sample_payloads(0.1 * i).items():
            rec.record(topic, 0.1 * i, payload)
            sent.append((topic, payload))
    idle(rec)
    rec.set_active(False, 0.5, "disarmed")
    rec.close()
    rec.close()  # idempotent
    (path,) = flight_logs(tmp_path / "flights")
    s = rec.stats
    assert s["files"] == 1 and s["messages"] == len(sent) and s["dropped"] == 0
    assert s["errors"] == 0 and s["current"] is None and s["bytes"] == path.stat().st_size

    log = read_flight(path)
    assert not log.truncated
    assert [(m.topic, m.data) for m in log.messages] == [
        (t, json.loads(flightlog.encode(p))) for t, p in sent]
    assert {m.topic for m in log.messages} == set(TOPICS)
    flight = log.metadata[flightlog.META_FLIGHT]
    assert flight["format"] == flightlog.FORMAT and flight["reason"] == "armed"
    assert flight["flightd_version"] == __version__ and flight["hostname"] == socket.gethostname()
    start = datetime.fromisoformat(flight["start_utc"].replace("Z", "+00:00"))
    assert start.utcoffset().total_seconds() == 0
    assert path.name == f"flight-{start:%Y%m%dT%H%M%S}Z-0001.mcap"
    assert log.metadata[flightlog.META_CONFIG] == META[flightlog.META_CONFIG]
    assert log.metadata[flightlog.META_POLICY] == META[flightlog.META_POLICY]
    # log time: the daemon clock moved onto the wall clock at the start of the file
    t0 = log.messages[0].log_time_ns
    assert abs(t0 / 1e9 - start.timestamp()) < 1.0
    assert log.messages[-1].log_time_ns - t0 == pytest.approx(0.4e9, abs=2e6)

    with open(path, "rb") as f:  # a complete file: the mcap library's own indexed reader
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert summary.statistics.message_count == len(sent)
        assert sum(1 for _ in reader.iter_messages()) == len(sent)
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data) == TOPICS[ch.topic][1]


def test_preroll_keeps_what_came_just_before_and_linger_what_came_after(tmp_path):
    clock = FakeClock(10.0)
    rec = make(tmp_path, clock, preroll_s=1.0, linger_s=2.0)
    for i in range(30):  # 10.05 ... 12.95
        rec.record("/safety/state", 10.05 + 0.1 * i, state(10.05 + 0.1 * i, "IDLE"))
    clock.now = 13.0
    rec.set_active(True, 13.0, "armed")
    rec.record("/safety/state", 13.05, state(13.05))
    idle(rec)
    assert wait_for(lambda: rec.stats["current"] is not None)
    rec.set_active(False, 13.1, "disarmed")
    idle(rec)
    clock.now = 14.5  # inside the linger: still recording
    rec.record("/vehicle/state", 14.5, sample_payloads(14.5)["/vehicle/state"])
    idle(rec)
    assert wait_for(lambda: rec.stats["messages"] == 12)
    assert rec.stats["current"] is not None
    clock.now = 15.2  # linger over: the file ends without close()
    assert wait_for(lambda: rec.stats["current"] is None)
    rec.record("/safety/state", 15.3, state(15.3, "IDLE"))  # after the end: in no file
    idle(rec)
    rec.close()
    (path,) = flight_logs(tmp_path / "flights")
    log = read_flight(path)
    assert not log.truncated
    ts = [m.data["t"] for m in log.messages]
    assert ts == pytest.approx([12.05 + 0.1 * i for i in range(10)] + [13.05, 14.5])


def test_each_flight_is_its_own_file_and_names_sort_by_start(tmp_path):
    rec = make(tmp_path)
    for n in range(3):
        rec.set_active(True, float(n), f"flight {n}")
        rec.record("/safety/state", n + 0.5, state(n + 0.5))
        idle(rec)
        rec.set_active(False, n + 0.9, "disarmed")
        assert wait_for(lambda: rec.stats["current"] is None)
    rec.close()
    paths = flight_logs(tmp_path / "flights")
    assert len(paths) == 3 and rec.stats["files"] == 3
    assert [read_flight(p).metadata[flightlog.META_FLIGHT]["reason"] for p in paths] == [
        "flight 0", "flight 1", "flight 2"]
    assert [read_flight(p).messages[-1].data["t"] for p in paths] == [0.5, 1.5, 2.5]


def test_a_new_flight_during_the_linger_starts_a_new_file(tmp_path):
    clock = FakeClock()
    rec = make(tmp_path, clock, linger_s=30.0)
    rec.set_active(True, 100.0, "armed")
    rec.record("/safety/state", 100.1, state(100.1))
    rec.set_active(False, 100.2, "disarmed")
    rec.set_active(True, 100.3, "armed again")
    rec.record("/safety/state", 100.4, state(100.4))
    idle(rec)
    assert wait_for(lambda: rec.stats["files"] == 2)
    rec.close()
    first, second = flight_logs(tmp_path / "flights")
    assert [m.data["t"] for m in read_flight(first).messages] == [100.1]
    log = read_flight(second)  # the pre-roll repeats the first file's end
    assert log.metadata[flightlog.META_FLIGHT]["reason"] == "armed again"
    assert [m.data["t"] for m in log.messages] == [100.1, 100.4]


def test_bad_messages_are_counted_and_recording_goes_on(tmp_path, caplog):
    rec = make(tmp_path)
    rec.set_active(True, 0.0, "armed")
    rec.record("/no/such/topic", 0.1, {"t": 0.1})
    rec.record("/safety/state", float("nan"), state(0.2))
    rec.record("/safety/state", 0.3, {"t": 0.3, "state": object(), "command": "x"})
    rec.record("/safety/state", 0.4, state(0.4))
    idle(rec)
    rec.close()
    assert rec.stats["errors"] == 3 and rec.stats["messages"] == 1
    (path,) = flight_logs(tmp_path / "flights")
    assert [m.data["t"] for m in read_flight(path).messages] == [0.4]
    assert "/no/such/topic" in caplog.text and "not JSON" in caplog.text


# ---------------------------------------------------------------------------- crash safety
def test_a_recorded_file_cut_short_reads_up_to_its_last_flush(tmp_path):
    clock = FakeClock()
    rec = make(tmp_path, clock, flush_s=0.1)
    rec.set_active(True, 100.0, "armed")
    for k in range(6):
        for i in range(5):
            t = 100.0 + 0.1 * (5 * k + i)
            for topic, p in sample_payloads(t, samples=100, beams=90).items():
                rec.record(topic, t, p)
        n = (k + 1) * 5 * len(TOPICS)
        assert wait_for(lambda n=n: rec.stats["messages"] == n)  # all written, then
        clock.now += 0.5  # a flush: one chunk per round
        path = Path(rec.stats["current"])
        assert wait_for(lambda n=n, path=path: len(read_flight(path).messages) == n)  # a chunk
    rec.close()
    data = path.read_bytes()
    full = read_flight(path).messages
    counts = []
    cut_file = tmp_path / "cut.mcap"
    for cut in range(0, len(data), 97):
        cut_file.write_bytes(data[:cut])
        try:
            log = read_flight(cut_file)
        except flightlog.FlightLogError:
            assert not counts, f"cut at {cut}: unreadable after a readable cut"
            continue  # inside the header and metadata, written the moment the flight starts
        assert log.truncated
        assert log.metadata[flightlog.META_FLIGHT]["reason"] == "armed"
        assert [m.data for m in log.messages] == [m.data for m in full[:len(log.messages)]]
        assert len(log.messages) % (5 * len(TOPICS)) == 0  # whole flushes only
        counts.append(len(log.messages))
    assert counts == sorted(counts) and counts[-1] >= len(full) - 5 * len(TOPICS)


_RECORDING_CHILD = textwrap.dedent("""
    import sys, time
    from flightd.recorder import Recorder, RecorderConfig
    rec = Recorder(RecorderConfig(dir=sys.argv[1], flush_s=float(sys.argv[2])), metadata={})
    rec.set_active(True, time.monotonic(), "armed")
    i = 0
    while True:
        t = time.monotonic()
        rec.record("/safety/state", t, {"t": t, "state": "ENGAGED", "command": str(i)})
        if i % 10 == 0:
            print(i, t, flush=True)
        i += 1
        time.sleep(0.005)
""")


@pytest.mark.slow
def test_kill_9_mid_flight_loses_at_most_a_flush_interval(tmp_path):
    flush_s = 0.25
    d = tmp_path / "flights"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    child = subprocess.Popen([sys.executable, "-c", _RECORDING_CHILD, str(d), str(flush_s)],
                             stdout=subprocess.PIPE, text=True, env=env)
    try:
        first = last = None
        for line in child.stdout:
            i, t = line.split()
            last = (int(i), float(t))
            first = first or last
            if last[1] - first[1] > 2.0:
                break
        child.send_signal(signal.SIGKILL)
    finally:
        child.kill()
        child.wait(10)
    assert last is not None, "the recording process printed nothing"
    (path,) = flight_logs(d)
    log = read_flight(path)
    assert log.truncated  # no footer: it was killed
    got = [int(m.data["command"]) for m in log.messages]
    assert got == list(range(len(got)))  # nothing missing before the loss
    lost_s = last[1] - log.messages[-1].data["t"]
    assert lost_s <= flush_s + 0.5, f"lost {lost_s:.2f} s (flush_s {flush_s})"


# ---------------------------------------------------------------------------- the budget
def test_the_budget_removes_the_oldest_first_and_never_the_current_file(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="flightd.recorder")
    d = tmp_path / "flights"
    d.mkdir()
    old = ["flight-20200101T000000Z-0001.mcap", "flight-20200101T000000Z-0002.mcap",
           "flight-20990101T000000Z-0001.mcap"]  # the last: a clock that was wrong then
    for name in old:
        (d / name).write_bytes(os.urandom(40_000))
    (d / "notes.txt").write_bytes(b"x" * 200_000)  # not a flight log: not counted, kept
    clock = FakeClock()
    rec = make(tmp_path, clock, max_mb=0.1, flush_s=0.1)
    rec.set_active(True, 100.0, "armed")
    assert wait_for(lambda: rec.stats["current"] is not None)
    current = Path(rec.stats["current"])
    assert not (d / old[0]).exists() and (d / old[1]).exists()  # 120 kB → 80 kB before it
    seen_both = False
    t = 100.0
    while rec.stats["current"] is not None and t < 200:
        for _ in range(5):
            t += 0.1
            rec.record("/lidar/revolution", t, sample_payloads(t)["/lidar/revolution"])
        idle(rec)
        size = current.stat().st_size
        clock.now += 0.2  # a flush, and the budget looked at
        assert wait_for(lambda size=size: rec.stats["current"] is None
                        or current.stat().st_size > size)
        if (d / old[2]).exists() and not (d / old[1]).exists() and current.exists():
            seen_both = True
    rec.close()
    assert seen_both  # the oldest went first while the newest stayed
    assert rec.stats["current"] is None and current.exists()  # stopped, kept
    assert sorted(p.name for p in d.iterdir()) == sorted([current.name, "notes.txt"])
    removed = [r.getMessage() for r in caplog.records if "removed" in r.getMessage()]
    assert [next(n for n in old if n in msg) for msg in removed] == old
    assert any("alone is over the budget" in r.getMessage() and r.levelno == logging.WARNING
               for r in caplog.records)
    log = read_flight(current)  # the stopped flight ends cleanly
    assert not log.truncated and len(log.messages) >= 5


# ---------------------------------------------------------------------------- disk errors
def test_a_directory_that_cannot_be_created_warns_once_and_never_raises(tmp_path, caplog):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    rec = Recorder(RecorderConfig(dir=str(blocker / "flights"), linger_s=0.0), metadata={})
    for n in range(2):
        rec.set_active(True, float(n), "armed")
        rec.record("/safety/state", n + 0.1, state(n + 0.1))
        idle(rec)
        assert wait_for(lambda n=n: rec.stats["errors"] == n + 1)
        rec.set_active(False, n + 0.2, "disarmed")
    rec.close()
    assert rec.stats["files"] == 0 and rec.stats["current"] is None
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1, warnings  # the second flight's failure is the same one
    assert str(blocker / "flights") in warnings[0] and "Not a directory" in warnings[0]


def test_an_install_without_mcap_warns_once_and_never_raises(tmp_path, monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "mcap.writer", None)  # import mcap.writer → ImportError
    rec = make(tmp_path)
    rec.set_active(True, 0.0, "armed")
    rec.record("/safety/state", 0.1, state(0.1))
    assert wait_for(lambda: rec.stats["errors"] == 1)
    rec.close()
    (w,) = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert "pip install mcap" in w and rec.stats["files"] == 0


def _mount_tmpfs(mnt: Path, options: str) -> None:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root and mount(8): disk-full / read-only untested")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()}): untested")


@pytest.fixture
def tmpfs(tmp_path):
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    mounted = []

    def mount(options: str) -> Path:
        _mount_tmpfs(mnt, options)
        mounted.append(mnt)
        return mnt

    yield mount
    for m in mounted:
        subprocess.run(["umount", str(m)], capture_output=True)


def test_a_read_only_disk_warns_with_the_path_and_the_flight_goes_on(tmpfs, caplog):
    mnt = tmpfs("size=1m")
    (mnt / "flights").mkdir()
    subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
    rec = Recorder(RecorderConfig(dir=str(mnt / "flights")), metadata={})
    rec.set_active(True, 0.0, "armed")
    rec.record("/safety/state", 0.1, state(0.1))
    assert wait_for(lambda: rec.stats["errors"] == 1)
    rec.record("/safety/state", 0.2, state(0.2))  # still never raises
    rec.close()
    (w,) = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert str(mnt / "flights" / "flight-") in w and "Read-only file system" in w
    assert list((mnt / "flights").iterdir()) == []


def test_a_full_disk_stops_the_flights_recording_and_keeps_what_was_written(tmpfs, caplog):
    mnt = tmpfs("size=96k")
    clock = FakeClock()
    rec = Recorder(RecorderConfig(dir=str(mnt / "flights"), flush_s=0.1), metadata={},
                   clock=clock)
    rec.set_active(True, 100.0, "armed")
    t = 100.0
    while rec.stats["errors"] == 0 and t < 200:
        t += 0.1
        rec.record("/lidar/revolution", t, sample_payloads(t)["/lidar/revolution"])
        idle(rec)
        clock.now += 0.1
    assert rec.stats["errors"] == 1 and rec.stats["current"] is None
    rec.record("/lidar/revolution", t + 0.1, sample_payloads(t)["/lidar/revolution"])
    idle(rec)
    rec.close()
    assert rec.stats["errors"] == 1  # stopped: no line per message
    (w,) = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert "No space left on device" in w and str(mnt / "flights" / "flight-") in w
    (path,) = flight_logs(mnt / "flights")
    log = read_flight(path)
    assert log.truncated and len(log.messages) >= 5  # the flushed chunks stand


# ---------------------------------------------------------------------------- never in the way
def test_a_full_queue_drops_and_counts_and_never_blocks(tmp_path, monkeypatch, caplog):
    """The writer is held inside encode() on an Event; the queue fills; record() and
    set_active() still return (in a thread joined with a timeout) and every extra message is
    counted as dropped."""
    entered, release = threading.Event(), threading.Event()
    real_encode = flightlog.encode

    def held_encode(payload):
        entered.set()
        release.wait(30)
        return real_encode(payload)

    monkeypatch.setattr(flightlog, "encode", held_encode)
    rec = make(tmp_path, queue_size=16)
    rec.set_active(True, 0.0, "armed")
    rec.record("/safety/state", 0.0, state(0.0))
    assert entered.wait(10), "the writer never reached encode()"
    for i in range(16):
        rec.record("/safety/state", 0.01 * (i + 1), state(0.01 * (i + 1)))
    assert rec.stats["queued"] == 16 and rec.stats["dropped"] == 0

    def flood():
        for i in range(500):
            rec.record("/safety/state", 1.0 + i, state(1.0 + i))
        rec.set_active(False, 2.0, "disarmed")
        rec.set_active(True, 2.1, "armed")

    caller = threading.Thread(target=flood)
    caller.start()
    caller.join(10)
    blocked = caller.is_alive()
    release.set()
    assert not blocked, "record() blocked on a full queue"
    assert rec.stats["dropped"] == 500
    rec.close()
    paths = flight_logs(tmp_path / "flights")
    assert sum(len(read_flight(p).messages) for p in paths[:1]) == 17
    dropped = [r.getMessage() for r in caplog.records if "dropped" in r.getMessage()]
    assert len(dropped) == 1 and "500" in dropped[0]


def test_record_and_set_active_never_raise_after_close(tmp_path):
    rec = make(tmp_path)
    rec.close()
    rec.record("/safety/state", 1.0, state(1.0))
    rec.set_active(True, 1.0, "armed")
    rec.set_active("not a bool", "not a time", None)
    assert not (tmp_path / "flights").exists()
    assert list(tmp_path.glob(FILE_GLOB)) == []


# ---------------------------------------------------------------------------- the size of a flight
#: Messages per second of a flight: revolutions, scans, decisions and commands at the 10 Hz
#: scan rate, the vehicle state at 30 Hz (MAVSDK's position stream), an event every 10 s.
RATES_HZ = {"/lidar/revolution": 10, "/scan": 10, "/policy/observation": 10,
            "/policy/output": 10, "/command/limited": 10, "/command/sent": 10,
            "/safety/state": 10, "/vehicle/state": 30, "/safety/event": 0.1}
assert set(RATES_HZ) == set(TOPICS)


def record_synthetic_flight(directory: Path, seconds: int) -> tuple[Path, float]:
    """``seconds`` of a synthetic flight (400-sample revolutions, 360 beams) at RATES_HZ, one
    flush a second; returns the file and the process CPU seconds it took."""
    import time

    clock = FakeClock(1000.0)
    rec = Recorder(RecorderConfig(dir=str(directory), linger_s=0.0), metadata=META, clock=clock)
    flight = []  # built first: only recording is timed
    for s in range(seconds):
        second = []
        for step in range(30):  # 30 Hz ticks
            t = 1000.0 + s + step / 30
            payloads = sample_payloads(t)
            second += [(topic, t, payloads[topic]) for topic, hz in RATES_HZ.items()
                       if (s * 30 + step) % round(30 / hz) == 0]
        flight.append(second)
    cpu0 = time.process_time()
    rec.set_active(True, clock.now, "armed")
    for s, second in enumerate(flight):
        for topic, t, payload in second:
            rec.record(topic, t, payload)
        idle(rec)
        clock.now = 1000.0 + s + 1  # one flush per second, as on the drone
    rec.set_active(False, clock.now, "disarmed")
    rec.close()
    cpu = time.process_time() - cpu0
    (path,) = flight_logs(directory)
    return path, cpu


def test_a_synthetic_flight_fits_the_default_budget_for_hours(tmp_path):
    seconds = 30
    path, cpu = record_synthetic_flight(tmp_path / "flights", seconds)
    log = read_flight(path)
    assert not log.truncated
    assert len(log.topic("/lidar/revolution")) == 10 * seconds
    rate = path.stat().st_size / seconds
    hours = RecorderConfig().max_mb * 1e6 / rate / 3600
    print(f"synthetic 10 Hz flight: {rate / 1e3:.1f} kB/s, {hours:.1f} h in max_mb="
          f"{RecorderConfig().max_mb:g}; {cpu / seconds * 100:.1f} % of a core (recorded, "
          "encoded, compressed, written, synced)")
    assert hours >= 2.0, f"{rate / 1e3:.1f} kB/s: the default budget holds {hours:.1f} h"
