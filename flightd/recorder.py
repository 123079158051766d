"""The onboard flight recorder: one flight log (:mod:`flightd.flightlog`) per flight, on the drone.

The laptop link is the first thing lost in a forest, so every flight leaves its own record on
the drone. The control loop hands each message to :meth:`Recorder.record`, which only puts it
on a bounded queue (a full queue drops the message and counts it); a writer thread encodes,
writes and flushes, so a slow or full disk never reaches the loop.

* :meth:`Recorder.set_active` ``True`` starts a file ``flight-<UTC start>-<n>.mcap`` (names sort
  by start time) holding the last ``preroll_s`` of messages before it; ``False`` ends it
  ``linger_s`` later, so the landing and the disarm are in it.
* Every ``flush_s`` the chunk in progress is written and synced: a power cut loses at most
  that much, and :func:`flightd.flightlog.read_flight` reads a file cut at any byte.
* The ``flight-*.mcap`` files of the directory stay within ``max_mb``: the oldest go first
  (never the one being written); a single flight larger than the budget stops recording.
* A disk error (full, read-only, a directory that cannot be created) is one warning line
  naming the path; recording pauses until the next flight and the daemon goes on.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import os
import queue
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from flightd import __version__, flightlog
from flightd.errors import SettingError
from flightd.lograte import RepeatLimiter

logger = logging.getLogger(__name__)

#: A flight log's file name: ``flight-20261217T142735Z-0001.mcap``; only these count for the budget.
FILE_PREFIX, FILE_SUFFIX = "flight-", ".mcap"
FILE_GLOB = f"{FILE_PREFIX}*{FILE_SUFFIX}"
_POLL_S = 0.05  # how long the writer waits for a message before it looks at its deadlines
_SETTLE_S = 0.01  # the writer waits this long after a first message before it writes
_PREROLL_MAX = 65536  # messages kept for the pre-roll whatever their times say (bounds memory)
_CLOSE_TIMEOUT_S = 5.0  # close() waits this long for the writer; the file reads without its end
_WAKE = object()
_STOP = object()


class RecorderConfigError(SettingError):
    """A bad ``recorder:`` setting; ``field_name`` names it."""


@dataclass(frozen=True)
class RecorderConfig:
    """The onboard flight recorder (the ``recorder:`` section of flightd.yaml)."""

    enabled: bool = True  # real runs record by default; a dry run records only with --record
    # "" = $STATE_DIRECTORY/flights (systemd StateDirectory=), else
    # $XDG_STATE_HOME/flightd/flights, else ~/.local/state/flightd/flights
    dir: str = ""
    # size budget of the directory's flight logs, the oldest go first; a 10 Hz flight writes
    # about 51 kB/s (tests/test_recorder.py measures it), so 2048 MB hold about 11 h
    max_mb: float = 2048.0
    flush_s: float = 1.0  # a power cut loses at most this much
    preroll_s: float = 5.0  # what came just before the file started is kept in it
    linger_s: float = 5.0  # recording goes on this long after the flight ends (landing, disarm)
    queue_size: int = 4096  # messages waiting for the writer thread; full = dropped, counted

    def __post_init__(self) -> None:
        checks = (
            ("max_mb", self.max_mb > 0, "must be > 0 MB"),
            ("flush_s", 0.05 <= self.flush_s <= 60.0, "must be in [0.05, 60] s"),
            ("preroll_s", 0.0 <= self.preroll_s <= 60.0, "must be in [0, 60] s"),
            ("linger_s", 0.0 <= self.linger_s <= 120.0, "must be in [0, 120] s"),
            ("queue_size", 16 <= self.queue_size <= 1_000_000, "must be in [16, 1000000]"),
        )
        for name, ok, what in checks:
            if not ok:
                raise RecorderConfigError(f"{what}, got {getattr(self, name)}", name)

    def resolved_dir(self, environ: Mapping[str, str] | None = None) -> Path:
        """The directory the flight logs go to (``dir``, or the service's state directory)."""
        env = os.environ if environ is None else environ
        if self.dir:
            return Path(self.dir).expanduser()
        state = env.get("STATE_DIRECTORY", "")
        if state:
            return Path(state.split(":")[0]) / "flights"  # several StateDirectory=: the first
        xdg = env.get("XDG_STATE_HOME", "")
        base = Path(xdg) if xdg else Path(env.get("HOME") or Path.home()) / ".local" / "state"
        return base / "flightd" / "flights"


def flight_logs(directory: str | Path) -> list[Path]:
    """The flight logs of ``directory``, oldest first (their names sort by start time)."""
    return sorted(Path(directory).glob(FILE_GLOB))


class NullRecorder:
    """The recorder's interface doing nothing: what the daemon holds when recording is off."""

    def record(self, topic: str, t: float, payload: dict) -> None:
        pass

    def set_active(self, active: bool, t: float, reason: str) -> None:
        pass

    def close(self) -> None:
        pass

    @property
    def stats(self) -> dict[str, Any]:
        return {"files": 0, "paths": [], "messages": 0, "dropped": 0, "bytes": 0, "errors": 0,
                "current": None, "queued": 0}


class Recorder:
    """Records flights into ``cfg.resolved_dir()``; see the module docstring.

    ``metadata`` (name → {key: value}, e.g. :data:`flightd.flightlog.META_CONFIG`) goes into
    every file, beside the recorder's own :data:`flightd.flightlog.META_FLIGHT`. ``clock`` is
    the daemon clock the ``t`` of :meth:`record` and :meth:`set_active` are on. A payload
    belongs to the recorder once recorded: the caller must not change it afterwards."""

    def __init__(self, cfg: RecorderConfig, *, metadata: dict[str, dict[str, str]],
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg
        self.dir = cfg.resolved_dir()
        self._metadata = {name: {k: str(v) for k, v in values.items()}
                          for name, values in metadata.items()}
        self._clock = clock
        self._budget = int(cfg.max_mb * 1e6)
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=cfg.queue_size)
        # every message and change numbered on arrival: a change that skipped a full queue
        # still lands between the messages that came before and after it
        self._seq = itertools.count()
        self._control: deque[tuple[int, bool, float, str]] = deque()  # set_active changes
        self._active = False
        self._closed = False
        self._stopping = False
        self._drop_lock = threading.Lock()
        self._dropped = 0
        # writer-thread state
        self._limiter = RepeatLimiter()
        self._preroll: deque[tuple[str, float, dict]] = deque(maxlen=_PREROLL_MAX)
        self._writer: flightlog.FlightLogWriter | None = None
        self._older: list[tuple[Path, int]] = []  # the other flight logs, oldest first, sizes
        self._wall0 = self._mono0 = 0.0
        self._file_t = 0.0  # the daemon time the current file started at
        self._next_flush = 0.0
        self._end_at: float | None = None  # linger deadline of the current file
        self._dropped_warned = 0
        self._files = self._messages = self._errors = 0
        self._paths: list[str] = []  # the files this recorder started, in order
        self._bytes_done = 0  # bytes of the files already ended
        self._thread = threading.Thread(target=self._run, name="flightd-recorder", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ called by the daemon
    def record(self, topic: str, t: float, payload: dict) -> None:
        """Queue one message; never blocks, never raises (a full queue drops it, counted)."""
        if self._closed:
            return
        try:
            self._queue.put_nowait((next(self._seq), topic, t, payload))
        except queue.Full:
            with self._drop_lock:
                self._dropped += 1

    def set_active(self, active: bool, t: float, reason: str) -> None:
        """Whether a flight is on: False → True starts a file, True → False ends it after
        ``linger_s``. Never blocks, never raises."""
        # a full queue or a bad argument must not reach the control loop
        with contextlib.suppress(Exception):
            active = bool(active)
            if self._closed or active == self._active:
                return
            self._active = active
            seq = next(self._seq)
            self._control.append((seq, active, float(t), str(reason)))
            self._queue.put_nowait((seq, _WAKE))  # full: seen after the next message

    def close(self) -> None:
        """End the current file cleanly (index and summary) and stop the writer; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stopping = True
        with contextlib.suppress(queue.Full):  # full: the writer sees _stopping after a message
            self._queue.put_nowait(_STOP)
        self._thread.join(_CLOSE_TIMEOUT_S)
        if self._thread.is_alive():
            logger.warning("flight recorder: the writer did not finish within %.0f s; %s "
                           "ends without its index (it still reads)", _CLOSE_TIMEOUT_S,
                           self._writer.path if self._writer else "the flight log")

    @property
    def stats(self) -> dict[str, Any]:
        """Files started (and their paths), messages written, dropped (queue full), bytes
        written, errors, the current file, and messages waiting in the queue."""
        w = self._writer
        current = 0
        if w is not None:
            try:
                current = w.size()
            except (OSError, ValueError):
                current = 0
        return {"files": self._files, "paths": list(self._paths),
                "messages": self._messages, "dropped": self._dropped,
                "bytes": self._bytes_done + current, "errors": self._errors,
                "current": str(w.path) if w is not None else None,
                "queued": self._queue.qsize()}

    # ------------------------------------------------------------ the writer thread
    def _run(self) -> None:
        stop = False
        while not stop and not self._stopping:
            try:
                items = [self._queue.get(timeout=_POLL_S)]
            except queue.Empty:
                items = [None]
            if items[0] is not None and items[0] is not _STOP:
                # The daemon queues a decision's messages in a burst, and encoding competes
                # with it for the interpreter lock (onnxruntime lets go of it mid-decision):
                # let the burst end, then write it all in the quiet time that follows.
                time.sleep(_SETTLE_S)
                items += self._drain()
            for item in items:
                if item is _STOP:
                    stop = True
                else:
                    self._guarded(self._step, item)
        while True:  # what the daemon handed over before close() belongs to the flight
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is not _STOP:
                self._guarded(self._step, item)
        self._guarded(self._apply_control)
        self._guarded(self._end_file, "the recorder closed")

    def _drain(self) -> list[Any]:
        out: list[Any] = []
        for _ in range(self.cfg.queue_size):
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                break
        return out

    def _guarded(self, fn: Callable[..., None], *args: Any) -> None:
        """Run one step of the writer; an unexpected error is logged, and recording goes on."""
        try:
            fn(*args)
        except Exception:
            self._errors += 1
            if self._limiter.admit("unexpected")[0]:
                logger.exception("flight recorder: unexpected error (recording goes on)")

    def _step(self, item: Any) -> None:
        if item is None:  # nothing queued: every change so far
            self._apply_control()
        elif item[1] is _WAKE:
            self._apply_control(before=item[0] + 1)
        else:
            self._apply_control(before=item[0])
            self._handle(*item[1:])
        self._tick()

    def _apply_control(self, before: int | None = None) -> None:
        """Apply the set_active changes that came before message number ``before`` (all)."""
        while self._control and (before is None or self._control[0][0] < before):
            _, active, t, reason = self._control.popleft()
            if active:
                self._start_file(t, reason)
            elif self._writer is not None:
                self._end_at = t + self.cfg.linger_s

    def _handle(self, topic: str, t: float, payload: dict) -> None:
        if topic not in flightlog.TOPICS or not isinstance(t, (int, float)) or not math.isfinite(t):
            self._errors += 1
            self._limiter.log(logger, logging.WARNING, ("bad", topic),
                              "flight recorder: message on %r at t=%r not recorded (unknown "
                              "topic or time)", topic, t)
            return
        self._preroll.append((topic, t, payload))
        while self._preroll and self._preroll[0][1] < t - self.cfg.preroll_s:
            self._preroll.popleft()
        if self._writer is not None and t >= self._file_t - self.cfg.preroll_s:
            self._write(topic, t, payload)  # older: queued before the start, out of the pre-roll

    def _write(self, topic: str, t: float, payload: dict) -> None:
        assert self._writer is not None
        try:
            data = flightlog.encode(payload)
        except (TypeError, ValueError) as e:
            self._errors += 1
            self._limiter.log(logger, logging.WARNING, ("encode", topic),
                              "flight recorder: a %s message is not JSON (%s); left out",
                              topic, e)
            return
        log_ns = max(0, round((self._wall0 + (t - self._mono0)) * 1e9))
        try:
            self._writer.write(topic, log_ns, data)
        except OSError as e:
            self._disk_error(self._writer.path, e)
            return
        self._messages += 1

    def _tick(self) -> None:
        if self._dropped > self._dropped_warned:
            self._dropped_warned = self._dropped
            self._limiter.log(logger, logging.WARNING, "dropped",
                              "flight recorder: queue full (%d messages), %d messages dropped "
                              "so far", self.cfg.queue_size, self._dropped)
        if self._writer is None:
            return
        now = self._clock()
        if self._end_at is not None and now >= self._end_at:
            self._end_file("the flight ended")
        elif now >= self._next_flush:
            self._next_flush = now + self.cfg.flush_s
            self._flush()

    def _flush(self) -> None:
        w = self._writer
        assert w is not None
        try:
            w.flush(sync=True)
        except OSError as e:
            self._disk_error(w.path, e)
            return
        total = w.size() + sum(size for _, size in self._older)
        if total > self._budget:
            self._prune(w.size())
            if w.size() > self._budget:
                logger.warning("flight recorder: %s alone is over the budget (max_mb=%g); "
                               "recording stops for this flight (the flight goes on)",
                               w.path, self.cfg.max_mb)
                self._end_file("over the size budget")

    def _prune(self, keep: int) -> None:
        """Delete the oldest other flight logs until they and ``keep`` bytes fit the budget."""
        while self._older and keep + sum(size for _, size in self._older) > self._budget:
            path, _ = self._older.pop(0)
            try:
                path.unlink()
                logger.info("flight recorder: removed %s (size budget max_mb=%g)", path,
                            self.cfg.max_mb)
            except FileNotFoundError:
                pass
            except OSError as e:
                self._errors += 1
                self._limiter.log(logger, logging.WARNING, ("unlink", str(path)),
                                  "flight recorder: cannot remove %s: %s", path, e)

    def _start_file(self, t: float, reason: str) -> None:
        self._end_file("a new flight started")
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            self._older = [(p, p.stat().st_size) for p in flight_logs(self.dir)]
            self._prune(0)
            self._wall0, self._mono0 = time.time(), self._clock()
            start = datetime.fromtimestamp(self._wall0, timezone.utc)
            self._writer = self._create(start)
            self._end_at = None
            self._files += 1
            self._paths.append(str(self._writer.path))
            self._writer.metadata(flightlog.META_FLIGHT, {
                "format": flightlog.FORMAT,
                "start_utc": start.isoformat(timespec="milliseconds").replace("+00:00", "Z"),
                "reason": reason,
                "flightd_version": __version__,
                "hostname": socket.gethostname(),
            })
            for name, values in self._metadata.items():
                self._writer.metadata(name, values)
        except OSError as e:
            self._disk_error(getattr(e, "filename", None) or self.dir, e)
            return
        except ImportError as e:  # an install without the mcap package
            self._errors += 1
            self._limiter.log(logger, logging.WARNING, "import",
                              "flight recorder: %s (pip install mcap); nothing is recorded", e)
            return
        logger.info("flight recorder: recording %s (%s)", self._writer.path, reason)
        self._file_t = t
        for topic, mt, payload in list(self._preroll):
            if mt >= t - self.cfg.preroll_s and self._writer is not None:
                self._write(topic, mt, payload)
        self._next_flush = self._clock() + self.cfg.flush_s
        if self._writer is not None:
            self._flush()  # the header, metadata and pre-roll on disk at once

    def _create(self, start: datetime) -> flightlog.FlightLogWriter:
        stamp = start.strftime("%Y%m%dT%H%M%SZ")
        for n in range(1, 10000):
            try:
                return flightlog.FlightLogWriter(self.dir / f"{FILE_PREFIX}{stamp}-{n:04d}"
                                                            f"{FILE_SUFFIX}")
            except FileExistsError:
                continue
        raise FileExistsError(f"{self.dir}: 9999 flight logs started in {stamp}")

    def _end_file(self, why: str) -> None:
        w, self._writer, self._end_at = self._writer, None, None
        if w is None:
            return
        try:
            w.close()
        except OSError as e:
            self._disk_error(w.path, e)
        try:
            size = w.path.stat().st_size
        except OSError:
            size = 0
        self._bytes_done += size
        logger.info("flight recorder: %s ended (%s): %d messages, %.1f MB", w.path, why,
                    w.messages, size / 1e6)

    def _disk_error(self, path: str | Path, e: OSError) -> None:
        self._errors += 1
        self._limiter.log(logger, logging.WARNING, ("disk", str(self.dir), e.errno),
                          "flight recorder: cannot write %s: %s; recording stops until the "
                          "next flight (the flight goes on)", path, e.strerror or e)
        w, self._writer, self._end_at = self._writer, None, None
        if w is not None:
            with contextlib.suppress(Exception):  # the disk already failed; what is on it stands
                w.close()
            with contextlib.suppress(OSError):
                self._bytes_done += w.path.stat().st_size
