"""The sans-IO protocol core (h11 style): bytes in, events out, no I/O inside.

Usage::

    proto = LidarProtocol()
    port.write(proto.send(protocol.get_info()))
    proto.receive_data(port.read(64), time.time())
    for event in proto.events():
        ...  # DeviceInfo, Health, ScanStarted, Revolution, ...

The core tracks what the device should answer to the last request, hunts the response
descriptor ``A5 5A`` byte by byte (so junk, a boot banner or a previous session's scan
stream before it is skipped, never misread), parses single responses, and in scan mode
hands every byte to the streaming decoder of the descriptor's answer type and the
revolution assembler. A transport only moves bytes and calls :meth:`LidarProtocol.send` /
:meth:`LidarProtocol.receive_data`; the capture replayer drives the very same object.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from . import protocol as P
from .decode import DecoderStats, NodeBatch, make_decoder
from .scan import RevolutionAssembler, Scan

DEFAULT_MODE_NAMES = {P.ANS_MEASUREMENT: "Standard", P.ANS_CAPSULED: "Express",
                      P.ANS_ULTRA_CAPSULED: "Boost", P.ANS_DENSE_CAPSULED: "DenseBoost",
                      P.ANS_HQ: "HQ"}
DEFAULT_US_PER_SAMPLE = {P.ANS_MEASUREMENT: 500.0, P.ANS_CAPSULED: 250.0,
                         P.ANS_ULTRA_CAPSULED: 125.0, P.ANS_DENSE_CAPSULED: 125.0,
                         P.ANS_HQ: 125.0}
_SINGLE_LEN = {P.ANS_DEVINFO: (20, 20), P.ANS_HEALTH: (3, 3), P.ANS_SAMPLERATE: (4, 4),
               P.ANS_ACC_BOARD_FLAG: (4, 4), P.ANS_GET_LIDAR_CONF: (4, 1024),
               P.ANS_SET_LIDAR_CONF: (4, 1024)}
_MAX_BANNER = 1024


# --- events ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class AccBoardFlag:
    flags: int

    @property
    def motor_pwm_supported(self) -> bool:
        return bool(self.flags & 1)


@dataclass(frozen=True)
class ScanStarted:
    """The scan descriptor arrived; measurement packets follow."""

    descriptor: P.Descriptor
    mode: str


@dataclass(frozen=True)
class Revolution:
    scan: Scan


@dataclass(frozen=True)
class Nodes:
    """Decoded samples (only when the core was created with ``emit_nodes=True``)."""

    batch: NodeBatch
    t_sample: np.ndarray


@dataclass(frozen=True)
class Banner:
    """A line of ASCII the device printed (the RESET boot banner)."""

    text: str


@dataclass(frozen=True)
class UnexpectedReply:
    """A well-formed reply that does not answer the request (e.g. conf type mismatch)."""

    request: P.Request | None
    descriptor: P.Descriptor
    body: bytes


Event = (P.DeviceInfo | P.Health | P.SampleRate | P.LidarConf | AccBoardFlag | ScanStarted
         | Revolution | Nodes | Banner | UnexpectedReply)

IDLE, AWAIT_DESCRIPTOR, SINGLE_BODY, STREAM = "idle", "await_descriptor", "single_body", "stream"


class LidarProtocol:
    """The state machine of one host ↔ RPLIDAR link."""

    def __init__(self, *, emit_nodes: bool = False, accept_unsolicited_stream: bool = False,
                 max_revolution_samples: int = 20000, max_buffer: int = 1 << 16) -> None:
        self.stats = DecoderStats()
        self.emit_nodes = emit_nodes
        self.accept_unsolicited_stream = accept_unsolicited_stream
        self.max_revolution_samples = max_revolution_samples
        self.max_buffer = max_buffer
        self.state = IDLE
        self._buf = bytearray()
        self._events: deque[Event] = deque()
        self._request: P.Request | None = None
        self._expected: tuple[int, ...] = ()
        self._descriptor: P.Descriptor | None = None
        self._decoder = None
        self._assembler: RevolutionAssembler | None = None
        self._mode_name = ""
        self._period = 0.0
        self._lag = 0
        self._banner = bytearray()
        self._collect_banner = False
        self._last_valid_t: float | None = None
        self._last_t: float | None = None
        self._mode_for_scan: P.ScanMode | None = None

    # -- host → device --------------------------------------------------------------------------
    def send(self, request: P.Request, mode: P.ScanMode | None = None) -> bytes:
        """Bytes to write for ``request``; updates what the core expects back.

        ``mode`` (for SCAN/EXPRESS_SCAN) gives the mode name and sample period used to
        label revolutions and back-date sample times.
        """
        cmd = request.cmd
        if cmd in (P.CMD_STOP, P.CMD_RESET):
            self._leave_stream()
            self._expected = ()
            self._request = None
            self._buf.clear()
            self._collect_banner = cmd == P.CMD_RESET
            self._banner.clear()
        elif cmd == P.CMD_SET_MOTOR_PWM or P.EXPECTED_ANSWER.get(cmd, None) is None:
            pass  # no reply; does not change the state
        elif self.state != STREAM:
            self._request = request
            self._expected = P.EXPECTED_ANSWER[cmd]
            self.state = AWAIT_DESCRIPTOR
            self._collect_banner = False
            if cmd in (P.CMD_SCAN, P.CMD_FORCE_SCAN, P.CMD_EXPRESS_SCAN):
                self._mode_for_scan = mode
        # while streaming the device caches requests until STOP: nothing to expect now
        return request.encode()

    def observe_sent(self, data: bytes) -> None:
        """Tell the core about raw bytes the host sent (capture replay)."""
        reqs, _ = P.parse_requests(data)
        for r in reqs:
            self.send(r)

    def start_stream(self, answer_type: int, mode: P.ScanMode | None = None) -> None:
        """Decode the following bytes as measurement packets without a descriptor (raw
        capsule dumps)."""
        self._enter_stream(P.Descriptor(P.PACKET_LEN[answer_type], 1, answer_type), mode)

    # -- device → host --------------------------------------------------------------------------
    def receive_data(self, data: bytes, t: float) -> None:
        """Feed bytes read from the device at host time ``t`` (``time.time()`` seconds)."""
        if not data:
            return
        if self.state == STREAM:
            self._stream(data, t)
            return
        self._buf += data
        self._process(t)
        if len(self._buf) > self.max_buffer:  # bounded: keep only the newest bytes
            drop = len(self._buf) - self.max_buffer
            del self._buf[:drop]
            self.stats.bytes_skipped += drop

    def next_event(self) -> Event | None:
        return self._events.popleft() if self._events else None

    def events(self) -> list[Event]:
        out = list(self._events)
        self._events.clear()
        return out

    @property
    def last_valid_sample_time(self) -> float | None:
        """Host time of the newest sample with a range (for watchdogs)."""
        return self._last_valid_t

    @property
    def streaming(self) -> bool:
        return self.state == STREAM

    @property
    def banner(self) -> str:
        return self._banner.decode("ascii", "replace")

    # -- internals ------------------------------------------------------------------------------
    def _process(self, t: float) -> None:
        buf = self._buf
        while True:
            if self.state == IDLE:
                if self.accept_unsolicited_stream:
                    self._expected = P.MEASUREMENT_TYPES
                    if not self._hunt():
                        return
                    continue
                self._junk(bytes(buf))
                buf.clear()
                return
            if self.state == AWAIT_DESCRIPTOR:
                if not self._hunt():
                    return
                continue
            if self.state == SINGLE_BODY:
                d = self._descriptor
                assert d is not None
                if len(buf) < d.length:
                    return
                body = bytes(buf[:d.length])
                del buf[:d.length]
                self.state = IDLE
                self._events.append(self._single(d, body))
                continue
            if self.state == STREAM:
                rest = bytes(buf)
                buf.clear()
                if rest:
                    self._stream(rest, t)
                return

    def _hunt(self) -> bool:
        """Look for a descriptor of an expected type; True when the state changed."""
        buf = self._buf
        while True:
            i = buf.find(b"\xa5\x5a")
            if i < 0:
                keep = 1 if buf.endswith(b"\xa5") else 0
                self._junk(bytes(buf[:len(buf) - keep]))
                del buf[:len(buf) - keep]
                return False
            if i:
                self._junk(bytes(buf[:i]))
                del buf[:i]
            if len(buf) < P.DESCRIPTOR_LEN:
                return False
            d = P.parse_descriptor(bytes(buf[:P.DESCRIPTOR_LEN]))
            if d is not None and self._descriptor_ok(d):
                del buf[:P.DESCRIPTOR_LEN]
                if d.data_type in P.MEASUREMENT_TYPES:
                    self._enter_stream(d, self._mode_for_scan)
                else:
                    self._descriptor = d
                    self.state = SINGLE_BODY
                return True
            # a false "A5 5A": slide by one byte, like the SDK codec
            self._junk(bytes(buf[:1]))
            del buf[:1]
            self.stats.resyncs += 1

    def _descriptor_ok(self, d: P.Descriptor) -> bool:
        if d.data_type not in self._expected:
            return False
        if d.data_type in P.MEASUREMENT_TYPES:
            return d.send_mode == 1 and (d.data_type == P.ANS_HQ
                                         or d.length == P.PACKET_LEN[d.data_type])
        lo, hi = _SINGLE_LEN.get(d.data_type, (0, 1024))
        return d.send_mode == 0 and lo <= d.length <= hi

    def _junk(self, data: bytes) -> None:
        if not data:
            return
        self.stats.bytes_skipped += len(data)
        if self._collect_banner and len(self._banner) < _MAX_BANNER:
            self._banner += data[:_MAX_BANNER - len(self._banner)]
            text = self._banner.decode("ascii", "replace")
            while "\n" in text:
                line, text = text.split("\n", 1)
                line = line.strip("\r\n\x00 ")
                if line:
                    self._events.append(Banner(line))
                self._banner = bytearray(text.encode("ascii", "replace"))

    def _single(self, d: P.Descriptor, body: bytes) -> Event:
        req = self._request
        self._request = None
        self._expected = ()
        t = d.data_type
        if t == P.ANS_DEVINFO:
            return P.parse_device_info(body)
        if t == P.ANS_HEALTH:
            return P.parse_health(body)
        if t == P.ANS_SAMPLERATE:
            return P.parse_samplerate(body)
        if t == P.ANS_ACC_BOARD_FLAG:
            return AccBoardFlag(int.from_bytes(body[:4], "little"))
        if t == P.ANS_GET_LIDAR_CONF:
            conf = P.parse_lidar_conf(body)
            if req is not None and req.conf_type is not None and conf.conf_type != req.conf_type:
                return UnexpectedReply(req, d, body)
            return conf
        return UnexpectedReply(req, d, body)

    def _enter_stream(self, d: P.Descriptor, mode: P.ScanMode | None) -> None:
        self.state = STREAM
        self._descriptor = d
        self._expected = ()
        self._request = None
        self._decoder = make_decoder(d.data_type, self.stats)
        name = mode.name if mode is not None else DEFAULT_MODE_NAMES[d.data_type]
        us = mode.us_per_sample if mode is not None and mode.us_per_sample > 0 \
            else DEFAULT_US_PER_SAMPLE[d.data_type]
        self._mode_name = name
        self._period = us * 1e-6
        self._lag = self._decoder.lag_samples
        self._last_t = None
        wrap = 340.0 if d.data_type == P.ANS_MEASUREMENT else 180.0
        self._assembler = RevolutionAssembler(name, self.stats, self.max_revolution_samples,
                                              wrap_deg=wrap)
        self._events.append(ScanStarted(d, name))

    def _leave_stream(self) -> None:
        if self._assembler is not None:
            self._assembler.reset()
        self._decoder = None
        self._assembler = None
        self.state = IDLE

    def _stream(self, data: bytes, t: float) -> None:
        assert self._decoder is not None and self._assembler is not None
        batch = self._decoder.feed(data)
        n = len(batch)
        if not n:
            return
        # back-date from the arrival time at the nominal period, but never before the
        # previous batch's last sample, so times are monotonic across jittery reads
        t_end = t - self._lag * self._period
        last = self._last_t if self._last_t is not None else -np.inf
        start = min(max(t_end - (n - 1) * self._period, last), t_end)
        step = (t_end - start) / (n - 1) if n > 1 else 0.0
        t_sample = start + np.arange(n) * step
        self._last_t = t_end
        valid = np.flatnonzero(batch.dist_q2)
        if valid.shape[0]:
            self._last_valid_t = float(t_sample[valid[-1]])
        if self.emit_nodes:
            self._events.append(Nodes(batch, t_sample))
        for s in self._assembler.push(batch, t_sample):
            self._events.append(Revolution(s))
