"""flightd.telemetry over real zenoh sessions on loopback (peer mode, explicit endpoints,
scouting off): roundtrip, liveliness, never blocking, degrading to a no-op, and the proof that
nothing received can act on the drone unless abort is enabled — and then only on its abort key."""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pytest
from testlib import free_tcp_port, wait_for
from testlib import zenoh_peer as laptop_session

from flightd.telemetry import (
    KINDS,
    Telemetry,
    TelemetryConfig,
    decode_sample,
    encode_sample,
    scan_payload,
)


@pytest.fixture
def drone_port():
    return free_tcp_port()


def make_drone(port: int, **kw) -> Telemetry:
    t = Telemetry(TelemetryConfig(listen=(f"tcp/127.0.0.1:{port}",), **kw))
    assert t.active
    return t


def test_roundtrip_every_kind_and_liveliness(drone_port):
    drone = make_drone(drone_port)
    laptop = laptop_session(drone_port)
    got: list[tuple[str, dict]] = []
    alive: list[str] = []
    try:
        laptop.declare_subscriber(
            "flightd/drone1/**",
            lambda s: got.append((str(s.key_expr), decode_sample(s.payload.to_bytes()))),
        )
        laptop.liveliness().declare_subscriber(
            "flightd/*/alive",
            lambda s: alive.append(f"{str(s.kind).split('.')[-1]}:{s.key_expr}"),
            history=True,
        )
        assert wait_for(lambda: alive == ["PUT:flightd/drone1/alive"])
        time.sleep(0.2)  # let the subscriber's interest reach the drone's publishers
        ranges = np.array([1.0, math.inf, 2.0004, np.nan], dtype=np.float32)
        drone.publish("scan", scan_payload(ranges, 0.0, math.pi / 2, t=12.5))
        for kind in KINDS[1:]:
            drone.publish(kind, {"kind_was": kind, "x": np.float32(1.5), "bad": math.nan})
        assert wait_for(lambda: len(got) == len(KINDS))
        keys = [k for k, _ in got]
        assert keys == [f"flightd/drone1/{k}" for k in KINDS]
        scan = got[0][1]["data"]
        assert scan["ranges"] == [1.0, None, 2.0, None] and scan["t"] == 12.5
        assert got[1][1]["data"] == {"kind_was": "command", "x": 1.5, "bad": None}
        assert [e["seq"] for _, e in got] == list(range(1, len(KINDS) + 1))
        assert drone.stats()["published"] == len(KINDS)
        drone.close()
        assert wait_for(lambda: alive[-1] == "DELETE:flightd/drone1/alive")
    finally:
        drone.close()
        laptop.close()


def test_publish_never_blocks_and_counts_drops(drone_port):
    drone = make_drone(drone_port, queue_size=4)
    gate = threading.Event()
    real = drone._publishers["stats"]

    class Stalled:  # a zenoh put that hangs (e.g. a congested link)
        def put(self, data):
            gate.wait(5)
            real.put(data)

    drone._publishers["stats"] = Stalled()
    try:
        t0 = time.monotonic()
        for i in range(100):
            drone.publish("stats", {"i": i})
        elapsed = time.monotonic() - t0
        st = drone.stats()
        assert st["dropped"] >= 100 - 4 - 1  # queue of 4 plus the one in the stalled put
        assert elapsed < 1.0  # generous: 100 non-blocking calls; a blocking put would take 5 s+
        gate.set()
    finally:
        drone.close()


def test_unopenable_zenoh_is_a_silent_no_op():
    dead = TelemetryConfig(mode="client", connect=(f"tcp/127.0.0.1:{free_tcp_port()}",))
    t = Telemetry(dead)
    assert not t.active
    t.publish("scan", {"ranges": [1.0]})  # no exception, nothing happens
    assert t.stats()["published"] == 0
    t.close()
    off = Telemetry(TelemetryConfig(enabled=False))
    assert not off.active
    off.close()


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"vehicle_id": "a/b"}, "vehicle_id"),
        ({"vehicle_id": "**"}, "vehicle_id"),
        ({"mode": "router"}, "telemetry.mode"),
        ({"listen": ("127.0.0.1:7447",)}, "telemetry.listen endpoint"),
        ({"mode": "client"}, "needs at least one"),
        ({"queue_size": 0}, "queue_size"),
    ],
)
def test_bad_config_names_the_key(kw, needle):
    with pytest.raises(ValueError, match=needle):
        TelemetryConfig(**kw)


def test_encoding_is_strict_json():
    raw = encode_sample("stats", {"v": float("inf"), "a": np.arange(3)}, 7, 1.0)
    assert json.loads(raw) == {
        "seq": 7,
        "stamp": 1.0,
        "kind": "stats",
        "data": {"v": None, "a": [0, 1, 2]},
    }
    with pytest.raises(ValueError, match="not JSON"):
        decode_sample(b"\xff")


ATTACK_KEYS = [
    "flightd/drone1/abort",
    "flightd/drone1/command",
    "flightd/drone1/vehicle",
    "flightd/drone1/safety",
    "flightd/drone1/abort/now",
    "flightd/drone2/abort",
    "flightd/abort",
    "abort",
]


def test_no_key_can_reach_the_drone_without_abort_enabled(drone_port):
    drone = make_drone(drone_port)
    laptop = laptop_session(drone_port)
    try:
        # the link is up: the laptop sees the drone's liveliness token
        seen: list[str] = []
        laptop.liveliness().declare_subscriber(
            "flightd/**", lambda s: seen.append(str(s.key_expr)), history=True
        )
        assert wait_for(lambda: seen)
        pubs = [laptop.declare_publisher(k) for k in ATTACK_KEYS]
        time.sleep(0.3)
        for _ in range(5):
            for p in pubs:
                p.put(b"stop")
            for k in ATTACK_KEYS:
                laptop.put(k, b"move")
        time.sleep(0.3)
        assert not drone.abort_requested
        # and not by luck: the drone declares no subscriber, so nothing on any key matches
        assert drone._subscribers == []
        assert not any(p.matching_status.matching for p in pubs)
    finally:
        drone.close()
        laptop.close()


def test_abort_enabled_only_its_own_key_sets_abort(drone_port):
    reasons: list[str] = []
    drone = make_drone(drone_port, abort_enabled=True, vehicle_id="drone1")
    drone._on_abort = reasons.append
    laptop = laptop_session(drone_port)
    try:
        pubs = {k: laptop.declare_publisher(k) for k in ATTACK_KEYS}
        assert wait_for(lambda: pubs["flightd/drone1/abort"].matching_status.matching)
        for k, p in pubs.items():
            if k != "flightd/drone1/abort":
                p.put(b"move")
        time.sleep(0.3)
        assert not drone.abort_requested
        assert [k for k, p in pubs.items() if p.matching_status.matching] == [
            "flightd/drone1/abort"
        ]
        pubs["flightd/drone1/abort"].put(b"pilot pressed abort")
        assert wait_for(lambda: drone.abort_requested)
        assert drone.abort_reason == "pilot pressed abort" and reasons == ["pilot pressed abort"]
    finally:
        drone.close()
        laptop.close()
