"""flightd-monitor --foxglove: the drone's telemetry, published over real Zenoh on loopback by
flightd's own Telemetry, reaches a real WebSocket client speaking the Foxglove protocol — the
advertised channels, a LaserScan decoded with the protobuf schema the server advertised, the
track in the ENU world frame — and the shipped layout names only topics the server advertises."""

from __future__ import annotations

import asyncio
import base64
import json
import math
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from testlib import free_tcp_port

from flightd.foxglove_live import MISSING_EXTRA, TOPICS, enu_pose, parse_endpoint
from flightd.telemetry import Telemetry, TelemetryConfig, scan_payload
from flightd.vehicle_state import VehicleState

pytest.importorskip("foxglove", reason="needs foxglove-sdk (the foxglove extra)")
websockets = pytest.importorskip("websockets", reason="needs the websockets package")

ROOT = Path(__file__).resolve().parents[1]
SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk's server speaks
MESSAGE_DATA = 0x01  # binary opcode: u32 subscription id, u64 log time (ns), payload

# what the drone publishes: ranges on the 1 mm grid the telemetry rounds to, one gap
RANGES = np.round(1.0 + 0.013 * np.arange(360), 3)
RANGES[10] = np.nan
# 72 sectors at 5°: unknown at the nose, 1.25 m at 90° clockwise (right), free elsewhere
SECTORS = [1001] * 72
SECTORS[0], SECTORS[18] = 65535, 125
OBSTACLES = {"distances": SECTORS, "increment_f": 5.0, "angle_offset": 0.0,
             "min_distance": 15, "max_distance": 1000}
# heading 30° east of north, flying due north at 1 m/s and climbing at 0.5 m/s
VEHICLE = VehicleState(t=1.0, connected=True, armed=True, in_air=True, flight_mode="OFFBOARD",
                       north_m=3.0, east_m=4.0, down_m=-2.0, vn=1.0, ve=0.0, vd=-0.5,
                       yaw_deg=30.0, health_ok=True)
WANTED = ("/scan", "/obstacle_distance", "/tf", "/track/pose", "/track/path",
          "/flightd/vehicle", "/flightd/command", "/flightd/safety", "/flightd/event",
          "/flightd/stats")


def _publish(drone: Telemetry, stop: threading.Event) -> None:
    while not stop.is_set():
        scan = scan_payload(RANGES.astype(np.float32), 0.0, 2 * math.pi / 360, t=time.monotonic(),
                            frame_id="base_link")
        scan["obstacle_distance"] = OBSTACLES
        drone.publish("scan", scan)
        drone.publish("vehicle", VEHICLE)
        drone.publish("command", {"kind": "policy", "forward": 0.9, "left": 0.1, "up": 0.0,
                                  "yaw_rate_ccw_deg_s": 0.0})
        drone.publish("safety", {"state": "engaged", "command": "policy"})
        drone.publish("event", {"kind": "engaged", "reason": "pilot switched to OFFBOARD"})
        drone.publish("stats", {"latency_ms_p50": 1.0, "latency_ms_p99": 2.0})
        stop.wait(0.05)


async def _client(port: int, drone: Telemetry, deadline: float) -> tuple[dict, dict]:
    """Connect, read the advertisement, subscribe, then publish until one message of every
    wanted channel came back: (channels by topic, first payload by topic)."""
    while True:
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                                          max_size=None)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
    stop = threading.Event()
    pub = threading.Thread(target=_publish, args=(drone, stop), daemon=True)
    try:
        assert ws.subprotocol == SUBPROTOCOL
        channels: dict = {}
        while not set(WANTED) <= set(channels):
            msg = json.loads(await asyncio.wait_for(ws.recv(), deadline - time.monotonic()))
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        subs = {i: channels[t] for i, t in enumerate(WANTED, 1)}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": c["id"]} for i, c in subs.items()]}))
        pub.start()
        got: dict = {}
        while len(got) < len(WANTED):
            frame = await asyncio.wait_for(ws.recv(), deadline - time.monotonic())
            if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                sub_id, _log_ns = struct.unpack_from("<IQ", frame, 1)
                got.setdefault(subs[sub_id]["topic"], frame[13:])
        return channels, got
    finally:
        stop.set()
        if pub.is_alive():
            pub.join(5)
        await ws.close()


