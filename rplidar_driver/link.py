"""What both transports share, written once: :class:`LidarLink`.

The connect, scan, watchdog and reconnect logic are generator scripts over four port
operations (:class:`~.session.Open`, :class:`~.session.Read`, :class:`~.session.Write`,
:class:`~.session.Sleep`) and five immediate port calls (``_is_open``, ``_close_port``,
``_flush_input``, ``_set_baud``, ``_set_dtr``). A transport subclasses :class:`LidarLink`,
implements those, and runs each script with a few-line loop over :class:`Steps`; the blocking
:class:`~rplidar_driver.Lidar` and the asyncio :class:`~rplidar_driver.AsyncLidar` differ
only in how they touch the port.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator
from typing import Any

from . import protocol as P
from .capture import CaptureWriter
from .core import LidarProtocol, Revolution
from .errors import LidarDisconnected, LidarTimeout, RPLidarError
from .pacing import RevolutionPacer
from .scan import Scan
from .session import (
    BAUD_CANDIDATES,
    DeviceState,
    Drain,
    Expect,
    Open,
    Read,
    Script,
    SetBaud,
    SetDTR,
    Sleep,
    Write,
    connect_script,
    motor_script,
    request_script,
    restart_script,
    start_scan_script,
    stop_script,
)

log = logging.getLogger("rplidar_driver")

#: How long a streaming read waits for bytes when the line is quiet (the watchdog runs after it).
STREAM_READ_S = 0.1
#: Defaults of both transports: reply timeout, watchdog, and the reconnect's patience and backoff.
REPLY_TIMEOUT_S = 0.5
WATCHDOG_S = 2.0
RECONNECT_TIMEOUT_S = 30.0
RECONNECT_BACKOFF_S = 0.2
RECONNECT_MAX_BACKOFF_S = 5.0


class Steps:
    """Iterates a script's port operations. The transport performs each one inside
    :meth:`outcome` and stores the result in :attr:`value`; the script receives it, or the
    exception the operation raised, so the shared logic decides about errors."""

    def __init__(self, script: Script) -> None:
        self._script = script
        self.value: Any = None
        self._exc: BaseException | None = None
        self.result: Any = None

    def __iter__(self) -> Iterator[Any]:
        return self

    def __next__(self) -> Any:
        value, exc = self.value, self._exc
        self.value = self._exc = None
        try:
            return self._script.throw(exc) if exc is not None else self._script.send(value)
        except StopIteration as stop:
            self.result = stop.value
            raise StopIteration from None

    @contextlib.contextmanager
    def outcome(self) -> Iterator[None]:
        try:
            yield
        except BaseException as e:  # handed to the script: it recovers, cleans up or re-raises
            self._exc = e


class LidarLink:
    """One RPLIDAR session over some port; subclasses supply the port I/O."""

    def __init__(self, port: str, baud: int | None, mode: str | int, motor_pwm: int | None,
                 timeout: float, watchdog_s: float, poll_s: float,
                 capture: CaptureWriter | None) -> None:
        self.port = port
        self.baud = baud
        self.mode_request = mode
        self.motor_pwm = motor_pwm
        self.timeout = timeout
        self.watchdog_s = watchdog_s
        self.capture = capture
        self.proto = LidarProtocol()
        self.device = DeviceState()
        self.mode: P.ScanMode | None = None
        self._pending: list[Scan] = []
        self._pacer = RevolutionPacer(poll_s)
        self._last_ok = time.monotonic()

    # -- read-only views --------------------------------------------------------------------
    @property
    def stats(self):
        """Counters: bytes skipped, checksum failures, resyncs, samples, revolutions, ..."""
        return self.proto.stats

    @property
    def info(self) -> P.DeviceInfo | None:
        return self.device.info

    @property
    def health(self) -> P.Health | None:
        return self.device.health

    @property
    def modes(self) -> list[P.ScanMode]:
        return self.device.modes

    # -- the port, supplied by the transport ------------------------------------------------
    def _is_open(self) -> bool:
        raise NotImplementedError

    def _close_port(self) -> None:
        """Close the port; never raises."""
        raise NotImplementedError

    def _flush_input(self) -> None:
        raise NotImplementedError

    def _set_baud(self, baud: int) -> None:
        raise NotImplementedError

    def _set_dtr(self, value: bool) -> None:
        raise NotImplementedError

    # -- the public operations as scripts ---------------------------------------------------
    def _connect(self) -> Script:
        yield Open(self.baud or BAUD_CANDIDATES[0])
        try:
            self.device = yield from self._session(
                connect_script(self.proto, self.baud, self.timeout))
        except BaseException:
            self._close_port()
            raise
        self.mode = self.device.find_mode(self.mode_request)
        return self.device

    def _get_health(self) -> Script:
        h = yield from self._session(
            request_script(self.proto, P.get_health(), (P.Health,), self.timeout))
        if h is None:
            raise LidarTimeout("no reply to GET_HEALTH")
        self.device.health = h
        return h

    def _motor(self, pwm: int) -> Script:
        return self._session(motor_script(self.proto, self.device, pwm))

    def _start_motor(self, pwm: int | None) -> Script:
        return self._motor(pwm or self.motor_pwm or self.device.pwm_ref or P.DEFAULT_MOTOR_PWM)

    def _start_scan(self, mode: str | int | None = None) -> Script:
        if mode is not None:
            self.mode = self.device.find_mode(mode)
        assert self.mode is not None, "connect() first"
        if self.capture is not None:
            self.capture.write_meta({"mode": self.mode.to_dict()})
        yield from self._session(start_scan_script(self.proto, self.device, self.mode,
                                                   self.motor_pwm))
        self._last_ok = time.monotonic()

    def _stop(self) -> Script:
        if self._is_open():
            yield from self._session(stop_script(self.proto, self.device, motor_off=False))

    def _begin_scans(self) -> Script:
        if not self._is_open():
            yield from self._connect()
        if not self.proto.streaming:
            yield from self._start_scan()

    def _next_scans(self, left: int | None, reconnect: bool,
                    reconnect_timeout: float | None) -> Script:
        """The next revolutions (at most ``left``), reconnecting on unplug if asked to."""
        while True:
            try:
                return (yield from self._read_scans())[:left]
            except LidarDisconnected:
                if not reconnect:
                    raise
            yield from self._reconnect(reconnect_timeout, RECONNECT_BACKOFF_S,
                                        RECONNECT_MAX_BACKOFF_S)
            yield from self._start_scan()

    def _reconnect(self, timeout: float | None, backoff: float, max_backoff: float) -> Script:
        self._close_port()
        deadline = None if timeout is None else time.monotonic() + timeout
        delay = backoff
        last: Exception | None = None
        while deadline is None or time.monotonic() < deadline:
            try:
                stats = self.proto.stats
                self.proto = LidarProtocol()
                self.proto.stats = stats
                yield from self._connect()
                self.stats.reconnects += 1
                log.info("reconnected to %s", self.port)
                return self.device
            except RPLidarError as e:
                last = e
            yield Sleep(delay)
            delay = min(delay * 2, max_backoff)
        raise LidarDisconnected(f"{self.port}: device did not come back within {timeout} s "
                                f"(last error: {last})")

    def _close(self) -> Script:
        if not self._is_open():
            return
        with contextlib.suppress(RPLidarError, OSError):  # a dead port still gets closed
            yield from self._session(stop_script(self.proto, self.device, motor_off=True))
        self._close_port()

    # -- internals ----------------------------------------------------------------------------
    def _session(self, script: Script) -> Script:
        """Run a :mod:`.session` script: its Drain/Expect/SetBaud/SetDTR become port work."""
        value = None
        try:
            while True:
                try:
                    op = script.send(value)
                except StopIteration as stop:
                    return stop.value
                value = yield from self._lower(op)
        finally:
            script.close()

    def _lower(self, op: Any) -> Script:
        if isinstance(op, Expect):
            return (yield from self._expect(op))
        if isinstance(op, Drain):
            return (yield from self._drain(op))
        if isinstance(op, SetBaud):
            return self._set_baud(op.baud)
        if isinstance(op, SetDTR):
            return self._set_dtr(op.value)
        yield op
        if isinstance(op, Write) and self.capture is not None:
            self.capture.write_tx(op.data)
        return None

    def _receive(self, timeout: float, paced: bool = False) -> Script:
        """Read what arrived and feed it to the protocol core, stamped with one host time
        (the capture record and the decoder share it, so a replay is identical)."""
        data = yield Read(timeout, paced)
        t = time.time()
        if data:
            if self.capture is not None:
                self.capture.write_rx(data, t)
            self.proto.receive_data(data, t)
        return data

    def _drain(self, op: Drain) -> Script:
        end = time.monotonic() + op.max_s
        quiet_since = time.monotonic()
        while (now := time.monotonic()) < end:
            if (yield from self._receive(max(quiet_since + op.quiet_s - now, 0.0))):
                self.proto.events()
                quiet_since = time.monotonic()
            elif time.monotonic() - quiet_since >= op.quiet_s:
                break
        self._flush_input()

    def _expect(self, op: Expect) -> Script:
        end = time.monotonic() + op.timeout
        while True:
            ev = self._take_event(op.types)
            if ev is not None:
                return ev
            left = end - time.monotonic()
            if left <= 0:
                return None
            yield from self._receive(left)

    def _take_event(self, types: tuple[type, ...]):
        while True:
            ev = self.proto.next_event()
            if ev is None:
                return None
            if isinstance(ev, Revolution):
                self._pending.append(ev.scan)
            if isinstance(ev, types):
                return ev

    def _read_scans(self) -> Script:
        """Wait until at least one revolution is complete (running the watchdog)."""
        while True:
            out = self._pending
            self._pending = []
            out += [ev.scan for ev in self.proto.events() if isinstance(ev, Revolution)]
            if out:
                self._pacer.delivered(out)
                return out
            # one wake-up per revolution, not per USB packet (see .pacing)
            yield Sleep(self._pacer.next_wait(self.mode, time.time()))
            yield from self._receive(STREAM_READ_S, paced=True)
            now = time.monotonic()
            last = self.proto.last_valid_sample_time
            if last is not None and time.time() - last < self.watchdog_s:
                self._last_ok = now
            elif now - self._last_ok > self.watchdog_s:
                log.warning("no valid sample for %.1f s: restarting the scan", self.watchdog_s)
                self.stats.watchdog_restarts += 1
                assert self.mode is not None
                yield from self._session(restart_script(self.proto, self.device, self.mode,
                                                        self.motor_pwm))
                self._last_ok = time.monotonic()
