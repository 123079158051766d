"""flightd.flightlog: every topic round-trips through a real MCAP file, the mcap library's own
indexed reader opens a complete file, and a file cut at any byte reads up to its last chunk."""

from __future__ import annotations

import json
import math
import random

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flightd import flightlog
from flightd.flightlog import TOPICS, FlightLogError, FlightLogWriter, read_flight


def sample_payloads(t: float, samples: int = 400, beams: int = 360) -> dict[str, dict]:
    """One payload per topic of :data:`TOPICS`, with the field names of its schema; values
    quantised the way the RPLIDAR reports them (angle 1/64°, distance 1/4 mm), with 1 cm of
    range noise and a few missing returns, as a real scan has."""
    k = round(t * 10)
    rng = random.Random(k)
    angles = [round((i * 360.0 / samples + rng.uniform(-0.3, 0.3)) % 360 * 64) / 64
              for i in range(samples)]
    dist = [0.0 if rng.random() < 0.05 else
            round((2.0 + 6.0 * abs(math.sin(0.05 * i + t)) + rng.gauss(0, 0.01)) * 4000) / 4000
            for i in range(samples)]
    ranges = [min((d for d in dist[j * samples // beams:(j + 1) * samples // beams + 1] if d),
                  default=8.0) for j in range(beams)]
    sec = int(t)
    return {
        "/lidar/revolution": {"t": t, "angle_cw_deg": angles, "distance_m": dist,
                              "quality": [0 if d == 0 else 47 for d in dist]},
        "/scan": {"timestamp": {"sec": sec, "nsec": int((t - sec) * 1e9)}, "frame_id": "base_link",
                  "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                           "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                  "start_angle": 0.0, "end_angle": 2 * math.pi * (beams - 1) / beams,
                  "ranges": ranges, "intensities": []},
        "/policy/observation": {"t": t, "obs": [(r - 8.0) / 8.0 for r in ranges],
                                "body_velocity": [1.0, 0.02]},
        "/policy/output": {"t": t, "raw": [0.61, -0.2], "forward": 1.22, "left": -0.4},
        "/command/limited": {"t": t, "kind": "velocity", "forward": 1.0, "left": -0.3, "up": 0.0,
                             "yaw_rate_ccw_deg_s": 0.0},
        "/command/sent": {"t": t, "kind": "velocity", "forward": 1.0, "left": -0.3, "up": 0.0,
                          "yaw_rate_ccw_deg_s": 0.0, "latency_ms": 1.1},
        "/safety/state": {"t": t, "state": "ENGAGED", "command": "policy"},
        "/safety/event": {"t": t, "kind": "transition", "from": "ARMED", "to": "ENGAGED",
                          "reason": "offboard started"},
        "/vehicle/state": {"t": t, "connected": True, "armed": True, "in_air": True,
                           "flight_mode": "OFFBOARD", "landed_state": "IN_AIR", "north_m": 3.0,
                           "east_m": -0.5, "down_m": -2.0, "vn": 1.0, "ve": 0.0, "vd": 0.0,
                           "yaw_deg": 12.5},
    }


def test_sample_payloads_have_exactly_the_schema_fields():
    """The payloads the tests record are the schema's (so a renamed field fails here)."""
    payloads = sample_payloads(1.0)
    assert set(payloads) == set(TOPICS)
    for topic, (_, schema) in TOPICS.items():
        keys = set(payloads[topic])
        assert set(schema["required"]) <= keys, topic
        assert keys <= set(schema["properties"]), topic


def _write(path, n: int = 30, flush_every: int = 5) -> list[int]:
    """A flight log of ``n`` rounds of every topic, flushed every ``flush_every`` rounds;
    returns the file size after each flush."""
    w = FlightLogWriter(path)
    w.metadata(flightlog.META_FLIGHT, {"format": flightlog.FORMAT, "reason": "test"})
    w.flush()
    sizes = [w.size()]
    for i in range(n):
        for topic, payload in sample_payloads(0.1 * i, samples=40, beams=36).items():
            w.write(topic, 1_000_000_000 + i * 100_000_000, payload)
        if (i + 1) % flush_every == 0:
            w.flush(sync=True)
            sizes.append(w.size())
    w.close()
    return sizes


def test_every_topic_round_trips(tmp_path):
    p = tmp_path / "f.mcap"
    w = FlightLogWriter(p)
    w.metadata(flightlog.META_FLIGHT, {"format": flightlog.FORMAT, "n": 3})
    sent = sample_payloads(12.5)
    for i, (topic, payload) in enumerate(sent.items()):
        w.write(topic, 5_000_000_000 + i, payload)
    w.close()
    log = read_flight(p)
    assert not log.truncated
    assert log.metadata[flightlog.META_FLIGHT] == {"format": flightlog.FORMAT, "n": "3"}
    assert [m.topic for m in log.messages] == list(sent)
    for i, m in enumerate(log.messages):
        assert m.data == sent[m.topic]
        assert m.log_time_ns == 5_000_000_000 + i


def test_non_finite_numbers_become_null(tmp_path):
    assert json.loads(flightlog.encode({"t": 1.0, "v": [math.nan, math.inf, 2.0]})) == {
        "t": 1.0, "v": [None, None, 2.0]}


def test_mcap_indexed_reader_opens_a_complete_file(tmp_path):
    """The mcap library's SeekingReader (summary, chunk index) reads every message, and each
    channel's schema is jsonschema that parses as JSON."""
    from mcap.reader import make_reader

    p = tmp_path / "f.mcap"
    _write(p, n=10)
    with open(p, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.chunk_indexes, "no chunk index"
        assert summary.statistics.message_count == 10 * len(TOPICS)
        topics = {ch.topic for ch in summary.channels.values()}
        assert topics == set(TOPICS)
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            assert ch.message_encoding == "json"
            assert schema.encoding == "jsonschema"
            assert schema.name == TOPICS[ch.topic][0]
            assert json.loads(schema.data) == TOPICS[ch.topic][1]
        n = 0
        for _, channel, message in reader.iter_messages():
            json.loads(message.data)
            assert channel.topic in TOPICS
            n += 1
        assert n == 10 * len(TOPICS)
        names = [m.name for m in reader.iter_metadata()]
        assert names == [flightlog.META_FLIGHT]


def test_a_file_cut_short_reads_up_to_its_last_chunk(tmp_path):
    """Cuts from the end of the first flush on: the messages of every chunk flushed before
    the cut come back, in order, and the log says it is truncated. Before it: one error."""
    p = tmp_path / "f.mcap"
    sizes = _write(p, n=20, flush_every=4)
    data = p.read_bytes()
    per_flush = 4 * len(TOPICS)
    full = read_flight(p).messages
    cut_file = tmp_path / "cut.mcap"
    # every byte near a chunk's end (where an off-by-one would show), a stride elsewhere
    near = {c for s in sizes for c in range(s - 48, s + 48) if 0 <= c < len(data)}
    for cut in sorted(near | set(range(0, len(data), 53))):
        cut_file.write_bytes(data[:cut])
        if cut < sizes[0]:
            with pytest.raises(FlightLogError):
                read_flight(cut_file)
            continue
        log = read_flight(cut_file)
        assert log.truncated, cut
        assert log.metadata[flightlog.META_FLIGHT]["reason"] == "test"
        flushed = sum(1 for s in sizes[1:] if s <= cut) * per_flush
        assert flushed <= len(log.messages) <= flushed + per_flush, cut
        assert len(log.messages) % per_flush == 0, cut  # whole chunks only
        assert [m.data for m in log.messages] == [m.data for m in full[:len(log.messages)]]


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_a_damaged_tail_never_raises_anything_but_flight_log_error(tmp_path, data):
    """Cut and then garbage after it (a half-written sector): read_flight returns or raises
    FlightLogError, never another exception."""
    p = tmp_path / "f.mcap"
    if not p.exists():
        _write(p, n=8, flush_every=2)
    raw = p.read_bytes()
    cut = data.draw(st.integers(0, len(raw)))
    junk = data.draw(st.binary(max_size=64))
    q = tmp_path / "damaged.mcap"
    q.write_bytes(raw[:cut] + junk)
    try:
        log = read_flight(q)
    except FlightLogError:
        return
    assert all(m.topic in TOPICS for m in log.messages)


def test_not_a_flight_log_is_one_error(tmp_path):
    with pytest.raises(FlightLogError, match="not found"):
        read_flight(tmp_path / "missing.mcap")
    (tmp_path / "x.mcap").write_bytes(b"hello world, not mcap")
    with pytest.raises(FlightLogError, match="not an MCAP file"):
        read_flight(tmp_path / "x.mcap")
    assert not flightlog.is_flight_log(tmp_path / "x.mcap")
    p = tmp_path / "f.mcap"
    _write(p, n=1)
    assert flightlog.is_flight_log(p)


def test_arrays_are_converted_when_encoded_not_when_recorded():
    """The control loop hands over numpy arrays; encode turns them into JSON: a Packed array
    into base64 float32 that reads back exactly, a float array into numbers with null where
    not finite."""
    angle = np.array([0.0, 90.015625, 359.984375])
    dist = np.array([1.25, 0.0, 15.5])
    payload = flightlog.pack_revolution(2.5, angle, dist, np.array([47, 0, 188]))
    data = json.loads(flightlog.encode(payload))
    assert isinstance(data["angle_cw_deg"], str) and isinstance(data["quality"], str)
    a, d, q = flightlog.revolution_arrays(data)
    np.testing.assert_array_equal(a, angle)
    np.testing.assert_array_equal(d, dist)
    np.testing.assert_array_equal(q, [47, 0, 188])
    scan = json.loads(flightlog.encode({"ranges": np.array([1.0000004, np.inf, 2.5]),
                                        "n": np.int64(3)}))
    assert scan == {"ranges": [1.0, None, 2.5], "n": 3}
    with pytest.raises(ValueError, match="angles but"):
        flightlog.revolution_arrays({"angle_cw_deg": flightlog.pack(angle),
                                     "distance_m": flightlog.pack(dist[:2])})
