"""Streaming, vectorised decoders for every RPLIDAR measurement format.

Each decoder eats arbitrary byte chunks (``feed``) and returns a :class:`NodeBatch` of the
samples it could decode, in the Slamtec SDK's HQ-node form (``angle_z_q14``,
``dist_mm_q2``, ``quality``, start flag), so that every format ends in the same integers
the SDK would produce — the real captures in the tests check that bit for bit.

Why numpy and a "validity mask": a packet may start at any byte offset. For each offset we
compute, in one vectorised pass, whether a packet starting there would pass the format's
check (standard node: S ≠ !S, check bit set, angle < 360°; capsules: sync nibbles 0xA/0x5
and the XOR checksum, via a prefix-XOR array; HQ: 0xA5 + CRC32). Walking the stream is then
a loop over *resync events*, not bytes: an aligned stream is decoded in one slice, and after
a lost or extra byte the decoder slides to the next offset that passes, exactly as the SDK
slides by one byte — but without a Python loop per byte.

Capsule formats need the *next* capsule's start angle to place the samples of the current
one (SDK ``_capsuleToNormal``); a capsule is therefore emitted only when it is followed,
with no bytes in between, by another valid capsule. A checksum failure, a resync or a
capsule with its S (restart) bit drops the cached one, as the SDK does.

The decoders never raise, whatever the input: garbage only moves the counters in
:class:`DecoderStats`. Memory is bounded: at most one packet of tail and one cached packet
are kept between calls.
"""

from __future__ import annotations

import zlib
from dataclasses import asdict, dataclass

import numpy as np

from .protocol import (
    ANS_CAPSULED,
    ANS_DENSE_CAPSULED,
    ANS_HQ,
    ANS_MEASUREMENT,
    ANS_ULTRA_CAPSULED,
    PACKET_LEN,
)

_EMPTY_U8 = np.zeros(0, dtype=np.uint8)
_FULL_CIRCLE_Q16 = 360 << 16
_FULL_CIRCLE_Q6 = 360 << 6
#: Max samples one decode call considers aligned at a time (bounds work per resync step).
_CHAIN_WINDOW = 4096


@dataclass
class DecoderStats:
    """Counters of a stream's health; shared by the decoder, the assembler and transports.

    ``bytes_skipped``: bytes thrown away while hunting for a packet boundary (garbage,
    partial packets, junk before a descriptor). ``checksum_failures``: packets whose sync
    bits matched where a packet was expected but whose checksum/CRC did not.
    ``resyncs``: times the decoder lost alignment and slid to a new boundary.
    ``samples``: samples decoded (valid or not); ``valid_samples``: those with a range.
    ``revolutions``: complete 360° scans assembled.
    """

    bytes_in: int = 0
    bytes_skipped: int = 0
    checksum_failures: int = 0
    resyncs: int = 0
    packets: int = 0
    samples: int = 0
    valid_samples: int = 0
    revolutions: int = 0
    dropped_revolutions: int = 0
    watchdog_restarts: int = 0
    reconnects: int = 0

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class NodeBatch:
    """Decoded samples in SDK HQ-node form (all arrays the same length).

    ``angle_q14``: angle = value × 90 / 16384 degrees, clockwise, [0, 360).
    ``dist_q2``: distance = value / 4 mm; 0 = no return. ``quality``: 0..255 (SDK scale:
    standard nodes keep ``byte0 & 0xFC``, capsules report 188 when a range exists).
    ``start``: True on the first sample of a new 360° revolution.
    """

    angle_q14: np.ndarray
    dist_q2: np.ndarray
    quality: np.ndarray
    start: np.ndarray

    def __len__(self) -> int:
        return int(self.angle_q14.shape[0])

    @property
    def angle_deg(self) -> np.ndarray:
        return self.angle_q14 * (90.0 / 16384.0)

    @property
    def distance_mm(self) -> np.ndarray:
        return self.dist_q2 * 0.25

    @staticmethod
    def empty() -> NodeBatch:
        z = np.zeros(0, dtype=np.int64)
        return NodeBatch(z, z, z, np.zeros(0, dtype=bool))

    @staticmethod
    def concat(batches: list[NodeBatch]) -> NodeBatch:
        if not batches:
            return NodeBatch.empty()
        if len(batches) == 1:
            return batches[0]
        return NodeBatch(np.concatenate([b.angle_q14 for b in batches]),
                         np.concatenate([b.dist_q2 for b in batches]),
                         np.concatenate([b.quality for b in batches]),
                         np.concatenate([b.start for b in batches]))


