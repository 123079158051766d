"""The shipped Zenoh access-control config (systemd/flightd-zenoh.json5) on loopback: ground
stations get telemetry, a laptop's abort is dropped, the safety pilot's abort gets through."""

from __future__ import annotations

import time
from pathlib import Path

from testlib import free_tcp_port, wait_for
from testlib import zenoh_peer as ground_station

from flightd.telemetry import Telemetry, TelemetryConfig

CONFIG = Path(__file__).resolve().parents[1] / "systemd" / "flightd-zenoh.json5"


def test_only_the_safety_pilot_can_abort(tmp_path):
    users = tmp_path / "zenoh_users.txt"
    users.write_text("pilot:pilot-pw\nlaptop:laptop-pw\n")
    text = CONFIG.read_text().replace("/etc/flightd/zenoh_users.txt", str(users))
    cfg_file = tmp_path / "zenoh.json5"
    cfg_file.write_text(text)
    port = free_tcp_port()
    drone = Telemetry(
        TelemetryConfig(
            listen=(f"tcp/127.0.0.1:{port}",), abort_enabled=True, config_file=str(cfg_file)
        )
    )
    assert drone.active
    laptop = ground_station(port, "laptop", "laptop-pw")
    pilot = None
    try:
        got: list[str] = []
        laptop.declare_subscriber("flightd/drone1/stats", lambda s: got.append(str(s.key_expr)))
        time.sleep(0.5)
        drone.publish("stats", {"ok": 1})
        assert wait_for(lambda: got == ["flightd/drone1/stats"])  # telemetry flows out
        for _ in range(5):
            laptop.put("flightd/drone1/abort", b"laptop says stop")
        time.sleep(0.5)
        assert not drone.abort_requested  # dropped by the drone's ACL

        pilot = ground_station(port, "pilot", "pilot-pw")
        pub = pilot.declare_publisher("flightd/drone1/abort")
        assert wait_for(lambda: pub.matching_status.matching)
        pub.put(b"safety pilot abort")
        assert wait_for(lambda: drone.abort_requested)
        assert drone.abort_reason == "safety pilot abort"
    finally:
        laptop.close()
        if pilot is not None:
            pilot.close()
        drone.close()
