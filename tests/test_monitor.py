"""flightd-monitor against real zenoh sessions on loopback: the dashboard fold, and an MCAP
flight log that reads back (mcap reader + ROS 2 CDR decode, and rosbags' AnyReader)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from testlib import free_tcp_port

from flightd.monitor import MonitorState, nearest_obstacle
from flightd.telemetry import Telemetry, TelemetryConfig, scan_payload


def test_dashboard_fold():
    st = MonitorState()
    st.apply(
        "vehicle",
        {
            "data": {
                "flight_mode": "OFFBOARD",
                "armed": True,
                "north_m": 0.0,
                "east_m": 0.0,
                "down_m": -2.0,
                "connected": True,
            }
        },
    )
    st.apply("vehicle", {"data": {"flight_mode": "OFFBOARD", "north_m": 3.0, "east_m": 4.0}})
    assert st.distance_m == pytest.approx(5.0) and st.flight_mode == "OFFBOARD" and st.armed
    st.apply("stats", {"data": {"latency_ms_p50": 4.5, "latency_ms_p99": 9.0}})
    assert (st.latency_ms_p50, st.latency_ms_p99) == (4.5, 9.0)
    st.apply("safety", {"data": {"state": "ENGAGED"}})
    st.apply("event", {"data": {"event": "rc_override", "reason": "mode POSCTL"}})
    assert st.safety_state == "ENGAGED" and st.last_event == "rc_override: mode POSCTL"
    scan = scan_payload([5.0, None, 0.05, 2.5], 0.0, math.pi / 2, range_min_m=0.15)
    st.apply("scan", {"data": scan})
    assert (st.nearest_m, st.nearest_bearing_deg) == (2.5, 270.0)  # 0.05 is below range_min
    st.apply("stats", {"data": {"distance_m": 42.0}})
    st.apply("vehicle", {"data": {"north_m": 100.0, "east_m": 0.0}})
    assert st.distance_m == 42.0  # the daemon's own figure wins once it is published
    assert math.isnan(nearest_obstacle({"ranges": [None]})[0])
    st.apply("stats", {"data": "not a dict"})  # tolerated
    assert st.samples == 9

    import io

    from rich.console import Console

    from flightd.monitor import render_dashboard

    buf = io.StringIO()
    Console(file=buf, width=120).print(render_dashboard(st, "drone1", {"scan": 10.0}))
    text = buf.getvalue()
    for needle in ("ENGAGED", "OFFBOARD", "42.0 m", "2.50 m at 270°", "p50 4.50 ms", "scan 10Hz"):
        assert needle in text, needle


def run_monitor(port: int, *extra: str, timeout: float = 40.0) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "flightd.monitor",
        "--connect",
        f"tcp/127.0.0.1:{port}",
        "--no-dashboard",
        "--json",
        *extra,
    ]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def publish_for(drone: Telemetry, seconds: float, stop: threading.Event) -> None:
    ranges = np.full(360, 8.0, dtype=np.float32)
    ranges[90] = 1.25
    ranges[10] = np.nan
    t_end = time.monotonic() + seconds
    i = 0
    while time.monotonic() < t_end and not stop.is_set():
        i += 1
        drone.publish("scan", scan_payload(ranges, 0.0, 2 * math.pi / 360, t=time.monotonic()))
        drone.publish(
            "vehicle",
            {
                "flight_mode": "OFFBOARD",
                "armed": True,
                "north_m": 0.1 * i,
                "east_m": 0.0,
                "down_m": -2.0,
                "connected": True,
            },
        )
        drone.publish("stats", {"latency_ms_p50": 3.0, "latency_ms_p99": 7.0})
        if i == 5:
            drone.publish("event", {"event": "engaged", "reason": "pilot switched to OFFBOARD"})
        time.sleep(0.05)


def stop_all(proc: subprocess.Popen, stop: threading.Event, drone: Telemetry,
             publisher: threading.Thread | None = None) -> None:
    """Stop the publishing, kill the monitor if it still runs, close the drone's session."""
    stop.set()
    if proc.poll() is None:
        proc.kill()
        proc.communicate()
    if publisher is not None:
        publisher.join(5)
    drone.close()


def test_monitor_records_an_mcap_that_reads_back(tmp_path):
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_typestore

    port = free_tcp_port()
    out = tmp_path / "flight.mcap"
    drone = Telemetry(TelemetryConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    proc = run_monitor(port, "--duration", "6", "--record", str(out))
    stop = threading.Event()
    try:
        time.sleep(2.5)  # monitor start-up (imports, session) before we publish
        publish_for(drone, 2.5, stop)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        stop_all(proc, stop, drone)
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["by_kind"]["scan"] >= 10 and summary["by_kind"]["event"] == 1
    assert summary["alive"] is True and summary["flight_mode"] == "OFFBOARD"
    assert summary["nearest_m"] == pytest.approx(1.25)

    ts = get_typestore(Stores.ROS2_HUMBLE)
    scans, topics = [], set()
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        for schema, channel, message in reader.iter_messages():
            topics.add(channel.topic)
            if channel.topic == "/scan":
                assert schema.name == "sensor_msgs/msg/LaserScan" and schema.encoding == "ros2msg"
                assert channel.message_encoding == "cdr"
                scans.append(ts.deserialize_cdr(message.data, "sensor_msgs/msg/LaserScan"))
            else:
                assert channel.message_encoding == "json"
                json.loads(message.data)
    assert {"/scan", "/flightd/vehicle", "/flightd/stats", "/flightd/event"} <= topics
    assert len(scans) == summary["recorded_counts"]["scan"]
    s = scans[0]
    assert s.header.frame_id == "laser" and len(s.ranges) == 360
    assert s.ranges[90] == pytest.approx(1.25) and math.isnan(s.ranges[10])
    assert s.angle_max == pytest.approx(2 * math.pi * 359 / 360, rel=1e-5)

    # the same file replays through rosbags (what `flightd --dry-run` uses for MCAP)
    from pathlib import Path

    from rosbags.highlevel import AnyReader

    with AnyReader([Path(out)], default_typestore=ts) as r:
        conns = [c for c in r.connections if c.topic == "/scan"]
        n = sum(1 for _ in r.messages(connections=conns))
    assert n == len(scans)


def test_monitor_once_exits_after_first_sample_and_bad_usage_is_status_2(tmp_path):
    port = free_tcp_port()
    drone = Telemetry(TelemetryConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    proc = run_monitor(port, "--once", "--duration", "20")
    stop = threading.Event()
    pub = threading.Thread(target=publish_for, args=(drone, 15.0, stop), daemon=True)
    try:
        pub.start()
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        stop_all(proc, stop, drone, pub)
    assert proc.returncode == 0, stderr
    assert json.loads(stdout.strip().splitlines()[-1])["samples"] == 1

    r = subprocess.run(
        [sys.executable, "-m", "flightd.monitor", "--vehicle-id", "a/b", "--duration", "1"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2 and "vehicle_id" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "flightd.monitor", "--record", str(tmp_path / "x")],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2 and "must end in .mcap" in r.stderr
