"""The onboard recorder: one flight log (:mod:`flightd.flightlog`) per flight, written by a
thread of its own so that recording never delays the control loop.

``record`` is a non-blocking queue put; a full queue drops the message and counts it. The
daemon says when a flight is on (``set_active``): a file starts with the messages of the
last ``preroll_s`` and ends ``LINGER_S`` after the flight, so the landing and disarm are in it.
A recorder that cannot write warns once and goes on counting errors; it never raises.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from flightd import flightlog

log = logging.getLogger("flightd.recorder")

#: How long a file goes on after the flight ended (s, daemon clock).
LINGER_S = 2.0


class _FieldError(ValueError):
    def __init__(self, field_name: str, message: str) -> None:
        self.field_name = field_name  # the config loader names the key from it
        super().__init__(message)


def _check(cond: bool, field_name: str, message: str) -> None:
    if not cond:
        raise _FieldError(field_name, message)


@dataclass(frozen=True)
class RecorderConfig:
    """The onboard flight recorder (one MCAP flight log per flight)."""

    enabled: bool = True  # real runs record by default; a dry-run records only with --record
    # "" = $STATE_DIRECTORY/flights (systemd StateDirectory=), else
    # $XDG_STATE_HOME/flightd/flights, else ~/.local/state/flightd/flights
    dir: str = ""
    max_mb: float = 2048.0  # size budget of the directory; the oldest flight goes first
    flush_s: float = 1.0  # a power cut loses at most this much
    preroll_s: float = 5.0  # what came just before the file started is kept in it
    queue_size: int = 4096  # messages waiting for the writer thread; full = dropped, counted

    def __post_init__(self) -> None:
        _check(self.max_mb > 0, "max_mb", f"must be > 0 MB, got {self.max_mb}")
        _check(0.05 <= self.flush_s <= 60.0, "flush_s",
               f"must be in [0.05, 60] s, got {self.flush_s}")
        _check(0.0 <= self.preroll_s <= 60.0, "preroll_s",
               f"must be in [0, 60] s, got {self.preroll_s}")
        _check(self.queue_size >= 16, "queue_size", f"must be >= 16, got {self.queue_size}")

    @property
    def resolved_dir(self) -> Path:
        if self.dir:
            return Path(self.dir).expanduser()
        if os.environ.get("STATE_DIRECTORY"):
            return Path(os.environ["STATE_DIRECTORY"].split(":")[0]) / "flights"
        if os.environ.get("XDG_STATE_HOME"):
            return Path(os.environ["XDG_STATE_HOME"]) / "flightd" / "flights"
        return Path.home() / ".local" / "state" / "flightd" / "flights"


class Recorder:
    def __init__(self, cfg: RecorderConfig, *, metadata: dict[str, dict[str, str]],
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg
        self.metadata = metadata
        self.clock = clock
        self._q: queue.Queue[tuple] = queue.Queue(maxsize=cfg.queue_size)
        self._files: list[str] = []
        self._messages = self._dropped = self._errors = self._bytes = 0
        self._path: str | None = None
        self._active = False
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="flightd-recorder", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- the daemon's side
    def record(self, topic: str, t: float, payload: dict) -> None:
        self._put(("msg", topic, t, payload))

    def set_active(self, active: bool, t: float, reason: str) -> None:
        if active != self._active:
            self._active = active
            self._put(("active", active, t, reason))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            self._q.put(("close",), timeout=5.0)
        self._thread.join(10.0)

    @property
    def stats(self) -> dict:
        return {"files": list(self._files), "messages": self._messages,
                "dropped": self._dropped, "bytes": self._bytes, "errors": self._errors,
                "path": self._path}

    def _put(self, item: tuple) -> None:
        if self._closed:
            return
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self._dropped += 1

    # ---------------------------------------------------------------- the writer thread
    def _run(self) -> None:
        pre: deque[tuple[str, float, dict]] = deque()
        w: flightlog.FlightLogWriter | None = None
        ends_at: float | None = None
        t0 = wall0 = 0.0
        last_flush = time.monotonic()
        while True:
            try:
                item = self._q.get(timeout=self.cfg.flush_s)
            except queue.Empty:
                item = None
            try:
                if item is not None and item[0] == "close":
                    break
                if item is not None and item[0] == "active":
                    _, active, t, reason = item
                    if active and w is None:
                        w = self._open(reason)
                        t0, wall0, ends_at = t - self.cfg.preroll_s, time.time(), None
                        t0 = min([t0, *(m[1] for m in pre)])
                        for topic, tm, payload in pre:
                            self._write(w, topic, tm, payload, t0, wall0)
                        pre.clear()
                    elif active:
                        ends_at = None
                    else:
                        ends_at = t + LINGER_S
                elif item is not None:
                    _, topic, t, payload = item
                    if w is not None:
                        self._write(w, topic, t, payload, t0, wall0)
                        if ends_at is not None and t >= ends_at:
                            w = self._finish(w)
                    else:
                        pre.append((topic, t, payload))
                        while pre and pre[0][1] < t - self.cfg.preroll_s:
                            pre.popleft()
                if w is not None and time.monotonic() - last_flush >= self.cfg.flush_s:
                    last_flush = time.monotonic()
                    w.flush()
                    self._bytes = w.size()
            except Exception as e:  # a full disk, a removed card: warn, count, go on
                self._errors += 1
                if self._errors == 1:
                    log.warning("flight recorder cannot write (%s); flying without it", e)
                w = None
        if w is not None:
            with contextlib.suppress(Exception):
                self._finish(w)

    def _open(self, reason: str) -> flightlog.FlightLogWriter:
        d = self.cfg.resolved_dir
        d.mkdir(parents=True, exist_ok=True)
        self._trim(d)
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        n = 0
        while (path := d / f"flight-{stamp}-{n}.mcap").exists():
            n += 1
        w = flightlog.FlightLogWriter(path)
        w.metadata(flightlog.META_FLIGHT, {"format": flightlog.FORMAT, "reason": reason,
                                           "start_utc": stamp})
        for name, values in self.metadata.items():
            w.metadata(name, values)
        self._path = str(path)
        self._files.append(self._path)
        return w

    def _write(self, w: flightlog.FlightLogWriter, topic: str, t: float, payload: dict,
               t0: float, wall0: float) -> None:
        w.write(topic, max(0, int((wall0 + (t - t0)) * 1e9)), payload)
        self._messages += 1

    def _finish(self, w: flightlog.FlightLogWriter) -> None:
        w.flush()
        self._bytes = w.size()
        w.close()
        self._path = None

    def _trim(self, d: Path) -> None:
        files = sorted(d.glob("flight-*.mcap"), key=lambda p: p.stat().st_mtime)
        total = sum(p.stat().st_size for p in files)
        while files and total > self.cfg.max_mb * 1e6:
            p = files.pop(0)
            total -= p.stat().st_size
            p.unlink()

