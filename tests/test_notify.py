"""flightd.notify against a fake systemd: a real AF_UNIX datagram socket (path and abstract)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import uuid

import pytest

from flightd.notify import Notifier, watchdog_interval_s


@pytest.fixture(params=["path", "abstract"])
def fake_systemd(request, tmp_path):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if request.param == "path":
        addr = str(tmp_path / "notify.sock")
        s.bind(addr)
    else:
        name = f"flightd-test-{uuid.uuid4().hex}"
        s.bind("\0" + name)
        addr = "@" + name
    s.settimeout(2.0)
    yield s, addr
    s.close()


def test_lifecycle_messages_arrive(fake_systemd, monkeypatch):
    sock, addr = fake_systemd
    monkeypatch.setenv("NOTIFY_SOCKET", addr)
    with Notifier() as n:
        assert n.enabled
        assert n.ready("flying\nnow")
        assert n.watchdog()
        assert n.status("engaged, 3.2 m flown")
        assert n.stopping()
    got = [sock.recv(4096).decode() for _ in range(4)]
    assert got == [
        "READY=1\nSTATUS=flying now",
        "WATCHDOG=1",
        "STATUS=engaged, 3.2 m flown",
        "STOPPING=1",
    ]


def test_without_notify_socket_everything_is_a_no_op(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled
    assert not n.ready() and not n.watchdog() and not n.status("x") and not n.stopping()


def test_dead_socket_is_logged_not_raised(tmp_path, caplog):
    n = Notifier(str(tmp_path / "nobody-here.sock"))
    assert n.enabled
    assert not n.watchdog()
    assert not n.watchdog()
    assert sum("sd_notify" in r.message for r in caplog.records) == 1
    assert not Notifier("relative/path").enabled


def test_watchdog_interval_from_environment():
    pid = str(os.getpid())
    assert watchdog_interval_s({}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "5000000"}) == 2.5
    assert watchdog_interval_s({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": pid}) == 2.5
    assert watchdog_interval_s({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "soon"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "0"}) is None


def test_child_process_pings_through_inherited_notify_socket(fake_systemd):
    """What systemd sees from a real process: the env is inherited, WATCHDOG_PID matches."""
    sock, addr = fake_systemd
    code = (
        "import os, time\n"
        "os.environ['WATCHDOG_PID'] = str(os.getpid())\n"
        "from flightd.notify import Notifier, watchdog_interval_s\n"
        "n = Notifier(); iv = watchdog_interval_s(); n.ready()\n"
        "for _ in range(3):\n"
        "    n.watchdog(); time.sleep(iv)\n"
        "n.stopping()\n"
    )
    env = {**os.environ, "NOTIFY_SOCKET": addr, "WATCHDOG_USEC": "100000"}
    r = subprocess.run([sys.executable, "-c", code], env=env, timeout=30, capture_output=True)
    assert r.returncode == 0, r.stderr
    got = [sock.recv(4096).decode() for _ in range(5)]
    assert got == ["READY=1", "WATCHDOG=1", "WATCHDOG=1", "WATCHDOG=1", "STOPPING=1"]
