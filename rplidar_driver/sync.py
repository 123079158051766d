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
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator

import serial

from . import protocol as P
from .capture import CaptureWriter
from .core import LidarProtocol, Revolution
from .errors import LidarDisconnected, PortError, RPLidarError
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
    connect_script,
    motor_script,
    restart_script,
    start_scan_script,
    stop_script,
)

log = logging.getLogger("rplidar_driver")

#: While streaming, poll this often when a revolution is late (see :mod:`.pacing`).
READ_POLL_S = 0.01


class Lidar(DeviceView):
    """A blocking RPLIDAR session. Opening the port and the connect sequence happen in
    :meth:`connect` (called by ``__enter__``), never in ``__init__``."""

    def __init__(self, port: str, baud: int | None = None, mode: str | int = "typical",
                 motor_pwm: int | None = None, *, timeout: float = 0.5,
                 watchdog_s: float = 2.0, capture: CaptureWriter | None = None) -> None:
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
        self._ser: serial.Serial | None = None
        self._pending: list[Scan] = []
        self._pacer = RevolutionPacer(READ_POLL_S)
        self._rx_t = 0.0

    # -- public API -----------------------------------------------------------------------------
    def __enter__(self) -> Lidar:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def connect(self) -> DeviceState:
        """Open the port and run the connect sequence (baud probe, info, health, modes)."""
        self._open(self.baud or 115200)
        try:
            self.device = self._run(connect_script(self.proto, self.baud, self.timeout))
        except BaseException:
            self._close_port()
            raise
        self.mode = self.device.find_mode(self.mode_request)
        return self.device

    def get_health(self) -> P.Health:
        from .session import _request

        h = self._run(_request(self.proto, P.get_health(), (P.Health,), self.timeout))
        if h is None:
            from .errors import LidarTimeout

            raise LidarTimeout("no reply to GET_HEALTH")
        self.device.health = h
        return h

    def start_motor(self, pwm: int | None = None) -> None:
        self._run(motor_script(self.proto, self.device,
                               pwm or self.motor_pwm or self.device.pwm_ref or P.DEFAULT_MOTOR_PWM))

    def stop_motor(self) -> None:
        self._run(motor_script(self.proto, self.device, 0))

    def start_scan(self, mode: str | int | None = None) -> None:
        if mode is not None:
            self.mode = self.device.find_mode(mode)
        assert self.mode is not None, "connect() first"
        if self.capture is not None:
            self.capture.write_meta({"mode": self.mode.to_dict()})
        self._run(start_scan_script(self.proto, self.device, self.mode, self.motor_pwm))
        self._last_ok = time.monotonic()

    def stop(self) -> None:
        """STOP the scan (motor keeps spinning)."""
        if self._ser is not None:
            self._run(stop_script(self.proto, self.device, motor_off=False))

    def iter_scans(self, max_count: int | None = None, *, reconnect: bool = False,
                   reconnect_timeout: float | None = 30.0) -> Iterator[Scan]:
        """Yield one :class:`Scan` per revolution, starting the scan if needed."""
        if self._ser is None:
            self.connect()
        if not self.proto.streaming:
            self.start_scan()
        count = 0
        while max_count is None or count < max_count:
            try:
                scans = self._read_scans()
            except LidarDisconnected:
                if not reconnect:
                    raise
                self.reconnect(timeout=reconnect_timeout)
                self.start_scan()
                continue
            for s in scans:
                yield s
                count += 1
                if max_count is not None and count >= max_count:
                    return

    def reconnect(self, timeout: float | None = 30.0, backoff: float = 0.2,
                  max_backoff: float = 5.0) -> DeviceState:
        """Re-open the port and redo the connect sequence, with exponential backoff.

        Raises :class:`LidarDisconnected` if the device did not come back in ``timeout``.
        """
        self._close_port()
        deadline = None if timeout is None else time.monotonic() + timeout
        delay = backoff
        last: Exception | None = None
        while deadline is None or time.monotonic() < deadline:
            try:
                self.proto = self._fresh_proto()
                self.connect()
                self.stats.reconnects += 1
                log.info("reconnected to %s", self.port)
                return self.device
            except RPLidarError as e:
                last = e
                time.sleep(delay)
                delay = min(delay * 2, max_backoff)
        raise LidarDisconnected(f"{self.port}: device did not come back within {timeout} s "
                                f"(last error: {last})")

    def close(self) -> None:
        """STOP, motor off, close the port. Safe to call twice; never raises on a dead port."""
        if self._ser is None:
            return
        with contextlib.suppress(RPLidarError, OSError, serial.SerialException):
            self._run(stop_script(self.proto, self.device, motor_off=True))
        self._close_port()

    # -- internals ------------------------------------------------------------------------------
    def _fresh_proto(self) -> LidarProtocol:
        p = LidarProtocol()
        p.stats = self.proto.stats
        return p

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

    def _read(self) -> bytes:
        ser = self._ser
        if ser is None:
            raise LidarDisconnected(f"{self.port}: port is closed")
        try:
            data = ser.read(ser.in_waiting or 1)
        except (serial.SerialException, OSError) as e:
            raise self._io_error(e) from None
        self._rx_t = time.time()
        if data and self.capture is not None:
            self.capture.write_rx(data, self._rx_t)
        return data

    def _write(self, data: bytes) -> None:
        ser = self._ser
        if ser is None:
            raise LidarDisconnected(f"{self.port}: port is closed")
        try:
            ser.write(data)
            ser.flush()
        except (serial.SerialException, OSError) as e:
            raise self._io_error(e) from None
        if self.capture is not None:
            self.capture.write_tx(data)

    def _run(self, script: Script):
        """Execute a session script's operations on the serial port."""
        result = None
        try:
            op = next(script)
            while True:
                result = self._do(op)
                op = script.send(result)
        except StopIteration as stop:
            return stop.value

    def _do(self, op):
        if isinstance(op, Write):
            self._write(op.data)
        elif isinstance(op, Sleep):
            time.sleep(op.seconds)
        elif isinstance(op, Drain):
            end = time.monotonic() + op.max_s
            quiet_since = time.monotonic()
            while time.monotonic() < end:
                data = self._read()
                now = time.monotonic()
                if data:
                    self.proto.receive_data(data, self._rx_t)
                    self.proto.events()
                    quiet_since = now
                elif now - quiet_since >= op.quiet_s:
                    break
            with contextlib.suppress(Exception):
                self._ser.reset_input_buffer()  # type: ignore[union-attr]
        elif isinstance(op, Expect):
            end = time.monotonic() + op.timeout
            while True:
                ev = self._take_event(op.types)
                if ev is not None:
                    return ev
                if time.monotonic() >= end:
                    return None
                data = self._read()
                if data:
                    self.proto.receive_data(data, self._rx_t)
        elif isinstance(op, SetBaud):
            try:
                self._ser.baudrate = op.baud  # type: ignore[union-attr]
                self._ser.reset_input_buffer()  # type: ignore[union-attr]
            except (serial.SerialException, OSError, ValueError) as e:
                raise self._io_error(e) from None
        elif isinstance(op, SetDTR):
            with contextlib.suppress(OSError, serial.SerialException):
                self._ser.dtr = op.value  # type: ignore[union-attr]  # a pty has no DTR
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

    def _read_scans(self) -> list[Scan]:
        """Block until at least one revolution is complete (running the watchdog)."""
        while True:
            out = self._pending
            self._pending = []
            for ev in self.proto.events():
                if isinstance(ev, Revolution):
                    out.append(ev.scan)
            if out:
                self._pacer.delivered(out)
                return out
            # sleep until the next revolution should be complete, then decode all that
            # arrived in one call (one wake-up per revolution, not per USB packet)
            time.sleep(self._pacer.next_wait(self.mode))
            data = self._read()
            now = time.monotonic()
            if data:
                self.proto.receive_data(data, self._rx_t)
            last = self.proto.last_valid_sample_time
            if last is not None and time.time() - last < self.watchdog_s:
                self._last_ok = now
            elif now - getattr(self, "_last_ok", now) > self.watchdog_s:
                log.warning("no valid sample for %.1f s: restarting the scan", self.watchdog_s)
                self.stats.watchdog_restarts += 1
                assert self.mode is not None
                self._run(restart_script(self.proto, self.device, self.mode, self.motor_pwm))
                self._last_ok = time.monotonic()
