"""asyncio transport (pyserial-asyncio-fast): :class:`AsyncLidar`.

::

    async with AsyncLidar("/dev/ttyUSB0", mode="typical") as lidar:
        async for scan in lidar.scans():
            ...

Runs the same sans-IO session scripts as the blocking :class:`~rplidar_driver.Lidar`.

Why it is cheap: waking the event loop is what costs CPU, not decoding. So while streaming
the transport stops watching the port as soon as a read drains it, and the consumer wakes
*when the next revolution should be complete* (the last revolution's end plus the measured
revolution period plus about a packet), decodes everything that accumulated in one call and
re-arms the port. A 10 Hz scan costs about one wake-up per revolution however the OS splits
the bytes; if the revolution is not complete yet it polls every ``coalesce_s`` (10 ms), so a
revolution is delivered at most ~10 ms after its last packet arrived.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator

import serial
import serial_asyncio_fast

from . import protocol as P
from .capture import CaptureWriter
from .core import LidarProtocol, Revolution
from .errors import LidarDisconnected, LidarTimeout, PortError, RPLidarError
from .pacing import RevolutionPacer
from .scan import Scan
from .session import (
    DeviceState,
    DeviceView,
    Drain,
    Expect,
    Script,
    SetBaud,
    SetDTR,
    Sleep,
    Write,
    _request,
    connect_script,
    motor_script,
    restart_script,
    start_scan_script,
    stop_script,
)

log = logging.getLogger("rplidar_driver")

# serial_asyncio_fast reads at most this many bytes per readiness event; a read this long
# may have left more behind in the OS buffer
_READ_CHUNK = 1024


class _SerialProtocol(asyncio.Protocol):
    def __init__(self, owner: AsyncLidar) -> None:
        self.owner = owner
        self.transport: serial_asyncio_fast.SerialTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def data_received(self, data: bytes) -> None:
        o = self.owner
        o._rx += data
        o._rx_event.set()
        # streaming: a short read means the OS buffer is drained; stop watching the fd until
        # the consumer's next paced wake-up (``AsyncLidar._resume_reading``), so the loop
        # wakes about once per revolution instead of once per USB/pty chunk
        if o._throttle and self.transport is not None and len(data) < _READ_CHUNK:
            self.transport.pause_reading()

    def connection_lost(self, exc: Exception | None) -> None:
        self.owner._lost = exc or ConnectionError("port closed")
        self.owner._rx_event.set()


class AsyncLidar(DeviceView):
    """An asyncio RPLIDAR session; see the module docstring."""

    def __init__(self, port: str, baud: int | None = None, mode: str | int = "typical",
                 motor_pwm: int | None = None, *, timeout: float = 0.5,
                 watchdog_s: float = 2.0, coalesce_s: float = 0.01,
                 capture: CaptureWriter | None = None) -> None:
        self.port = port
        self.baud = baud
        self.mode_request = mode
        self.motor_pwm = motor_pwm
        self.timeout = timeout
        self.watchdog_s = watchdog_s
        self.coalesce_s = coalesce_s
        self.capture = capture
        self.proto = LidarProtocol()
        self.device = DeviceState()
        self.mode: P.ScanMode | None = None
        self._transport: serial_asyncio_fast.SerialTransport | None = None
        self._rx = bytearray()
        self._rx_event = asyncio.Event()
        self._throttle = False
        self._lost: Exception | None = None
        self._pending: list[Scan] = []
        self._pacer = RevolutionPacer(coalesce_s)
        self._last_ok = time.monotonic()
        self._rx_t = 0.0

    async def __aenter__(self) -> AsyncLidar:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def connect(self) -> DeviceState:
        await self._open(self.baud or 115200)
        try:
            self.device = await self._run(connect_script(self.proto, self.baud, self.timeout))
        except BaseException:
            self._close_port()
            raise
        self.mode = self.device.find_mode(self.mode_request)
        return self.device

    async def get_health(self) -> P.Health:
        h = await self._run(_request(self.proto, P.get_health(), (P.Health,), self.timeout))
        if h is None:
            raise LidarTimeout("no reply to GET_HEALTH")
        self.device.health = h
        return h

    async def start_motor(self, pwm: int | None = None) -> None:
        await self._run(motor_script(self.proto, self.device, pwm or self.motor_pwm
                                     or self.device.pwm_ref or P.DEFAULT_MOTOR_PWM))

    async def stop_motor(self) -> None:
        await self._run(motor_script(self.proto, self.device, 0))

    async def start_scan(self, mode: str | int | None = None) -> None:
        if mode is not None:
            self.mode = self.device.find_mode(mode)
        assert self.mode is not None, "connect() first"
        if self.capture is not None:
            self.capture.write_meta({"mode": self.mode.to_dict()})
        await self._run(start_scan_script(self.proto, self.device, self.mode, self.motor_pwm))
        self._last_ok = time.monotonic()

    async def stop(self) -> None:
        """STOP the scan (motor keeps spinning)."""
        if self._transport is not None:
            await self._run(stop_script(self.proto, self.device, motor_off=False))

    async def scans(self, max_count: int | None = None, *, reconnect: bool = False,
                    reconnect_timeout: float | None = 30.0) -> AsyncIterator[Scan]:
        """Yield one :class:`Scan` per revolution; raises :class:`LidarDisconnected` on
        unplug unless ``reconnect=True`` (then reconnects with backoff and carries on)."""
        if self._transport is None:
            await self.connect()
        if not self.proto.streaming:
            await self.start_scan()
        count = 0
        while max_count is None or count < max_count:
            try:
                batch = await self._read_scans()
            except LidarDisconnected:
                if not reconnect:
                    raise
                await self.reconnect(timeout=reconnect_timeout)
                await self.start_scan()
                continue
            for s in batch:
                yield s
                count += 1
                if max_count is not None and count >= max_count:
                    return

    async def reconnect(self, timeout: float | None = 30.0, backoff: float = 0.2,
                        max_backoff: float = 5.0) -> DeviceState:
        """Re-open and re-run the connect sequence with exponential backoff."""
        self._close_port()
        deadline = None if timeout is None else time.monotonic() + timeout
        delay = backoff
        last: Exception | None = None
        while deadline is None or time.monotonic() < deadline:
            try:
                stats = self.proto.stats
                self.proto = LidarProtocol()
                self.proto.stats = stats
                await self.connect()
                self.stats.reconnects += 1
                return self.device
            except RPLidarError as e:
                last = e
                await asyncio.sleep(delay)
                delay = min(delay * 2, max_backoff)
        raise LidarDisconnected(f"{self.port}: device did not come back within {timeout} s "
                                f"(last error: {last})")

    async def close(self) -> None:
        """STOP, motor off, close. Never raises on a dead port."""
        if self._transport is None:
            return
        with contextlib.suppress(RPLidarError, OSError, serial.SerialException):
            await self._run(stop_script(self.proto, self.device, motor_off=True))
        self._close_port()

    # -- internals ------------------------------------------------------------------------------
    async def _open(self, baud: int) -> None:
        loop = asyncio.get_running_loop()
        self._rx.clear()
        self._lost = None
        self._rx_event = asyncio.Event()
        try:
            transport, _ = await serial_asyncio_fast.create_serial_connection(
                loop, lambda: _SerialProtocol(self), self.port, baudrate=baud,
                dsrdtr=False, rtscts=False)
        except (serial.SerialException, OSError, ValueError) as e:
            raise PortError(f"cannot open {self.port}: {e}") from None
        self._transport = transport  # type: ignore[assignment]

    def _close_port(self) -> None:
        if self._transport is not None:
            with contextlib.suppress(Exception):
                self._transport.abort()
            with contextlib.suppress(Exception):
                ser = self._transport.serial
                if ser is not None:
                    ser.close()
        self._transport = None

    def _check_lost(self) -> None:
        if self._lost is not None:
            exc = self._lost
            self._close_port()
            raise LidarDisconnected(f"{self.port}: device disconnected ({exc})")

    def _take_rx(self) -> bytes:
        data = bytes(self._rx)
        self._rx.clear()
        self._rx_event.clear()
        # one timestamp for the capture record and the decoder, so replay is identical
        self._rx_t = time.time()
        if data and self.capture is not None:
            self.capture.write_rx(data, self._rx_t)
        return data

    def _resume_reading(self) -> None:
        if self._transport is not None:
            with contextlib.suppress(Exception):
                self._transport.resume_reading()

    async def _wait_rx(self, timeout: float) -> bytes:
        self._check_lost()
        self._resume_reading()
        if not self._rx:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._rx_event.wait(), timeout)
            self._check_lost()
        return self._take_rx()

    def _write(self, data: bytes) -> None:
        self._check_lost()
        if self._transport is None:
            raise LidarDisconnected(f"{self.port}: port is closed")
        self._transport.write(data)
        if self.capture is not None:
            self.capture.write_tx(data)

    async def _run(self, script: Script):
        result = None
        try:
            op = next(script)
            while True:
                result = await self._do(op)
                op = script.send(result)
        except StopIteration as stop:
            return stop.value

    async def _do(self, op):
        if isinstance(op, Write):
            self._write(op.data)
            await asyncio.sleep(0)
        elif isinstance(op, Sleep):
            await asyncio.sleep(op.seconds)
        elif isinstance(op, Drain):
            end = time.monotonic() + op.max_s
            while time.monotonic() < end:
                data = await self._wait_rx(op.quiet_s)
                if not data:
                    break
                self.proto.receive_data(data, self._rx_t)
                self.proto.events()
        elif isinstance(op, Expect):
            end = time.monotonic() + op.timeout
            while True:
                ev = self._take_event(op.types)
                if ev is not None:
                    return ev
                left = end - time.monotonic()
                if left <= 0:
                    return None
                data = await self._wait_rx(left)
                if data:
                    self.proto.receive_data(data, self._rx_t)
        elif isinstance(op, SetBaud):
            self._check_lost()
            try:
                self._transport.serial.baudrate = op.baud  # type: ignore[union-attr]
            except (serial.SerialException, OSError, ValueError, AttributeError) as e:
                raise LidarDisconnected(f"{self.port}: cannot set baud ({e})") from None
            self._rx.clear()
        elif isinstance(op, SetDTR):
            with contextlib.suppress(OSError, serial.SerialException, AttributeError):
                self._transport.serial.dtr = op.value  # type: ignore[union-attr]
        return None

    def _take_event(self, types: tuple[type, ...]):
        while True:
            ev = self.proto.next_event()
            if ev is None:
                return None
            if isinstance(ev, Revolution):
                self._pending.append(ev.scan)
            if isinstance(ev, types):
                return ev

    async def _read_scans(self) -> list[Scan]:
        while True:
            out = self._pending
            self._pending = []
            for ev in self.proto.events():
                if isinstance(ev, Revolution):
                    out.append(ev.scan)
            if out:
                self._pacer.delivered(out)
                return out
            # streaming: sleep until the next revolution should be complete, then decode all
            # that arrived in one call; only wait on the event when the line is quiet
            self._throttle = True
            await asyncio.sleep(self._pacer.next_wait(self.mode))
            self._check_lost()
            data = self._take_rx() if self._rx else await self._wait_rx(0.1)
            now = time.monotonic()
            if data:
                self.proto.receive_data(data, self._rx_t)
            last = self.proto.last_valid_sample_time
            if last is not None and time.time() - last < self.watchdog_s:
                self._last_ok = now
            elif now - self._last_ok > self.watchdog_s:
                log.warning("no valid sample for %.1f s: restarting the scan", self.watchdog_s)
                self.stats.watchdog_restarts += 1
                assert self.mode is not None
                await self._run(restart_script(self.proto, self.device, self.mode,
                                               self.motor_pwm))
                self._last_ok = time.monotonic()