# --- the generic walk -------------------------------------------------------------------------
def _walk(valid: np.ndarray, plen: int) -> tuple[np.ndarray, int, list[int]]:
    """Greedy left-to-right packet boundary search over a validity mask.

    Returns (packet start offsets, end position, offsets where a resync began). Work is
    proportional to the number of resyncs plus packets/64, never bytes × packets.
    """
    m = valid.shape[0]
    trues = np.flatnonzero(valid)
    if trues.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), m, ([0] if m else [])
    starts: list[np.ndarray] = []
    resync_at: list[int] = []
    pos = 0
    window = 64
    while pos < m:
        if valid[pos]:
            chain = valid[pos:min(m, pos + plen * window):plen]
            bad = np.flatnonzero(~chain)
            k = int(bad[0]) if bad.shape[0] else int(chain.shape[0])
            starts.append(np.arange(pos, pos + k * plen, plen, dtype=np.int64))
            pos += k * plen
            window = min(window * 4, _CHAIN_WINDOW) if not bad.shape[0] else 64
        else:
            j = int(np.searchsorted(trues, pos))
            resync_at.append(pos)
            pos = int(trues[j]) if j < trues.shape[0] else m
    out = np.concatenate(starts) if starts else np.zeros(0, dtype=np.int64)
    return out, pos, resync_at


class _StreamDecoder:
    """Shared buffering + walking; subclasses supply ``_valid``/``_decode``."""

    answer_type: int = 0
    #: Samples of a packet that are decoded only when the next packet arrives.
    lag_samples: int = 0

    @property
    def packet_len(self) -> int:
        return PACKET_LEN[self.answer_type]

    def __init__(self, stats: DecoderStats | None = None) -> None:
        self.stats = stats if stats is not None else DecoderStats()
        self._tail = _EMPTY_U8
        self._cached: np.ndarray | None = None  # previous valid packet (capsules)

    def reset(self) -> None:
        """Forget partial data (after STOP / restart)."""
        self._tail = _EMPTY_U8
        self._cached = None

    def feed(self, data: bytes | bytearray | memoryview) -> NodeBatch:
        """Decode as much as possible of ``data`` (plus leftovers); never raises."""
        new = np.frombuffer(data, dtype=np.uint8) if len(data) else _EMPTY_U8
        self.stats.bytes_in += new.shape[0]
        buf = np.concatenate((self._tail, new)) if self._tail.shape[0] else new
        n = buf.shape[0]
        plen = self.packet_len
        if n < plen:
            self._tail = buf.copy()
            return NodeBatch.empty()
        valid = self._valid(buf, n - plen + 1)
        starts, end, resync_at = _walk(valid, plen)
        st = self.stats
        if resync_at:
            st.resyncs += len(resync_at)
            st.checksum_failures += self._count_checksum_failures(buf, resync_at)
            st.bytes_skipped += self._skipped(starts, end, resync_at, plen)
        self._tail = buf[end:].copy()
        if starts.shape[0] == 0:
            self._cached = None
            return NodeBatch.empty()
        st.packets += int(starts.shape[0])
        packets = buf[starts[:, None] + np.arange(plen)]
        batch = self._decode(packets, starts, end)
        st.samples += len(batch)
        st.valid_samples += int(np.count_nonzero(batch.dist_q2))
        return batch

    @staticmethod
    def _skipped(starts: np.ndarray, end: int, resync_at: list[int], plen: int) -> int:
        # every skip runs from a resync position to the next packet start (or the end)
        total = 0
        for r in resync_at:
            j = int(np.searchsorted(starts, r))
            nxt = int(starts[j]) if j < starts.shape[0] else end
            total += nxt - r
        return total

    def _count_checksum_failures(self, buf: np.ndarray, resync_at: list[int]) -> int:
        return 0

    def _valid(self, buf: np.ndarray, m: int) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _decode(self, packets: np.ndarray, starts: np.ndarray, end: int) -> NodeBatch:
        raise NotImplementedError  # pragma: no cover