def _decode(channel: dict, payload: bytes):
    """Decode a protobuf payload with the FileDescriptorSet the server advertised."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
    files = list(descriptor_pb2.FileDescriptorSet.FromString(
        base64.b64decode(channel["schema"])).file)
    pool, added = descriptor_pool.DescriptorPool(), set()
    while files:  # dependencies first, whatever order the set lists them in
        f = next(f for f in files if set(f.dependency) <= added)
        pool.Add(f)
        added.add(f.name)
        files.remove(f)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))
    return cls.FromString(payload)


@pytest.fixture(scope="module")
def served():
    """One monitor with --foxglove, fed by a drone's Telemetry on loopback, and a WebSocket
    client: the monitor's JSON summary, the advertised channels and one payload of each."""
    zport, fport = free_tcp_port(), free_tcp_port()
    drone = Telemetry(TelemetryConfig(listen=(f"tcp/127.0.0.1:{zport}",)))
    proc = subprocess.Popen(
        [sys.executable, "-m", "flightd.monitor", "--connect", f"tcp/127.0.0.1:{zport}",
         "--no-dashboard", "--json", "--duration", "60", "--foxglove", f"127.0.0.1:{fport}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        channels, got = asyncio.run(_client(fport, drone, time.monotonic() + 40))
        proc.send_signal(signal.SIGINT)  # the monitor's way out: summary, then exit 0
        stdout, stderr = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        drone.close()
    assert proc.returncode == 0, stderr
    assert f"Foxglove WebSocket server on ws://127.0.0.1:{fport}" in stderr
    return json.loads(stdout.strip().splitlines()[-1]), channels, got


def test_scan_reaches_a_foxglove_client_as_a_laserscan(served):
    summary, channels, got = served
    assert set(channels) == set(TOPICS)
    assert channels["/scan"]["schemaName"] == "foxglove.LaserScan"
    assert channels["/flightd/vehicle"]["encoding"] == "json"
    scan = _decode(channels["/scan"], got["/scan"])
    assert scan.frame_id == "base_link" and len(scan.ranges) == 360
    want = np.asarray(RANGES, dtype=np.float64)
    assert np.array_equal(np.asarray(scan.ranges), want, equal_nan=True)
    assert math.isnan(scan.ranges[10]) and scan.ranges[359] == pytest.approx(1.0 + 0.013 * 359)
    assert scan.start_angle == 0.0
    assert scan.end_angle == pytest.approx(2 * math.pi * 359 / 360)
    assert summary["foxglove_counts"]["scan"] >= 1 and summary["by_kind"]["scan"] >= 1

    # the PX4 sectors: clockwise from the nose on the drone, counter-clockwise here
    sec = _decode(channels["/obstacle_distance"], got["/obstacle_distance"])
    r = np.asarray(sec.ranges)
    assert len(r) == 72 and sec.frame_id == "base_link"
    angles = np.linspace(sec.start_angle, sec.end_angle, len(r))
    near = int(np.flatnonzero(r == 1.25)[0])
    assert math.degrees(angles[near]) % 360 == pytest.approx(270.0)  # right of the nose
    assert math.isnan(r[-1]) and math.degrees(angles[-1]) % 360 == pytest.approx(0.0)
    assert np.isinf(r).sum() == 70


def test_enu_pose_by_hand():
    # heading north: the body x (forward) is world y; ENU yaw 90°
    (x, y, z), q = enu_pose(1.0, 2.0, -3.0, 0.0)
    assert (x, y, z) == (2.0, 1.0, 3.0)
    assert q == pytest.approx((0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)))
    # heading east: ENU yaw 0, the identity; heading west (270°): ENU yaw 180°
    assert enu_pose(0.0, 0.0, 0.0, 90.0)[1] == pytest.approx((0.0, 0.0, 0.0, 1.0))
    q = enu_pose(0.0, 0.0, 0.0, 270.0)[1]  # q and -q are the same rotation
    assert abs(np.dot(q, (0.0, 0.0, 1.0, 0.0))) == pytest.approx(1.0)
    assert enu_pose(0.0, 0.0, 0.0, math.nan)[1] == (0.0, 0.0, 0.0, 1.0)


def test_track_is_the_vehicle_in_the_enu_world(served):
    _, channels, got = served
    # NED (3, 4, -2), heading 30°: world ENU (4, 3, 2), yawed 90° − 30° = 60° about z
    want_q = (0.0, 0.0, math.sin(math.radians(30)), math.cos(math.radians(30)))
    tf = _decode(channels["/tf"], got["/tf"])
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "base_link")
    t, q = tf.translation, tf.rotation
    assert (t.x, t.y, t.z) == pytest.approx((4.0, 3.0, 2.0))
    assert (q.x, q.y, q.z, q.w) == pytest.approx(want_q)
    pose = _decode(channels["/track/pose"], got["/track/pose"])
    assert pose.frame_id == "world"
    p = pose.pose.position
    assert (p.x, p.y, p.z) == pytest.approx((4.0, 3.0, 2.0))
    path = _decode(channels["/track/path"], got["/track/path"])
    assert path.frame_id == "world" and len(path.poses) >= 1
    assert path.poses[-1].position.x == pytest.approx(4.0)
    # flying due north while heading 30° east of it: forward cos 30°, north is to the left
    v = json.loads(got["/flightd/vehicle"])
    assert v["north_m"] == 3.0 and v["flight_mode"] == "OFFBOARD"
    assert v["velocity_flu"] == pytest.approx(
        {"forward": math.cos(math.radians(30)), "left": 0.5, "up": 0.5})


