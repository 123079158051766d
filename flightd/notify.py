"""systemd readiness and watchdog notifications, spoken directly over ``$NOTIFY_SOCKET``.

Why not a library: the protocol is one datagram per message on an AF_UNIX socket, the PyPI
options are unmaintained or need Python >= 3.9 / C headers, and a 60-line stdlib version is easy
to test with a fake socket. Outside systemd (no ``NOTIFY_SOCKET``, e.g. ``--dry-run`` on a laptop)
every call is a cheap no-op, so the daemon never needs to know how it was started.

Usage in the daemon: ``ready()`` once the LiDAR, the policy and the vehicle link are up;
``watchdog()`` from the event loop at least every :func:`watchdog_interval_s` seconds (the
daemon's ticker pings once a second) *only while the loop runs* (a stalled loop then gets
the service restarted); ``status(text)`` for ``systemctl status``; ``stopping()`` on shutdown.
"""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger("flightd.notify")

__all__ = ["Notifier", "watchdog_interval_s"]


def watchdog_interval_s(environ: dict[str, str] | None = None) -> float | None:
    """How often to ping (half of ``WatchdogSec``), or None when no watchdog is armed for us.

    ``WATCHDOG_PID``, when set, must be our pid (systemd sets it for the main process only).
    """
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC", "").strip()
    pid = env.get("WATCHDOG_PID", "").strip()
    if not usec:
        return None
    try:
        usec_i = int(usec)
        if pid and int(pid) != os.getpid():
            return None
    except ValueError:
        log.warning("ignoring malformed WATCHDOG_USEC=%r / WATCHDOG_PID=%r", usec, pid)
        return None
    if usec_i <= 0:
        return None
    return usec_i / 2e6


class Notifier:
    """sd_notify client. ``Notifier()`` reads ``$NOTIFY_SOCKET``; pass ``address`` to override.

    Abstract-namespace addresses (``@name``) are supported. Send errors are logged once and
    never raised: a missing systemd must not stop a flight.
    """

    def __init__(self, address: str | None = None) -> None:
        addr = os.environ.get("NOTIFY_SOCKET", "") if address is None else address
        self._addr: str | bytes | None = None
        if addr:
            if addr.startswith("@"):
                self._addr = "\0" + addr[1:]
            elif addr.startswith("/"):
                self._addr = addr
            else:
                log.warning("ignoring NOTIFY_SOCKET=%r: not an absolute path or @abstract", addr)
        self._sock: socket.socket | None = None
        self._warned = False

    @property
    def enabled(self) -> bool:
        """True when there is a notification socket to talk to."""
        return self._addr is not None

    def notify(self, state: str) -> bool:
        """Send one raw state string (e.g. ``"READY=1\\nSTATUS=…"``); True if it was sent."""
        if self._addr is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(state.encode("utf-8", "replace"), self._addr)
            return True
        except OSError as exc:
            if not self._warned:
                self._warned = True
                log.warning("sd_notify to %r failed: %s", self._addr, exc)
            return False

    def ready(self, status: str | None = None) -> bool:
        """Tell systemd start-up is complete (Type=notify)."""
        msg = "READY=1"
        if status:
            msg += "\nSTATUS=" + _one_line(status)
        return self.notify(msg)

    def watchdog(self) -> bool:
        """Ping the watchdog (at least every :func:`watchdog_interval_s`, from the event loop)."""
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        """Set the free-form status line shown by ``systemctl status``."""
        return self.notify("STATUS=" + _one_line(text))

    def stopping(self) -> bool:
        """Tell systemd we are shutting down on purpose."""
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> Notifier:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _one_line(text: str) -> str:
    return " ".join(str(text).split())[:400]
