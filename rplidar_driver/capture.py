"""Capture files: raw serial bytes with host timestamps, and replay through the real decoder.

File format ``RPLCAP`` version 1 (all integers little-endian):

=========  ==========================================================================
offset     content
=========  ==========================================================================
0          magic, 8 bytes: ``b"RPLCAP\\x00\\x01"`` (the last byte is the version, 1)
8          u32 ``H``: length of the JSON header in bytes
12         ``H`` bytes of UTF-8 JSON: an object with at least ``"format": "rplcap"``
           and ``"version": 1``; writers add what they know (``created`` ISO time,
           ``port``, ``baud``, ``device`` = GET_INFO dict, ``mode`` = ScanMode dict,
           free-form ``note``). Readers must ignore unknown keys.
12 + H     records until end of file, each:
           ``f64 t`` — host time (``time.time()`` seconds) when the bytes were read or
           written; ``u8 direction`` — 0 = device → host (rx), 1 = host → device (tx),
           2 = metadata; ``u32 n``; then ``n`` bytes: for rx/tx the raw bytes exactly as
           they crossed the wire (rx chunks as the driver fed them to its decoder), for
           metadata a UTF-8 JSON object — the driver writes ``{"mode": {...}}`` (a
           ScanMode dict) just before each scan request, so replay labels revolutions and
           back-dates sample times with the mode's real sample period.
=========  ==========================================================================

Because the records hold the raw bytes in both directions, replay re-runs the exact
session: host requests go through :meth:`LidarProtocol.observe_sent` (so the core knows a
descriptor is expected) and device bytes through :meth:`LidarProtocol.receive_data` with
their recorded time, so a replayed ``Scan`` equals the live one, sample times included. A
capture with only rx records (a raw device dump) replays too: the core then accepts the
first measurement descriptor it finds, or ``answer_type=`` forces a decoder for dumps
without any descriptor. A truncated last record (a recording cut by power loss) is
ignored; any other damage raises :class:`CaptureFormatError` naming the offset.
"""

from __future__ import annotations

import json
import os
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from .core import LidarProtocol, Revolution
from .errors import CaptureFormatError
from .protocol import PACKET_LEN
from .scan import Scan

MAGIC = b"RPLCAP\x00\x01"
VERSION = 1
RX, TX, META = 0, 1, 2
_REC = struct.Struct("<dBI")


@dataclass(frozen=True)
class Record:
    t: float
    direction: int  #: RX (0) device → host, TX (1) host → device
    data: bytes


@dataclass
class Capture:
    header: dict
    records: list[Record]

    @property
    def rx_bytes(self) -> int:
        return sum(len(r.data) for r in self.records if r.direction == RX)