# --- 0x81 standard node --------------------------------------------------------------------
class StandardDecoder(_StreamDecoder):
    """5-byte nodes. Resync like the SDK (S ≠ !S in byte 0, check bit in byte 1), plus the
    ArduPilot-style sanity check angle < 360° so garbage aligns less often."""

    answer_type = ANS_MEASUREMENT

    def _valid(self, buf: np.ndarray, m: int) -> np.ndarray:
        b0 = buf[:m]
        b1 = buf[1:m + 1]
        b2 = buf[2:m + 2]
        ok = ((b0 ^ (b0 >> 1)) & b1 & 1).astype(bool)
        angle_q6 = (b1.astype(np.int32) | (b2.astype(np.int32) << 8)) >> 1
        return ok & (angle_q6 < _FULL_CIRCLE_Q6)

    def _decode(self, packets: np.ndarray, starts: np.ndarray, end: int) -> NodeBatch:
        p = packets.astype(np.int64)
        angle_q6 = (p[:, 1] | (p[:, 2] << 8)) >> 1
        return NodeBatch(angle_q14=(angle_q6 << 8) // 90,
                         dist_q2=p[:, 3] | (p[:, 4] << 8),
                         quality=p[:, 0] & 0xFC,
                         start=(p[:, 0] & 1).astype(bool))


