"""A monitor that hears nothing says what the drone most likely lacks (telemetry.listen)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_no_samples_names_telemetry_listen(tmp_path) -> None:
    r = subprocess.run([sys.executable, "-m", "flightd.monitor", "--connect",
                        f"tcp/127.0.0.1:{_free_port()}", "--duration", "1", "--no-dashboard",
                        "--json"], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["samples"] == 0
    assert "telemetry.listen: [tcp/0.0.0.0:7447]" in r.stderr
    assert "Traceback" not in r.stderr
