"""A fake RPLIDAR A2 on a pseudo-terminal, for tests, the simulator and demos.

::

    def room(angle_cw_deg, t):           # metres for each angle; 0 = no return
        return np.full_like(angle_cw_deg, 3.0)

    with Emulator(room, personality="A2M12") as emu:   # emu.start() returns the port path
        with Lidar(emu.path) as lidar:                  # real pyserial on the pty
            scan = next(lidar.iter_scans())

It answers every request the driver sends (STOP, RESET with a boot banner, SCAN,
FORCE_SCAN, EXPRESS_SCAN with a working mode, GET_INFO, GET_HEALTH, GET_SAMPLERATE,
GET_LIDAR_CONF for the mode table and rotation speed, SET_MOTOR_PWM, GET_ACC_BOARD_FLAG) and
streams the chosen mode at its real sample rate and rotation speed, with ranges from the
caller's ``range_fn(angle_cw_deg: ndarray, t: float) -> ndarray`` (metres, 0 = no return,
``t`` = seconds since :meth:`Emulator.start`). The angles handed to ``range_fn`` are the
angles the decoder will report for those samples (the capsule formats' optical offsets are
accounted for), so a decoded scan reproduces the function to within the format's range
quantisation.

Personalities: ``"A2M8"`` (model 0x28, 115200 baud, Standard 2 k / Express 4 k / Boost and
Sensitivity 8 k) and ``"A2M12"`` (model 0x2C, 256000 baud, 4 k / 8 k / 16 k / 16 k).
``"TEST"`` adds DenseBoost (0x85) and HQ (0x83) modes — formats real A2s do not send —
so every decoder can be exercised end to end. The emulator reads the baud rate the host set
on the pty (``TCGETS2``) and, like a real device at the wrong baud, ignores requests and
sends noise when it does not match, so baud probing is tested for real.

Faults: :class:`Faults` (per-byte bit-flip, drop and insert rates on the scan stream),
:meth:`Emulator.stall` (the device goes silent; samples are lost), and
:meth:`Emulator.disconnect` (the pty is closed, as on a USB unplug; with ``seconds`` it is
re-created behind the same path, as on a replug). :attr:`Emulator.path` is a symlink that
always points at the current pty, so a reconnecting driver finds it again.

CPU: one background thread that wakes every ``tick_s`` (20 ms) and generates that tick's
packets vectorised — about 1 % of one core for the A2M12's 16 k samples/s.

Requests sent while a scan streams are ignored (the device caches them until STOP; the
driver never relies on that), except STOP, RESET and SET_MOTOR_PWM.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import select
import shutil
import struct
import tempfile
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from . import encode as E
from . import protocol as P
from .decode import ultra_angle_offset_q16
from .errors import RPLidarError

RangeFn = Callable[[np.ndarray, float], np.ndarray]
_TCGETS2 = 0x802C542A  # Linux asm-generic; struct termios2 is 44 bytes


@dataclass
class Faults:
    """Per-byte fault rates applied to the scan stream (and, with ``responses=True``, to
    replies too). ``bit_flip_rate=0.01`` flips one random bit in 1 % of the bytes."""

    bit_flip_rate: float = 0.0
    drop_rate: float = 0.0
    insert_rate: float = 0.0
    responses: bool = False
    seed: int | None = None

    @property
    def active(self) -> bool:
        return (self.bit_flip_rate > 0) or (self.drop_rate > 0) or (self.insert_rate > 0)


@dataclass(frozen=True)
class Personality:
    name: str
    model: int
    firmware: tuple[int, int]
    hardware: int
    baud: int
    modes: tuple[P.ScanMode, ...]
    typical_mode: int
    serial: bytes = field(default=bytes.fromhex("F195 9A87 C5E3 92D3 A5E4 9EF0 6140 3D65"
                                                .replace(" ", "")))

    def banner(self) -> bytes:
        return (f"RP LIDAR System.\r\nFirmware Ver {self.firmware[0]}.{self.firmware[1]:02d} - rtm,"
                f" HW Ver {self.hardware}\r\nModel: {self.model:02x}\r\n").encode()


def _m(i: int, name: str, us: float, ans: int, dist: float = 12.0) -> P.ScanMode:
    return P.ScanMode(i, name, us, dist, ans)


PERSONALITIES: dict[str, Personality] = {
    "A2M8": Personality("A2M8", 0x28, (1, 29), 7, 115200, (
        _m(0, "Standard", 500.0, P.ANS_MEASUREMENT),
        _m(1, "Express", 250.0, P.ANS_CAPSULED),
        _m(2, "Boost", 125.0, P.ANS_ULTRA_CAPSULED),
        _m(3, "Sensitivity", 125.0, P.ANS_ULTRA_CAPSULED, 16.0)), typical_mode=3),
    "A2M12": Personality("A2M12", 0x2C, (1, 32), 6, 256000, (
        _m(0, "Standard", 250.0, P.ANS_MEASUREMENT),
        _m(1, "Express", 125.0, P.ANS_CAPSULED),
        _m(2, "Boost", 62.5, P.ANS_ULTRA_CAPSULED),
        _m(3, "Sensitivity", 62.5, P.ANS_ULTRA_CAPSULED)), typical_mode=3),
    "TEST": Personality("TEST", 0x2C, (1, 32), 6, 256000, (
        _m(0, "Standard", 250.0, P.ANS_MEASUREMENT),
        _m(1, "Express", 125.0, P.ANS_CAPSULED),
        _m(2, "Boost", 62.5, P.ANS_ULTRA_CAPSULED),
        _m(3, "Sensitivity", 62.5, P.ANS_ULTRA_CAPSULED),
        _m(4, "DenseBoost", 125.0, P.ANS_DENSE_CAPSULED),
        _m(5, "HQ", 500.0, P.ANS_HQ)), typical_mode=3),
}


class EmulatorError(RPLidarError):
    """The emulator could not start (no pty available) or was misused."""


class Emulator:
    """A fake A2 serving on a pty from a background thread."""

    def __init__(self, range_fn: RangeFn, personality: str = "A2M12",
                 faults: Faults | None = None, rpm: float = 600.0, *,
                 spinup_s: float = 0.1, check_baud: bool = True, tick_s: float = 0.02,
                 seed: int | None = 0, link_dir: str | None = None) -> None:
        if personality not in PERSONALITIES:
            raise EmulatorError(f"unknown personality {personality!r}; choose one of "
                                f"{', '.join(PERSONALITIES)}")
        if not rpm > 0:
            raise EmulatorError(f"rpm must be positive, got {rpm!r}")
        self.range_fn = range_fn
        self.personality = PERSONALITIES[personality]
        self.faults = faults or Faults()
        self.rpm = float(rpm)
        self.spinup_s = spinup_s
        self.check_baud = check_baud
        self.tick_s = tick_s
        self.health = P.Health(0, 0)
        self.requests_seen: list[str] = []
        self.bytes_sent = 0
        self._rng = np.random.default_rng(seed)
        self._fault_rng = np.random.default_rng(self.faults.seed)
        self._lock = threading.RLock()
        self._master: int | None = None
        self._slave: int | None = None
        self._tmpdir = link_dir
        self._own_tmpdir = link_dir is None
        self.path = ""
        self._thread: threading.Thread | None = None
        self._running = False
        self._t_start = 0.0
        self._inbuf = b""
        self._out = bytearray()
        self._stall_until = 0.0
        self._replug_at: float | None = None
        self._unplugged = False
        # motor and stream state
        self._pwm = P.DEFAULT_MOTOR_PWM
        self._motor_on_since = 0.0
        self._mode: P.ScanMode | None = None
        self._stream_t0 = 0.0
        self._emitted = 0  # samples emitted since stream start
        self._phase_deg = 0.0
        self._pending: tuple | None = None  # lookahead capsule (start_q6, dist, extra)
        self._first_packet = True

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> str:
        """Create the pty, start serving; returns the port path (a stable symlink)."""
        if self._running:
            return self.path
        if self._tmpdir is None:
            self._tmpdir = tempfile.mkdtemp(prefix="rplidar-emu-")
        self.path = os.path.join(self._tmpdir, "ttyRPLIDAR")
        self._open_pty()
        self._t_start = time.monotonic()
        self._motor_on_since = self._t_start - 10.0
        self._running = True
        self._thread = threading.Thread(target=self._serve, name="rplidar-emulator", daemon=True)
        self._thread.start()
        return self.path

    def stop(self) -> None:
        """Stop serving and remove the pty and its symlink."""
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close_pty()
        if self._own_tmpdir and self._tmpdir:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None

    def __enter__(self) -> Emulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- runtime control ------------------------------------------------------------------------
    def set_faults(self, faults: Faults | None = None, **rates: float) -> None:
        """Replace the fault settings: ``set_faults(Faults(...))`` or
        ``set_faults(bit_flip_rate=0.01)``; ``set_faults()`` clears them."""
        f = faults or Faults(**rates)
        with self._lock:
            self.faults = f
            if f.seed is not None:
                self._fault_rng = np.random.default_rng(f.seed)

    def stall(self, seconds: float) -> None:
        """Go silent for ``seconds`` (samples of that time are lost, as in a device hang)."""
        self._stall_until = time.monotonic() + seconds

    def disconnect(self, seconds: float | None = None) -> None:
        """Unplug: close the pty (the host's reads fail). With ``seconds``, plug back in after
        that long, behind the same :attr:`path`; else call :meth:`replug`."""
        with self._lock:
            self._close_pty()
            self._unplugged = True
            self._mode = None
            self._replug_at = None if seconds is None else time.monotonic() + seconds

    def replug(self) -> None:
        with self._lock:
            if self._unplugged:
                self._open_pty()
                self._unplugged = False
                self._replug_at = None
                self._motor_on_since = time.monotonic() - 10.0
                self._pwm = P.DEFAULT_MOTOR_PWM

    @property
    def streaming_mode(self) -> str | None:
        m = self._mode
        return m.name if m is not None else None

    # -- pty ------------------------------------------------------------------------------------
    def _open_pty(self) -> None:
        try:
            master, slave = os.openpty()
        except OSError as e:
            raise EmulatorError(f"cannot create a pseudo-terminal: {e}") from None
        tty.setraw(slave)
        fl = fcntl.fcntl(master, fcntl.F_GETFL)
        fcntl.fcntl(master, fcntl.F_SETFL, fl | os.O_NONBLOCK)
        self._master, self._slave = master, slave
        self._inbuf = b""
        self._out.clear()
        tmp = self.path + ".new"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.path)

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None
        if self.path:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)

    def _host_baud(self) -> int | None:
        if self._slave is None:
            return None
        buf = bytearray(44)
        try:
            fcntl.ioctl(self._slave, _TCGETS2, buf)
        except OSError:
            return None
        return struct.unpack_from("<I", buf, 40)[0]  # c_ospeed

    def _baud_ok(self) -> bool:
        if not self.check_baud:
            return True
        b = self._host_baud()
        return b is None or b == self.personality.baud

    # -- main loop ------------------------------------------------------------------------------
    def _serve(self) -> None:
        while self._running:
            with self._lock:
                master = self._master
                if self._unplugged and self._replug_at is not None \
                        and time.monotonic() >= self._replug_at:
                    self.replug()
                    master = self._master
            if master is None:
                time.sleep(0.01)
                continue
            try:
                r, _, _ = select.select([master], [], [], self.tick_s)
            except (OSError, ValueError):
                time.sleep(0.01)
                continue
            with self._lock:
                if self._master != master:
                    continue
                if r:
                    try:
                        data = os.read(master, 4096)
                    except OSError as e:
                        data = b""
                        if e.errno not in (errno.EAGAIN, errno.EIO):
                            raise
                    if data:
                        self._on_host_bytes(data)
                self._emit_stream()
                self._flush()

    def _flush(self) -> None:
        if not self._out or self._master is None:
            return
        try:
            n = os.write(self._master, bytes(self._out[:4096]))
        except OSError as e:
            if e.errno in (errno.EAGAIN, errno.EIO):
                n = 0
            else:
                raise
        self.bytes_sent += n
        del self._out[:n]
        if len(self._out) > 1 << 16:  # the host is not reading: drop (a UART overrun)
            del self._out[:len(self._out) - (1 << 16)]

    def _send(self, data: bytes, stream: bool) -> None:
        if stream and not self._baud_ok():
            data = self._rng.integers(0, 256, len(data), dtype=np.uint8).tobytes()
        f = self.faults
        if f.active and (stream or f.responses):
            data = self._apply_faults(data, f)
        self._out += data

    def _apply_faults(self, data: bytes, f: Faults) -> bytes:
        rng = self._fault_rng
        a = np.frombuffer(data, dtype=np.uint8).copy()
        n = a.shape[0]
        if f.bit_flip_rate > 0:
            hit = rng.random(n) < f.bit_flip_rate
            a[hit] ^= (1 << rng.integers(0, 8, int(hit.sum()))).astype(np.uint8)
        if f.drop_rate > 0:
            a = a[rng.random(a.shape[0]) >= f.drop_rate]
        if f.insert_rate > 0:
            ins = np.flatnonzero(rng.random(a.shape[0]) < f.insert_rate)
            if ins.shape[0]:
                a = np.insert(a, ins, rng.integers(0, 256, ins.shape[0], dtype=np.uint8))
        return a.tobytes()

    # -- requests -------------------------------------------------------------------------------
    def _on_host_bytes(self, data: bytes) -> None:
        if not self._baud_ok():
            self._inbuf = b""
            return  # at the wrong baud the device sees framing garbage
        reqs, self._inbuf = P.parse_requests(self._inbuf + data)
        for r in reqs:
            self.requests_seen.append(r.name)
            self._handle(r)

    def _reply(self, dtype: int, body: bytes) -> None:
        self._send(P.Descriptor(len(body), 0, dtype).encode() + body, stream=False)

    def _handle(self, r: P.Request) -> None:
        pers = self.personality
        cmd = r.cmd
        if cmd == P.CMD_STOP:
            self._mode = None
            return
        if cmd == P.CMD_RESET:
            self._mode = None
            self._send(pers.banner(), stream=False)
            return
        if cmd == P.CMD_SET_MOTOR_PWM and len(r.payload) >= 2:
            pwm = int.from_bytes(r.payload[:2], "little")
            if pwm and not self._pwm:
                self._motor_on_since = time.monotonic()
            self._pwm = pwm
            return
        if self._mode is not None:
            return  # cached by a real device until STOP; ignored here
        if cmd == P.CMD_GET_INFO:
            info = P.DeviceInfo(pers.model, pers.firmware[0], pers.firmware[1], pers.hardware,
                                pers.serial)
            self._reply(P.ANS_DEVINFO, info.encode())
        elif cmd == P.CMD_GET_HEALTH:
            self._reply(P.ANS_HEALTH, self.health.encode())
        elif cmd == P.CMD_GET_SAMPLERATE:
            std = next((m for m in pers.modes if m.answer_type == P.ANS_MEASUREMENT), None)
            exp = next((m for m in pers.modes if m.answer_type == P.ANS_CAPSULED), None)
            self._reply(P.ANS_SAMPLERATE, struct.pack(
                "<HH", int(std.us_per_sample if std else 476),
                int(exp.us_per_sample if exp else 476)))
        elif cmd == P.CMD_GET_ACC_BOARD_FLAG:
            self._reply(P.ANS_ACC_BOARD_FLAG, struct.pack("<I", 1))
        elif cmd == P.CMD_GET_LIDAR_CONF:
            self._reply(P.ANS_GET_LIDAR_CONF, self._conf(r.payload))
        elif cmd in (P.CMD_SCAN, P.CMD_FORCE_SCAN):
            mode = next((m for m in pers.modes if m.answer_type == P.ANS_MEASUREMENT), None)
            if mode is not None:
                self._start_stream(mode)
        elif cmd == P.CMD_EXPRESS_SCAN and len(r.payload) >= 1:
            wm = r.payload[0]
            mode = None
            if wm == 0:  # legacy express
                mode = next((m for m in pers.modes if m.answer_type == P.ANS_CAPSULED), None)
            elif wm < len(pers.modes):
                mode = pers.modes[wm]
            if mode is not None:
                self._start_stream(mode)

    def _conf(self, payload: bytes) -> bytes:
        modes = self.personality.modes
        if len(payload) < 4:
            return bytes(4)
        ct = int.from_bytes(payload[:4], "little")
        echo = payload[:4]
        mid = int.from_bytes(payload[4:6], "little") if len(payload) >= 6 else None
        mode = modes[mid] if mid is not None and mid < len(modes) else None
        if ct == P.CONF_SCAN_MODE_COUNT:
            return echo + struct.pack("<H", len(modes))
        if ct == P.CONF_SCAN_MODE_TYPICAL:
            return echo + struct.pack("<H", self.personality.typical_mode)
        if ct == P.CONF_DESIRED_ROT_FREQ:
            return echo + struct.pack("<HH", int(self.rpm), P.DEFAULT_MOTOR_PWM)
        if mode is None:
            return echo
        if ct == P.CONF_SCAN_MODE_US_PER_SAMPLE:
            return echo + struct.pack("<I", round(mode.us_per_sample * 256))
        if ct == P.CONF_SCAN_MODE_MAX_DISTANCE:
            return echo + struct.pack("<I", round(mode.max_distance_m * 256))
        if ct == P.CONF_SCAN_MODE_ANS_TYPE:
            return echo + bytes((mode.answer_type,))
        if ct == P.CONF_SCAN_MODE_NAME:
            return echo + mode.name.encode() + b"\0"
        return echo

    # -- streaming ------------------------------------------------------------------------------
    def _start_stream(self, mode: P.ScanMode) -> None:
        self._send(P.Descriptor(P.PACKET_LEN[mode.answer_type], 1, mode.answer_type).encode(),
                   stream=False)
        self._mode = mode
        self._stream_t0 = max(time.monotonic(), self._motor_on_since + self.spinup_s)
        self._emitted = 0
        self._phase_deg = float(self._rng.uniform(0, 360))
        self._pending = None
        self._first_packet = True

    def _emit_stream(self) -> None:
        mode = self._mode
        if mode is None:
            return
        now = time.monotonic()
        rate = 1e6 / mode.us_per_sample
        if not self._pwm or now < self._stall_until:
            # motor stopped or device hung: no data; the lost time is not caught up
            self._stream_t0 = now - self._emitted / rate
            if not self._pwm:
                self._stream_t0 = max(self._stream_t0, now)
            return
        if now < self._stream_t0:
            return
        due = int((now - self._stream_t0) * rate)
        spp = P.SAMPLES_PER_PACKET[mode.answer_type]
        n_packets = (due - self._emitted) // spp
        if n_packets <= 0:
            return
        n_packets = min(n_packets, max(1, int(0.5 * rate / spp)))  # at most 0.5 s at once
        self._send(self._packets(mode, n_packets, rate, spp), stream=True)

    def _angles(self, first: int, count: int, rate: float) -> np.ndarray:
        per_rev = rate * 60.0 / self.rpm
        return np.mod(self._phase_deg + np.arange(first, first + count) * (360.0 / per_rev), 360.0)

    def _ranges_mm(self, angle_deg: np.ndarray, max_m: float) -> np.ndarray:
        t = time.monotonic() - self._t_start
        try:
            r = np.asarray(self.range_fn(np.mod(angle_deg, 360.0), t), dtype=np.float64)
            r = np.broadcast_to(r, angle_deg.shape)
        except Exception:  # a broken range function must not kill the device thread
            r = np.zeros(angle_deg.shape)
        r = np.where(np.isfinite(r) & (r > 0) & (r <= max_m), r, 0.0)
        return np.round(r * 1000.0).astype(np.int64)

    def _packets(self, mode: P.ScanMode, n: int, rate: float, spp: int) -> bytes:
        at = mode.answer_type
        first = self._emitted
        maxd = mode.max_distance_m
        if at == P.ANS_MEASUREMENT:
            ang = self._angles(first, n, rate)
            prev = self._angles(first - 1, 1, rate)[0] if first else 360.0
            start = np.empty(n, dtype=bool)
            start[0] = first == 0 or ang[0] < prev
            start[1:] = ang[1:] < ang[:-1]
            d = self._ranges_mm(ang, maxd)
            self._emitted += n
            q = np.where(d > 0, 47, 0)
            return E.encode_standard(ang, d, q, start)
        if at == P.ANS_HQ:
            ang = self._angles(first, n * 96, rate)
            prev = self._angles(first - 1, 1, rate)[0] if first else 360.0
            start = np.empty(ang.shape[0], dtype=bool)
            start[0] = first == 0 or ang[0] < prev
            start[1:] = ang[1:] < ang[:-1]
            d = self._ranges_mm(ang, maxd)
            self._emitted += n * 96
            out = []
            q14 = E.deg_to_q14(ang)
            ts = int((time.monotonic() - self._t_start) * 1e6)
            for i in range(n):
                s = slice(i * 96, (i + 1) * 96)
                out.append(E.encode_hq(q14[s], d[s] * 4, np.where(d[s] > 0, 188, 0), start[s], ts))
            return b"".join(out)
        # capsule formats: generate capsules first..first+n (one lookahead), emit n of them
        caps = []
        if self._pending is None:
            self._pending = self._capsule(mode, first, rate, spp)
        for i in range(1, n + 1):
            caps.append(self._capsule(mode, first + i * spp, rate, spp))
        seq = [self._pending, *caps]
        out = []
        for i in range(n):
            cur, nxt = seq[i], seq[i + 1]
            new_scan = self._first_packet
            self._first_packet = False
            if at == P.ANS_CAPSULED:
                out.append(E.encode_express(cur[0], cur[1], cur[2], new_scan))
            elif at == P.ANS_ULTRA_CAPSULED:
                out.append(E.encode_ultra(cur[0], cur[1], int(nxt[1][0]), new_scan))
            else:
                out.append(E.encode_dense(cur[0], cur[1], new_scan))
        self._pending = seq[n]
        self._emitted += n * spp
        return b"".join(out)

    def _capsule(self, mode: P.ScanMode, first: int, rate: float, spp: int) -> tuple:
        """(start_q6, distances mm, dθ q3) for the capsule whose first sample is ``first``;
        ranges are sampled at the angles the decoder will report."""
        a0 = self._angles(first, 1, rate)[0]
        start_q6 = round(a0 * 64) % (360 * 64)
        step = 360.0 / (rate * 60.0 / self.rpm)
        nominal = start_q6 / 64.0 + step * np.arange(spp)
        at = mode.answer_type
        if at == P.ANS_CAPSULED:
            dtheta_q3 = np.full(spp, 44, dtype=np.int64)  # 5.5°, like real A2 optics
            d = self._ranges_mm(nominal - 5.5, mode.max_distance_m)
            return start_q6, np.minimum(d, 16383), dtheta_q3
        if at == P.ANS_ULTRA_CAPSULED:
            guess = self._ranges_mm(nominal - 7.5, mode.max_distance_m)
            off = ultra_angle_offset_q16(guess * 4) * (180.0 / np.pi) / 65536.0
            return start_q6, self._ranges_mm(nominal - off, mode.max_distance_m), None
        return start_q6, self._ranges_mm(nominal, mode.max_distance_m), None