# --- capsule family (0x82, 0x84, 0x85) ---------------------------------------------------------
class _CapsuleDecoder(_StreamDecoder):
    samples_per_packet = 32

    @property
    def lag_samples(self) -> int:  # type: ignore[override]
        """A capsule's samples need the next capsule's start angle."""
        return self.samples_per_packet

    def _valid(self, buf: np.ndarray, m: int) -> np.ndarray:
        plen = self.packet_len
        sync = ((buf[:m] >> 4) == 0xA) & ((buf[1:m + 1] >> 4) == 0x5)
        px = np.empty(buf.shape[0] + 1, dtype=np.uint8)
        px[0] = 0
        np.bitwise_xor.accumulate(buf, out=px[1:])
        xor = px[plen:plen + m] ^ px[2:2 + m]
        cs = (buf[:m] & 0xF) | ((buf[1:m + 1] & 0xF) << 4)
        return sync & (xor == cs)

    def _count_checksum_failures(self, buf: np.ndarray, resync_at: list[int]) -> int:
        n = 0
        for r in resync_at:
            if r + 1 < buf.shape[0] and buf[r] >> 4 == 0xA and buf[r + 1] >> 4 == 0x5:
                n += 1
        return n

    def _decode(self, packets: np.ndarray, starts: np.ndarray, end: int) -> NodeBatch:
        plen = self.packet_len
        k = packets.shape[0]
        # pair each packet with the one before it when they are adjacent in the stream
        adjacent = np.empty(k, dtype=bool)
        adjacent[1:] = starts[1:] == starts[:-1] + plen
        adjacent[0] = self._cached is not None and starts[0] == 0
        restart = (packets[:, 3] & 0x80).astype(bool)
        use = adjacent & ~restart
        prev_all = np.empty((k, plen), dtype=np.uint8)
        prev_all[1:] = packets[:-1]
        if self._cached is not None:
            prev_all[0] = self._cached
        # cache the last packet for the next call only if nothing followed it
        self._cached = packets[-1].copy() if starts[-1] + plen == end else None
        idx = np.flatnonzero(use)
        if idx.shape[0] == 0:
            return NodeBatch.empty()
        return self._decode_pairs(prev_all[idx], packets[idx])

    @staticmethod
    def _start_q8(p: np.ndarray) -> np.ndarray:
        return ((p[:, 2].astype(np.int64) | (p[:, 3].astype(np.int64) << 8)) & 0x7FFF) << 2

    def _angle_base(self, prev: np.ndarray, cur: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        prev_q8 = self._start_q8(prev)
        cur_q8 = self._start_q8(cur)
        diff = cur_q8 - prev_q8
        diff += np.where(prev_q8 > cur_q8, 360 << 8, 0)
        return prev_q8, diff

    @staticmethod
    def _finish(raw_q16: np.ndarray, inc: np.ndarray, angle_q6: np.ndarray,
                dist_q2: np.ndarray) -> NodeBatch:
        angle_q6 = np.where(angle_q6 < 0, angle_q6 + _FULL_CIRCLE_Q6, angle_q6)
        angle_q6 = np.where(angle_q6 >= _FULL_CIRCLE_Q6, angle_q6 - _FULL_CIRCLE_Q6, angle_q6)
        # SDK: a sample starts a new revolution when the *next* raw angle crosses 360°
        sync = ((raw_q16 + inc) % _FULL_CIRCLE_Q16) < inc
        dist_q2 = np.maximum(dist_q2, 0)
        quality = np.where(dist_q2 > 0, 0x2F << 2, 0)
        return NodeBatch(angle_q14=((angle_q6 << 8) // 90).ravel(), dist_q2=dist_q2.ravel(),
                         quality=quality.ravel(), start=sync.ravel())


class ExpressDecoder(_CapsuleDecoder):
    """0x82 legacy express capsule: 16 cabins × 2 samples, unsigned q3 dθ, k = 0..31."""

    answer_type = ANS_CAPSULED
    samples_per_packet = 32

    def _decode_pairs(self, prev: np.ndarray, cur: np.ndarray) -> NodeBatch:
        prev_q8, diff = self._angle_base(prev, cur)
        inc = (diff << 3)[:, None]  # q16 per sample (diff_q8 * 256 / 32)
        cab = prev[:, 4:84].reshape(-1, 16, 5).astype(np.int64)
        d1 = cab[:, :, 0] | (cab[:, :, 1] << 8)
        d2 = cab[:, :, 2] | (cab[:, :, 3] << 8)
        off = cab[:, :, 4]
        dist_q2 = np.stack((d1 & 0xFFFC, d2 & 0xFFFC), axis=-1).reshape(-1, 32)
        o1 = (off & 0xF) | ((d1 & 3) << 4)
        o2 = (off >> 4) | ((d2 & 3) << 4)
        dtheta_q3 = np.stack((o1, o2), axis=-1).reshape(-1, 32)
        raw = (prev_q8 << 8)[:, None] + inc * np.arange(32)
        angle_q6 = (raw - (dtheta_q3 << 13)) >> 10
        return self._finish(raw, inc, angle_q6, dist_q2)


_VBS_BASE = np.array([0, 512, 1280, 1792, 3328], dtype=np.int64)
_VBS_LEVEL = np.array([0, 1, 2, 3, 4], dtype=np.int64)
_VBS_TARGET = np.array([0, 512, 2048, 4096, 16384], dtype=np.int64)


def vbs_decode(major: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Variable-bit-scale decode of 12-bit majors → (mm, scale level)."""
    i = np.searchsorted(_VBS_BASE, major, side="right") - 1
    level = _VBS_LEVEL[i]
    return _VBS_TARGET[i] + ((major - _VBS_BASE[i]) << level), level


def _sign10(v: np.ndarray) -> np.ndarray:
    return v - ((v & 0x200) << 1)


_OFFSET_MEAN_Q16 = int(7.5 * 3.1415926535 * (1 << 16) / 180.0)
_OFFSET_8DEG_Q16 = int(8 * 3.1415926535 * (1 << 16) / 180)


def ultra_angle_offset_q16(dist_q2: np.ndarray) -> np.ndarray:
    """The SDK's optical-model angle offset (q16 radians) as a function of distance."""
    d = np.maximum(dist_q2, 1)
    k2 = 98361 // d
    near = np.full(dist_q2.shape, _OFFSET_MEAN_Q16, dtype=np.int64)
    far = _OFFSET_8DEG_Q16 - (k2 << 6) - (k2 * k2 * k2) // 98304
    return np.where(dist_q2 >= 50 * 4, far, near)


class UltraDecoder(_CapsuleDecoder):
    """0x84 ultra capsule (A2 Boost/Sensitivity): 32 cabins × 3 samples, VBS ranges."""

    answer_type = ANS_ULTRA_CAPSULED
    samples_per_packet = 96

    def _decode_pairs(self, prev: np.ndarray, cur: np.ndarray) -> NodeBatch:
        prev_q8, diff = self._angle_base(prev, cur)
        inc = ((diff << 3) // 3)[:, None]
        words = np.ascontiguousarray(prev[:, 4:132]).view("<u4").astype(np.int64)
        next0 = np.ascontiguousarray(cur[:, 4:8]).view("<u4").astype(np.int64)
        major = words & 0xFFF
        major_next = np.concatenate((major[:, 1:], next0 & 0xFFF), axis=1)
        p1 = _sign10((words >> 12) & 0x3FF)
        p2 = _sign10((words >> 22) & 0x3FF)
        m1, l1 = vbs_decode(major)
        m2, l2 = vbs_decode(major_next)
        swap = (m1 == 0) & (m2 != 0)
        base1 = np.where(swap, m2, m1)
        l1 = np.where(swap, l2, l1)
        d0 = m1 << 2
        d1 = np.where((p1 == -512) | (p1 == 511), 0, ((p1 << l1) + base1) << 2)
        d2 = np.where((p2 == -512) | (p2 == 511), 0, ((p2 << l2) + m2) << 2)
        dist_q2 = np.stack((d0, d1, d2), axis=-1).reshape(-1, 96)
        raw = (prev_q8 << 8)[:, None] + inc * np.arange(96)
        off = ultra_angle_offset_q16(dist_q2)
        # C: int(offset * 180 / 3.14159265) truncates toward zero
        off_q16deg = np.trunc(off * 180 / 3.14159265).astype(np.int64)
        angle_q6 = (raw - off_q16deg) >> 10
        return self._finish(raw, inc, angle_q6, dist_q2)


class DenseDecoder(_CapsuleDecoder):
    """0x85 dense capsule (dTOF models): 40 u16 LE distances in mm, no angular offset.

    Like the SDK, a pair whose start angles differ implausibly (here > 45°, our bound: the
    SDK's exact limit depends on the model) is dropped rather than interpolated.
    """

    answer_type = ANS_DENSE_CAPSULED
    samples_per_packet = 40
    max_diff_q8 = 45 << 8

    def _decode_pairs(self, prev: np.ndarray, cur: np.ndarray) -> NodeBatch:
        prev_q8, diff = self._angle_base(prev, cur)
        ok = diff <= self.max_diff_q8
        if not ok.all():
            prev, prev_q8, diff = prev[ok], prev_q8[ok], diff[ok]
            if prev.shape[0] == 0:
                return NodeBatch.empty()
        inc = ((diff << 8) // 40)[:, None]
        dist = np.ascontiguousarray(prev[:, 4:84]).view("<u2").astype(np.int64)
        raw = (prev_q8 << 8)[:, None] + inc * np.arange(40)
        return self._finish(raw, inc, raw >> 10, dist << 2)


# --- 0x83 HQ capsule ----------------------------------------------------------------------------
_HQ_NODE = np.dtype([("angle_z_q14", "<u2"), ("dist_mm_q2", "<u4"), ("quality", "u1"),
                     ("flag", "u1")])


def hq_crc(body: bytes) -> int:
    """SDK CRC32 of an HQ capsule body: standard CRC-32 over the body plus zero padding to
    the next multiple of 4 (4 zero bytes when already aligned)."""
    return zlib.crc32(bytes(body) + bytes(4 - (len(body) % 4)))


class HQDecoder(_StreamDecoder):
    """0x83 HQ capsule: 0xA5, u64 timestamp, 96 HQ nodes, CRC32 (781 bytes)."""

    answer_type = ANS_HQ

    def _valid(self, buf: np.ndarray, m: int) -> np.ndarray:
        valid = np.zeros(m, dtype=bool)
        plen = self.packet_len
        raw = buf.tobytes()
        for c in np.flatnonzero(buf[:m] == 0xA5).tolist():
            crc = int.from_bytes(raw[c + plen - 4:c + plen], "little")
            valid[c] = hq_crc(raw[c:c + plen - 4]) == crc
        return valid

    def _count_checksum_failures(self, buf: np.ndarray, resync_at: list[int]) -> int:
        return sum(1 for r in resync_at if buf[r] == 0xA5)

    def _decode(self, packets: np.ndarray, starts: np.ndarray, end: int) -> NodeBatch:
        nodes = np.ascontiguousarray(packets[:, 9:9 + 96 * 8]).view(_HQ_NODE).ravel()
        angle = nodes["angle_z_q14"].astype(np.int64)
        dist = nodes["dist_mm_q2"].astype(np.int64)
        # a u16 q14 angle is always < 360°, so no range check is needed here
        return NodeBatch(angle_q14=angle, dist_q2=dist,
                         quality=nodes["quality"].astype(np.int64),
                         start=(nodes["flag"] & 1).astype(bool))


DECODERS: dict[int, type[_StreamDecoder]] = {
    ANS_MEASUREMENT: StandardDecoder,
    ANS_CAPSULED: ExpressDecoder,
    ANS_ULTRA_CAPSULED: UltraDecoder,
    ANS_DENSE_CAPSULED: DenseDecoder,
    ANS_HQ: HQDecoder,
}


def make_decoder(answer_type: int, stats: DecoderStats | None = None) -> _StreamDecoder:
    """The streaming decoder for a descriptor's answer type."""
    return DECODERS[answer_type](stats)


__all__ = ["DECODERS", "DecoderStats", "DenseDecoder", "ExpressDecoder", "HQDecoder",
           "NodeBatch", "StandardDecoder", "UltraDecoder", "hq_crc", "make_decoder",
           "ultra_angle_offset_q16", "vbs_decode"]