def _field(msg, path: str):
    for part in path.split("."):
        assert isinstance(msg, dict) and part in msg, f"{part!r} not in {msg!r}"
        msg = msg[part]
    return msg


def test_the_layout_names_only_served_topics_and_fields(served):
    _, channels, got = served
    layout = json.loads((ROOT / "docs" / "foxglove_layout.json").read_text())
    assert {"configById", "layout", "globalVariables", "userNodes"} <= set(layout)
    configs = layout["configById"]

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(configs)  # every panel placed once
    kinds = {pid.split("!")[0] for pid in configs}
    assert {"3D", "Plot", "StateTransitions", "RawMessages"} <= kinds
    paths = []  # message paths "/topic.field.field"
    topics = set()
    for pid, cfg in configs.items():
        if pid.startswith("3D!"):
            assert {"/scan", "/track/path"} <= set(cfg["topics"])
            topics |= set(cfg["topics"])
        elif pid.startswith(("Plot!", "StateTransitions!")):
            paths += [p["value"] for p in cfg["paths"]]
        elif pid.startswith("RawMessages!"):
            topics.add(cfg["topicPath"])
    for p in paths:
        topic, field = p.split(".", 1)
        topics.add(topic)
        _field(json.loads(got[topic]), field)  # the field is in what the server sends
    assert topics <= set(channels), topics - set(channels)
    assert "/flightd/event" in topics and "/flightd/safety" in {p.split(".")[0] for p in paths}


def _monitor(*args: str, pre: str = "") -> subprocess.CompletedProcess:
    code = f"import sys; {pre}from flightd.monitor import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, "--listen", "tcp/127.0.0.1:0",
                           "--no-dashboard", "--duration", "1", *args],
                          capture_output=True, text=True, timeout=60)


def test_missing_extra_and_busy_port_are_one_line_status_2():
    # foxglove not importable: None in sys.modules makes `import foxglove` raise ImportError
    r = _monitor("--foxglove", pre="sys.modules['foxglove'] = None; ")
    assert r.returncode == 2 and r.stderr.strip() == f"flightd-monitor: {MISSING_EXTRA}"
    assert MISSING_EXTRA == '--foxglove needs the foxglove extra (pip install "flightd[foxglove]")'
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = _monitor("--foxglove", f"127.0.0.1:{port}")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert lines[0].startswith(f"flightd-monitor: --foxglove 127.0.0.1:{port}: the port is "
                               "already in use")
    r = _monitor("--foxglove", "host:port")
    assert r.returncode == 2 and "expected PORT or HOST:PORT" in r.stderr
    assert "Traceback" not in r.stderr


def test_parse_endpoint():
    assert parse_endpoint("8765") == ("127.0.0.1", 8765)
    assert parse_endpoint("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_endpoint("[::1]:8765") == ("::1", 8765)
    for bad in ("", "host:", ":8765", "70000", "a:b:1"):
        with pytest.raises(ValueError):
            parse_endpoint(bad)


def test_the_flag_defaults_to_the_usual_foxglove_port_on_this_machine():
    from flightd.monitor import _parse

    assert _parse([]).foxglove is None
    assert _parse(["--foxglove"]).foxglove == ("127.0.0.1", 8765)
    assert _parse(["--foxglove", "--json"]).foxglove == ("127.0.0.1", 8765)
    assert _parse(["--foxglove", "0.0.0.0:9000"]).foxglove == ("0.0.0.0", 9000)


def test_malformed_samples_are_served_not_fatal():
    from flightd.foxglove_live import FoxgloveLive

    live = FoxgloveLive("127.0.0.1", 0)
    try:
        now = time.time_ns()
        live.write("scan", {"stamp": -5.0, "data": {"ranges": 3}}, now)
        live.write("scan", {"stamp": 1e30, "data": {"ranges": ["x", None, 2.0]}}, now)
        live.write("scan", {"data": {"ranges": [1.0], "obstacle_distance": {"distances": "x"}}},
                   now)
        live.write("vehicle", {"data": {"north_m": "a", "yaw_deg": None}}, now)
        live.write("event", {"data": "not a dict"}, now)
        assert live.counts == {"scan": 3, "vehicle": 1, "event": 1}  # no track without a position
    finally:
        live.close()
        live.close()  # idempotent
