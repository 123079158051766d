"""Encoders: samples → device bytes for every measurement format (the decoders' inverse).

Used by the emulator and by tests. Distances are millimetres (int, 0 = no return) and
start angles are q6 (degrees × 64). The encoders quantise exactly as a device would (the
ultra capsule's variable-bit-scale majors and 10-bit predictions), so a decoded value can
differ from the requested one by the format's resolution — never by more.
"""

from __future__ import annotations

import struct

import numpy as np

from .decode import _VBS_BASE, _VBS_LEVEL, _VBS_TARGET, hq_crc, vbs_decode


def _capsule_header(start_q6: int, new_scan: bool, body: bytes) -> bytes:
    """Sync nibbles + XOR checksum over (angle word + body)."""
    word = (int(start_q6) & 0x7FFF) | (0x8000 if new_scan else 0)
    rest = struct.pack("<H", word) + body
    cs = int(np.bitwise_xor.reduce(np.frombuffer(rest, dtype=np.uint8)))
    return bytes((0xA0 | (cs & 0xF), 0x50 | (cs >> 4))) + rest


def encode_standard(angle_deg: np.ndarray, dist_mm: np.ndarray, quality: np.ndarray,
                    start: np.ndarray) -> bytes:
    """0x81 nodes. ``quality`` 0..63 (the node's 6-bit field)."""
    n = len(angle_deg)
    out = np.zeros((n, 5), dtype=np.uint8)
    s = np.asarray(start, dtype=bool).astype(np.uint8)
    q = np.clip(np.asarray(quality, dtype=np.int64), 0, 63).astype(np.uint8)
    out[:, 0] = (q << 2) | s | ((1 - s) << 1)
    a = (np.round(np.mod(angle_deg, 360.0) * 64).astype(np.int64) % (360 * 64))
    w = (a << 1) | 1
    out[:, 1] = w & 0xFF
    out[:, 2] = w >> 8
    d = np.clip(np.round(np.asarray(dist_mm, dtype=np.float64) * 4), 0, 0xFFFF).astype(np.int64)
    out[:, 3] = d & 0xFF
    out[:, 4] = d >> 8
    return out.tobytes()


def encode_express(start_q6: int, dist_mm: np.ndarray, dtheta_q3: np.ndarray,
                   new_scan: bool = False) -> bytes:
    """One 0x82 capsule: 32 distances (mm, ≤ 16383) and 32 unsigned q3 angle offsets."""
    d = np.clip(np.asarray(dist_mm, dtype=np.int64), 0, 0x3FFF)
    o = np.clip(np.asarray(dtheta_q3, dtype=np.int64), 0, 63)
    d1, d2 = d[0::2], d[1::2]
    o1, o2 = o[0::2], o[1::2]
    cab = np.zeros((16, 5), dtype=np.uint8)
    w1 = (d1 << 2) | (o1 >> 4)
    w2 = (d2 << 2) | (o2 >> 4)
    cab[:, 0], cab[:, 1] = w1 & 0xFF, w1 >> 8
    cab[:, 2], cab[:, 3] = w2 & 0xFF, w2 >> 8
    cab[:, 4] = (o1 & 0xF) | ((o2 & 0xF) << 4)
    return _capsule_header(start_q6, new_scan, cab.tobytes())


def vbs_encode(mm: np.ndarray) -> np.ndarray:
    """Inverse of :func:`~rplidar_driver.decode.vbs_decode` (rounding down), 12-bit majors."""
    v = np.clip(np.asarray(mm, dtype=np.int64), 0, 16384 + (767 << 4))
    i = np.searchsorted(_VBS_TARGET, v, side="right") - 1
    return np.minimum(_VBS_BASE[i] + ((v - _VBS_TARGET[i]) >> _VBS_LEVEL[i]), 0xFFF)


def encode_ultra(start_q6: int, dist_mm: np.ndarray, next_first_mm: int,
                 new_scan: bool = False) -> bytes:
    """One 0x84 capsule: 96 distances (mm). ``next_first_mm`` is the first distance of the
    following capsule, which the format uses as the base of this capsule's last sample."""
    d = np.clip(np.asarray(dist_mm, dtype=np.int64), 0, 28000).reshape(32, 3)
    major = vbs_encode(d[:, 0])
    major_next = np.concatenate((major[1:], vbs_encode(np.array([next_first_mm]))))
    m1, l1 = vbs_decode(major)
    m2, l2 = vbs_decode(major_next)
    swap = (m1 == 0) & (m2 != 0)
    base1 = np.where(swap, m2, m1)
    l1 = np.where(swap, l2, l1)

    def predict(target: np.ndarray, base: np.ndarray, level: np.ndarray) -> np.ndarray:
        p = np.floor_divide(target - base + ((1 << level) >> 1), 1 << level)
        bad = (target == 0) | (p < -511) | (p > 510)
        return np.where(bad, 0x1FF, p & 0x3FF)

    p1 = predict(d[:, 1], base1, l1)
    p2 = predict(d[:, 2], m2, l2)
    words = (major | (p1 << 12) | (p2 << 22)).astype("<u4")
    return _capsule_header(start_q6, new_scan, words.tobytes())


def encode_dense(start_q6: int, dist_mm: np.ndarray, new_scan: bool = False) -> bytes:
    """One 0x85 capsule: 40 u16 little-endian distances (mm)."""
    d = np.clip(np.asarray(dist_mm, dtype=np.int64), 0, 0xFFFF).astype("<u2")
    return _capsule_header(start_q6, new_scan, d.tobytes())


def encode_hq(angle_q14: np.ndarray, dist_q2: np.ndarray, quality: np.ndarray,
              start: np.ndarray, timestamp: int = 0) -> bytes:
    """One 0x83 HQ capsule of 96 HQ nodes with its CRC32."""
    nodes = np.zeros(96, dtype=[("a", "<u2"), ("d", "<u4"), ("q", "u1"), ("f", "u1")])
    nodes["a"] = np.asarray(angle_q14) & 0xFFFF
    nodes["d"] = np.asarray(dist_q2) & 0xFFFFFFFF
    nodes["q"] = np.asarray(quality) & 0xFF
    s = np.asarray(start, dtype=bool).astype(np.uint8)
    nodes["f"] = s | ((1 - s) << 1)
    body = b"\xa5" + struct.pack("<Q", timestamp & 0xFFFFFFFFFFFFFFFF) + nodes.tobytes()
    return body + struct.pack("<I", hq_crc(body))


def deg_to_q14(angle_deg: np.ndarray) -> np.ndarray:
    return (np.round(np.mod(angle_deg, 360.0) * 16384 / 90).astype(np.int64)) % 65536