class CaptureWriter:
    """Append-only writer; thread-safe, flushes each record so a crash loses little."""

    def __init__(self, path: str | os.PathLike, header: dict | None = None) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        h = {"format": "rplcap", "version": VERSION,
             "created": datetime.now(timezone.utc).isoformat()}
        h.update(header or {})
        raw = json.dumps(h, default=str).encode()
        self._f = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._f.write(MAGIC + struct.pack("<I", len(raw)) + raw)
        self._f.flush()

    def write(self, direction: int, data: bytes, t: float | None = None) -> None:
        if not data or self._f.closed:
            return
        with self._lock:
            self._f.write(_REC.pack(time.time() if t is None else t, direction, len(data)))
            self._f.write(data)
            self._f.flush()

    def write_rx(self, data: bytes, t: float | None = None) -> None:
        self.write(RX, data, t)

    def write_tx(self, data: bytes, t: float | None = None) -> None:
        self.write(TX, data, t)

    def write_meta(self, obj: dict, t: float | None = None) -> None:
        self.write(META, json.dumps(obj, default=str).encode(), t)

    def close(self) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.close()

    def __enter__(self) -> CaptureWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_capture(path: str | os.PathLike) -> Capture:
    """Read a whole capture file (see the module docstring for the format)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise CaptureFormatError(f"{p}: cannot read ({e.strerror})") from None
    if len(raw) < 12 or raw[:6] != MAGIC[:6]:
        raise CaptureFormatError(f"{p}: not an RPLCAP capture (bad magic at offset 0)")
    if raw[7] != VERSION:
        raise CaptureFormatError(f"{p}: unsupported capture version {raw[7]} (this reader "
                                 f"knows version {VERSION})")
    (hlen,) = struct.unpack_from("<I", raw, 8)
    if 12 + hlen > len(raw):
        raise CaptureFormatError(f"{p}: header length {hlen} runs past the end of the file")
    try:
        header = json.loads(raw[12:12 + hlen].decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CaptureFormatError(f"{p}: header at offset 12 is not JSON ({e})") from None
    if not isinstance(header, dict):
        raise CaptureFormatError(f"{p}: header at offset 12 is not a JSON object")
    records: list[Record] = []
    off = 12 + hlen
    while off < len(raw):
        if off + _REC.size > len(raw):
            break  # truncated final record header: ignored
        t, direction, n = _REC.unpack_from(raw, off)
        if direction not in (RX, TX, META):
            raise CaptureFormatError(f"{p}: record at offset {off} has direction {direction}"
                                     " (expected 0, 1 or 2)")
        if off + _REC.size + n > len(raw):
            break  # truncated final record payload: ignored
        records.append(Record(t, direction, raw[off + _REC.size:off + _REC.size + n]))
        off += _REC.size + n
    return Capture(header, records)


def replay_scans(path: str | os.PathLike, realtime: bool = False, *,
                 answer_type: int | None = None, mode_name: str | None = None,
                 stats_out: dict | None = None) -> Iterator[Scan]:
    """Yield the revolutions of a capture, decoded by the real protocol core.

    ``realtime=True`` sleeps between records to reproduce the recorded timing; otherwise
    it runs as fast as possible. ``answer_type`` (e.g. 0x82) decodes a dump that holds
    no descriptor. ``stats_out``, if given, is updated with the decoder counters at the end.
    """
    cap = read_capture(path)
    yield from replay_records(cap, realtime=realtime, answer_type=answer_type,
                              mode_name=mode_name, stats_out=stats_out)


def replay_records(cap: Capture, realtime: bool = False, *, answer_type: int | None = None,
                   mode_name: str | None = None, stats_out: dict | None = None) -> Iterator[Scan]:
    from .protocol import ScanMode

    proto = LidarProtocol(accept_unsolicited_stream=not any(r.direction == TX
                                                             for r in cap.records))
    mode: ScanMode | None
    def to_mode(hm: object) -> ScanMode | None:
        if not isinstance(hm, dict) or "answer_type" not in hm:
            return None
        try:
            return ScanMode(int(hm.get("id", 0)), str(mode_name or hm.get("name", "")),
                            float(hm.get("us_per_sample", 0)), float(hm.get("max_distance_m", 0)),
                            int(str(hm["answer_type"]), 0))
        except (TypeError, ValueError):
            return None

    mode = to_mode(cap.header.get("mode"))
    if answer_type is not None:
        if answer_type not in PACKET_LEN:
            raise CaptureFormatError(f"unknown answer type 0x{answer_type:02X}")
        proto.start_stream(answer_type, mode)
    t0_rec = cap.records[0].t if cap.records else 0.0
    t0_wall = time.monotonic()
    try:
        for rec in cap.records:
            if realtime:
                delay = (rec.t - t0_rec) - (time.monotonic() - t0_wall)
                if delay > 0:
                    time.sleep(delay)
            if rec.direction == META:
                try:
                    meta = json.loads(rec.data.decode())
                except (UnicodeDecodeError, json.JSONDecodeError):
                    continue
                if isinstance(meta, dict):
                    mode = to_mode(meta.get("mode")) or mode
                continue
            if rec.direction == TX:
                for r in _requests(rec.data):
                    is_scan = r.cmd in (0x20, 0x21, 0x82)
                    proto.send(r, mode if is_scan else None)
                continue
            proto.receive_data(rec.data, rec.t)
            for ev in proto.events():
                if isinstance(ev, Revolution):
                    yield ev.scan
    finally:
        if stats_out is not None:
            stats_out.update(proto.stats.as_dict())


def _requests(data: bytes):
    from .protocol import parse_requests

    reqs, _ = parse_requests(data)
    return reqs
