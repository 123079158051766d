"""Blocking transport (pyserial): :class:`Lidar`.

::

    with Lidar("/dev/ttyUSB0", mode="Sensitivity") as lidar:
        print(lidar.info.model_name, lidar.health.status_name)
        for scan in lidar.iter_scans(max_count=10):
            print(scan.mode, len(scan), scan.distance_m.max())

``iter_scans`` raises :class:`~rplidar_driver.errors.LidarDisconnected` when the port goes
away, unless ``reconnect=True``, in which case it calls :meth:`Lidar.reconnect` (exponential
backoff) and carries on. A watchdog restarts the scan (RESET + start) when no valid sample
arrived for ``watchdog_s`` seconds. Leaving the ``with`` block (or a SIGINT/SIGTERM that
ends the program) sends STOP and turns the motor off.

The session logic is :class:`~rplidar_driver.link.LidarLink`'s; this module only moves bytes.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

import serial

from . import link
from . import protocol as P
from .capture import CaptureWriter
from .errors import LidarDisconnected, PortError
from .link import LidarLink, Steps
from .pacing import POLL_S
from .scan import Scan
from .session import DeviceState, Open, Read, Script, Sleep, Write


class Lidar(LidarLink):
    """A blocking RPLIDAR session. Opening the port and the connect sequence happen in
    :meth:`connect` (called by ``__enter__``), never in ``__init__``."""

    def __init__(self, port: str, baud: int | None = None, mode: str | int = "typical",
                 motor_pwm: int | None = None, *, timeout: float = link.REPLY_TIMEOUT_S,
                 watchdog_s: float = link.WATCHDOG_S, capture: CaptureWriter | None = None) -> None:
        super().__init__(port, baud, mode, motor_pwm, timeout, watchdog_s, POLL_S,
                         capture)
        self._ser: serial.Serial | None = None

    def __enter__(self) -> Lidar:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def connect(self) -> DeviceState:
        """Open the port and run the connect sequence (baud probe, info, health, modes)."""
        return self._run(self._connect())

    def get_health(self) -> P.Health:
        return self._run(self._get_health())

    def start_motor(self, pwm: int | None = None) -> None:
        self._run(self._start_motor(pwm))

    def stop_motor(self) -> None:
        self._run(self._motor(0))

    def start_scan(self, mode: str | int | None = None) -> None:
        self._run(self._start_scan(mode))

    def stop(self) -> None:
        """STOP the scan (motor keeps spinning)."""
        self._run(self._stop())

    def iter_scans(self, max_count: int | None = None, *, reconnect: bool = False,
                   reconnect_timeout: float | None = link.RECONNECT_TIMEOUT_S) -> Iterator[Scan]:
        """Yield one :class:`Scan` per revolution, starting the scan if needed."""
        self._run(self._begin_scans())
        left = max_count
        while left is None or left > 0:
            batch = self._run(self._next_scans(left, reconnect, reconnect_timeout))
            left = None if left is None else left - len(batch)
            yield from batch

    def reconnect(self, timeout: float | None = link.RECONNECT_TIMEOUT_S,
                  backoff: float = link.RECONNECT_BACKOFF_S,
                  max_backoff: float = link.RECONNECT_MAX_BACKOFF_S) -> DeviceState:
        """Re-open the port and redo the connect sequence, with exponential backoff.

        Raises :class:`LidarDisconnected` if the device did not come back in ``timeout``.
        """
        return self._run(self._reconnect(timeout, backoff, max_backoff))

    def close(self) -> None:
        """STOP, motor off, close the port. Safe to call twice; never raises on a dead port."""
        self._run(self._close())

    # -- the port -------------------------------------------------------------------------------
    def _run(self, script: Script):
        steps = Steps(script)
        for op in steps:
            with steps.outcome():
                steps.value = self._do(op)
        return steps.result

    def _do(self, op):
        if isinstance(op, Read):
            return self._read()
        if isinstance(op, Write):
            return self._write(op.data)
        if isinstance(op, Sleep):
            return time.sleep(op.seconds)
        if isinstance(op, Open):
            return self._open(op.baud)
        raise TypeError(f"not a port operation: {op!r}")

    def _is_open(self) -> bool:
        return self._ser is not None

    def _open(self, baud: int) -> None:
        try:
            self._ser = serial.Serial(self.port, baud, timeout=0.05, write_timeout=1.0,
                                      dsrdtr=False, rtscts=False)
        except (serial.SerialException, OSError, ValueError) as e:
            raise PortError(f"cannot open {self.port}: {e}") from None

    def _close_port(self) -> None:
        if self._ser is not None:
            with contextlib.suppress(Exception):
                self._ser.close()
        self._ser = None

    def _io_error(self, e: BaseException) -> LidarDisconnected:
        self._close_port()
        return LidarDisconnected(f"{self.port}: device disconnected ({e})")

    def _port(self) -> serial.Serial:
        if self._ser is None:
            raise LidarDisconnected(f"{self.port}: port is closed")
        return self._ser

    def _read(self) -> bytes:
        """What arrived, waiting at most the port's 50 ms read timeout for the first byte."""
        ser = self._port()
        try:
            return ser.read(ser.in_waiting or 1)
        except (serial.SerialException, OSError) as e:
            raise self._io_error(e) from None

    def _write(self, data: bytes) -> None:
        ser = self._port()
        try:
            ser.write(data)
            ser.flush()
        except (serial.SerialException, OSError) as e:
            raise self._io_error(e) from None

    def _flush_input(self) -> None:
        with contextlib.suppress(Exception):
            self._port().reset_input_buffer()

    def _set_baud(self, baud: int) -> None:
        ser = self._port()
        try:
            ser.baudrate = baud
            ser.reset_input_buffer()
        except (serial.SerialException, OSError, ValueError) as e:
            raise self._io_error(e) from None

    def _set_dtr(self, value: bool) -> None:
        with contextlib.suppress(OSError, serial.SerialException, AttributeError):
            self._ser.dtr = value  # type: ignore[union-attr]  # a pty has no DTR
