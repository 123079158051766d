"""asyncio transport (pyserial-asyncio-fast): :class:`AsyncLidar`.

::

    async with AsyncLidar("/dev/ttyUSB0", mode="typical") as lidar:
        async for scan in lidar.scans():
            ...

The session logic is :class:`~rplidar_driver.link.LidarLink`'s, the same as the blocking
:class:`~rplidar_driver.Lidar`'s; this module only moves bytes. While streaming it stops
watching the port once a read drains it, and re-arms it when the next revolution is due
(:mod:`.pacing`), because waking the event loop costs more CPU than decoding; a late
revolution is polled for every ``coalesce_s``.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator

import serial
import serial_asyncio_fast

from . import link
from . import protocol as P
from .capture import CaptureWriter
from .errors import LidarDisconnected, PortError
from .link import LidarLink, Steps
from .pacing import POLL_S
from .scan import Scan
from .session import DeviceState, Open, Read, Script, Sleep, Write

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
        # a short read drained the OS buffer: stop watching the fd until the next paced read
        if o._throttle and self.transport is not None and len(data) < _READ_CHUNK:
            self.transport.pause_reading()

    def connection_lost(self, exc: Exception | None) -> None:
        self.owner._lost = exc or ConnectionError("port closed")
        self.owner._rx_event.set()


class AsyncLidar(LidarLink):
    """An asyncio RPLIDAR session; see the module docstring."""

    def __init__(self, port: str, baud: int | None = None, mode: str | int = "typical",
                 motor_pwm: int | None = None, *, timeout: float = link.REPLY_TIMEOUT_S,
                 watchdog_s: float = link.WATCHDOG_S, coalesce_s: float = POLL_S,
                 capture: CaptureWriter | None = None) -> None:
        super().__init__(port, baud, mode, motor_pwm, timeout, watchdog_s, coalesce_s,
                         capture)
        self.coalesce_s = coalesce_s
        self._transport: serial_asyncio_fast.SerialTransport | None = None
        self._rx = bytearray()
        self._rx_event = asyncio.Event()
        self._throttle = False
        self._lost: Exception | None = None

    async def __aenter__(self) -> AsyncLidar:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def connect(self) -> DeviceState:
        return await self._run(self._connect())

    async def get_health(self) -> P.Health:
        return await self._run(self._get_health())

    async def start_motor(self, pwm: int | None = None) -> None:
        await self._run(self._start_motor(pwm))

    async def stop_motor(self) -> None:
        await self._run(self._motor(0))

    async def start_scan(self, mode: str | int | None = None) -> None:
        await self._run(self._start_scan(mode))

    async def stop(self) -> None:
        """STOP the scan (motor keeps spinning)."""
        await self._run(self._stop())

    async def scans(self, max_count: int | None = None, *, reconnect: bool = False,
                    reconnect_timeout: float | None = link.RECONNECT_TIMEOUT_S
                    ) -> AsyncIterator[Scan]:
        """Yield one :class:`Scan` per revolution; raises :class:`LidarDisconnected` on
        unplug unless ``reconnect=True`` (then reconnects with backoff and carries on)."""
        await self._run(self._begin_scans())
        left = max_count
        while left is None or left > 0:
            batch = await self._run(self._next_scans(left, reconnect, reconnect_timeout))
            left = None if left is None else left - len(batch)
            for s in batch:
                yield s

    async def reconnect(self, timeout: float | None = link.RECONNECT_TIMEOUT_S,
                        backoff: float = link.RECONNECT_BACKOFF_S,
                        max_backoff: float = link.RECONNECT_MAX_BACKOFF_S) -> DeviceState:
        """Re-open and re-run the connect sequence with exponential backoff."""
        return await self._run(self._reconnect(timeout, backoff, max_backoff))

    async def close(self) -> None:
        """STOP, motor off, close. Never raises on a dead port."""
        await self._run(self._close())

    # -- the port -------------------------------------------------------------------------------
    async def _run(self, script: Script):
        steps = Steps(script)
        for op in steps:
            with steps.outcome():
                steps.value = await self._do(op)
        return steps.result

    async def _do(self, op):
        if isinstance(op, Read):
            return await self._read(op.timeout, op.paced)
        if isinstance(op, Write):
            self._write(op.data)
            return await asyncio.sleep(0)
        if isinstance(op, Sleep):
            return await asyncio.sleep(op.seconds)
        if isinstance(op, Open):
            return await self._open(op.baud)
        raise TypeError(f"not a port operation: {op!r}")

    def _is_open(self) -> bool:
        return self._transport is not None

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
        return data

    async def _read(self, timeout: float, paced: bool) -> bytes:
        self._check_lost()
        if paced:
            self._throttle = True
            if self._rx:  # the port stays paused until the next read that finds nothing
                return self._take_rx()
        if self._transport is not None:
            with contextlib.suppress(Exception):
                self._transport.resume_reading()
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

    def _flush_input(self) -> None:
        self._rx.clear()

    def _set_baud(self, baud: int) -> None:
        self._check_lost()
        try:
            self._transport.serial.baudrate = baud  # type: ignore[union-attr]
        except (serial.SerialException, OSError, ValueError, AttributeError) as e:
            raise LidarDisconnected(f"{self.port}: cannot set baud ({e})") from None
        self._rx.clear()

    def _set_dtr(self, value: bool) -> None:
        with contextlib.suppress(OSError, serial.SerialException, AttributeError):
            self._transport.serial.dtr = value  # type: ignore[union-attr]
