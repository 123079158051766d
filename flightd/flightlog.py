"""The flight log: the MCAP file flightd's onboard recorder writes, and how it is read back.

One file per flight. Every message is JSON with a ``jsonschema`` schema, so Foxglove opens the
file without set-up and a person can read any message in its raw-message panel; the scan is
also written as ``foxglove.LaserScan`` so the 3D panel draws it. Topics (:data:`TOPICS`):

* ``/lidar/revolution`` — each LiDAR revolution as received: RPLIDAR clockwise angles (deg),
  distances (m, 0 = no return), qualities where the driver reports them, and its time. The
  arrays are base64 strings of little-endian float32 (quality: uint8), :func:`pack`: json
  encodes a revolution's hundreds of numbers one by one while it holds the interpreter lock
  the control loop needs, a base64 string in one step; float32 holds the A2's fixed-point
  angles (1/64°) and distances exactly. :func:`revolution_arrays` reads them (number lists too);
* ``/scan`` — the policy's binned ranges as ``foxglove.LaserScan`` (frame ``base_link``, angles
  counter-clockwise from forward, REP 103);
* ``/policy/observation`` — the observation the policy saw (and the body velocity it was given);
* ``/policy/output`` — the policy's raw output and the velocity it means (m/s, body FLU);
* ``/command/limited`` — the supervisor's command after the speed/acceleration/altitude limits;
* ``/command/sent`` — each setpoint handed to the vehicle, with revolution → setpoint latency;
* ``/safety/state`` and ``/safety/event`` — the supervisor's state and its events;
* ``/vehicle/state`` — :class:`flightd.vehicle_state.VehicleState`, field for field.

Every payload carries ``t``, the daemon's monotonic clock (s); the MCAP log time is that clock
moved onto the wall clock at the start of the file. Metadata records: ``flightd.flight``
(format, start time, what started the file), ``flightd.config`` (the resolved config as YAML) and
``flightd.policy`` (the policy file's path, SHA-256 and contract).

A file is written in chunks flushed about once a second (:class:`FlightLogWriter`), and
:func:`read_flight` reads it front to back without its index, so a file cut short by a power
loss still opens: everything up to the last complete chunk comes back.
"""

from __future__ import annotations

import base64
import json
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

FORMAT = "flightd.flight/1"
PROFILE = ""  # plain MCAP (JSON messages), not the ros1/ros2 profiles
LIBRARY = "flightd"


class FlightLogError(ValueError):
    """A flight log that cannot be read (missing, not MCAP, not a flightd flight log)."""


def _obj(props: dict[str, Any], required: tuple[str, ...] = ("t",)) -> dict[str, Any]:
    return {"type": "object", "properties": props, "required": list(required)}


_NUM = {"type": "number"}
_NUMS = {"type": "array", "items": {"type": "number"}}
_STR = {"type": "string"}
_B64 = {"type": "string", "contentEncoding": "base64"}
_VEL = {"forward": _NUM, "left": _NUM, "up": _NUM, "yaw_rate_ccw_deg_s": _NUM}
_TIME = _obj({"sec": {"type": "integer"}, "nsec": {"type": "integer"}}, ("sec", "nsec"))
_VEC3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM}, ())
_QUAT = _obj({"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}, ())

#: The topic of the raw revolutions: what a flight log replays.
REVOLUTION = "/lidar/revolution"
#: topic → (schema name, JSON schema). The one list of what a flight log holds.
TOPICS: dict[str, tuple[str, dict[str, Any]]] = {
    REVOLUTION: ("flightd.LidarRevolution", _obj({
        "t": _NUM, "angle_cw_deg": _B64, "distance_m": _B64, "quality": _B64})),
    "/scan": ("foxglove.LaserScan", _obj({
        "timestamp": _TIME, "frame_id": _STR,
        "pose": _obj({"position": _VEC3, "orientation": _QUAT}, ()),
        "start_angle": _NUM, "end_angle": _NUM, "ranges": _NUMS, "intensities": _NUMS,
    }, ("timestamp", "frame_id", "ranges"))),
    "/policy/observation": ("flightd.Observation", _obj({
        "t": _NUM, "obs": _NUMS, "body_velocity": {"type": ["array", "null"]},
        "trim": {"type": ["array", "null"]}})),
    "/policy/output": ("flightd.PolicyOutput", _obj({
        "t": _NUM, "raw": _NUMS, "forward": _NUM, "left": _NUM})),
    "/command/limited": ("flightd.Command", _obj({"t": _NUM, "kind": _STR, **_VEL})),
    "/command/sent": ("flightd.Command", _obj({
        "t": _NUM, "kind": _STR, **_VEL, "latency_ms": {"type": ["number", "null"]}})),
    "/safety/state": ("flightd.SafetyState", _obj({"t": _NUM, "state": _STR, "command": _STR})),
    "/safety/event": ("flightd.SafetyEvent", _obj({
        "t": _NUM, "kind": _STR, "from": _STR, "to": _STR, "reason": _STR})),
    # NaN (not known yet) is written as null
    "/vehicle/state": ("flightd.VehicleState", _obj({
        "t": _NUM, "connected": {"type": "boolean"}, "armed": {"type": "boolean"},
        "in_air": {"type": "boolean"}, "health_ok": {"type": "boolean"}, "flight_mode": _STR,
        "landed_state": _STR, **{k: {"type": ["number", "null"]} for k in (
            "north_m", "east_m", "down_m", "vn", "ve", "vd", "yaw_deg", "roll_deg",
            "pitch_deg", "battery_v", "battery_remaining")}})),
}

META_FLIGHT = "flightd.flight"
META_CONFIG = "flightd.config"
META_POLICY = "flightd.policy"


def _finite(x: Any) -> Any:
    """JSON has no NaN/inf: they become null (a value not known yet)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


class Packed:
    """An array a payload carries as a base64 string of little-endian ``dtype`` (:func:`pack`).
    Not a tuple: json would write a tuple as a list without asking :func:`_array`."""

    __slots__ = ("array", "dtype")

    def __init__(self, array: np.ndarray, dtype: str = "<f4") -> None:
        self.array, self.dtype = array, dtype


def _array(o: Any) -> Any:
    """json's hook for what it cannot write: :class:`Packed` → base64; a numpy array → a
    number list (floats to 6 decimals, non-finite → null); a numpy scalar → its value."""
    if isinstance(o, Packed):
        return pack(o.array, o.dtype)
    if isinstance(o, np.ndarray):
        if o.dtype.kind != "f":
            return o.tolist()
        r = np.round(o, 6)
        if np.isfinite(r).all():
            return r.tolist()
        return [v if math.isfinite(v) else None for v in r.tolist()]
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"{type(o).__name__} is not JSON")


def encode(payload: dict[str, Any]) -> bytes:
    """One message body: compact JSON, non-finite numbers as null. Arrays may stay numpy
    arrays (and :class:`Packed`) until here, so the recorder's writer thread converts them,
    not the control loop that recorded them."""
    try:  # all finite, the usual case: json's C encoder alone (the walk costs 10x more)
        text = json.dumps(payload, separators=(",", ":"), allow_nan=False, default=_array)
    except ValueError:
        text = json.dumps(_finite(payload), separators=(",", ":"), allow_nan=False,
                          default=_array)
    return text.encode()


def pack(a: np.ndarray, dtype: str = "<f4") -> str:
    """An array as the base64 string of its little-endian ``dtype`` bytes."""
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode("ascii")


def unpack(v: Any, dtype: str = "<f4") -> np.ndarray:
    """:func:`pack`'s array back as float64 (a list of numbers is read too; null → NaN)."""
    if isinstance(v, str):
        return np.frombuffer(base64.b64decode(v, validate=True), dtype=dtype).astype(np.float64)
    if isinstance(v, (list, tuple)):
        return np.asarray([math.nan if x is None else float(x) for x in v], dtype=np.float64)
    raise TypeError(f"not an array: {type(v).__name__}")


def pack_revolution(t: float, angle_cw_deg: np.ndarray, distance_m: np.ndarray,
                    quality: np.ndarray | None) -> dict[str, Any]:
    """The ``/lidar/revolution`` payload of one revolution (packed when it is encoded)."""
    p: dict[str, Any] = {"t": t, "angle_cw_deg": Packed(angle_cw_deg),
                         "distance_m": Packed(distance_m)}
    if quality is not None:
        p["quality"] = Packed(quality, "u1")
    return p


def revolution_arrays(data: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(angle_cw_deg, distance_m, quality or None) of a ``/lidar/revolution`` payload; raises
    ``KeyError``/``TypeError``/``ValueError`` for a damaged one."""
    angle = unpack(data["angle_cw_deg"])
    dist = np.nan_to_num(unpack(data["distance_m"]), nan=0.0)
    if angle.shape != dist.shape:
        raise ValueError(f"{angle.size} angles but {dist.size} distances")
    q = data.get("quality")
    quality = unpack(q, "u1") if q else None
    if quality is not None and quality.shape != angle.shape:
        raise ValueError(f"{angle.size} angles but {quality.size} qualities")
    return angle, dist, quality


class FlightLogWriter:
    """Writes one flight log; not thread-safe (the recorder calls it from one thread).

    ``write`` buffers into the current chunk; ``flush`` ends the chunk and writes it out, so
    what was flushed survives a crash. ``close`` writes the index and summary."""

    def __init__(self, path: str | Path, *, chunk_size: int = 4 << 20) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self._fh: IO[bytes] = open(self.path, "xb")  # noqa: SIM115 - closed in close()
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library=LIBRARY)
        self._channels: dict[str, int] = {}
        # keyed by name and text: /command/limited and /command/sent share a name, not fields
        schemas: dict[tuple[str, bytes], int] = {}
        for topic, (name, schema) in TOPICS.items():
            key = (name, json.dumps(schema).encode())
            if key not in schemas:
                schemas[key] = self._w.register_schema(name, "jsonschema", key[1])
            self._channels[topic] = self._w.register_channel(topic, "json", schemas[key])
        self._seq: dict[str, int] = dict.fromkeys(TOPICS, 0)
        self.messages = 0
        self.closed = False

    def metadata(self, name: str, values: dict[str, str]) -> None:
        self._w.add_metadata(name, {k: str(v) for k, v in values.items()})

    def write(self, topic: str, log_time_ns: int, payload: dict[str, Any] | bytes) -> None:
        data = payload if isinstance(payload, bytes) else encode(payload)
        self._seq[topic] += 1
        self._w.add_message(self._channels[topic], log_time_ns, data, log_time_ns,
                            self._seq[topic])
        self.messages += 1

    def flush(self, *, sync: bool = False) -> None:
        """End the chunk and hand it to the OS; ``sync`` also waits until it is on the disk,
        so a power cut (not only a crash) keeps it."""
        self._w.flush()
        if sync:
            os.fsync(self._fh.fileno())

    def size(self) -> int:
        return self._fh.tell()

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self._w.finish()
            finally:
                self._fh.close()


# ---------------------------------------------------------------------------- reading
@dataclass
class Message:
    topic: str
    log_time_ns: int
    data: dict[str, Any]


@dataclass
class FlightLog:
    """A flight log read back: metadata, messages in file order, and whether it was cut short."""

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    truncated: bool = False  # the file ends inside a record, or without its footer

    def topic(self, name: str) -> list[Message]:
        return [m for m in self.messages if m.topic == name]


class _Bounded:
    """A file as the mcap reader reads it: a read past the end (a length from a damaged tail)
    is the end of the file, not an allocation of that many bytes."""

    def __init__(self, f: IO[bytes], size: int) -> None:
        self._f, self._left = f, size

    def read(self, n: int = -1) -> bytes:
        if n is None or n < 0 or n > self._left:
            raise EOFError(f"a record needs {n} bytes, the file has {self._left} left")
        data = self._f.read(n)
        self._left -= len(data)
        return data


def iter_records(path: str | Path) -> Iterator[tuple[str, Any]]:
    """(kind, record) of an MCAP file front to back, chunks opened; ("truncated", None) last
    where the file is cut short. Raises :class:`FlightLogError` for a file that is not MCAP."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Footer, Header, Metadata, Schema
    from mcap.records import Message as McapMessage
    from mcap.stream_reader import StreamReader

    p = Path(path)
    if not p.is_file():
        raise FlightLogError(f"{p}: flight log not found")
    with open(p, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise FlightLogError(f"{p}: not an MCAP file")
        f.seek(0)
        size = os.fstat(f.fileno()).st_size
        ended = False
        try:
            for rec in StreamReader(_Bounded(f, size), validate_crcs=True,
                                    record_size_limit=size).records:
                if isinstance(rec, Header):
                    yield "header", rec
                elif isinstance(rec, Schema):
                    yield "schema", rec
                elif isinstance(rec, Channel):
                    yield "channel", rec
                elif isinstance(rec, McapMessage):
                    yield "message", rec
                elif isinstance(rec, Metadata):
                    yield "metadata", rec
                elif isinstance(rec, Footer):
                    ended = True
        except (McapError, EOFError, ValueError, OSError, KeyError, IndexError, OverflowError):
            ended = False  # a record cut in half: what came before it stands
        except Exception as e:  # zstd and struct errors of a damaged chunk
            if type(e).__module__.split(".")[0] not in ("zstandard", "struct", "lz4"):
                raise
            ended = False
        if not ended:
            yield "truncated", None


def read_flight(path: str | Path) -> FlightLog:
    """Read a flight log written by :class:`FlightLogWriter`, complete or cut short."""
    log = FlightLog(Path(path))
    topics: dict[int, str] = {}
    for kind, rec in iter_records(path):
        if kind == "channel":
            topics[rec.id] = rec.topic
        elif kind == "metadata":
            log.metadata[rec.name] = dict(rec.metadata)
        elif kind == "message":
            topic = topics.get(rec.channel_id)
            if topic is None:
                continue
            try:
                data = json.loads(rec.data)
            except ValueError:
                continue  # a message of another encoding on a channel of another writer
            log.messages.append(Message(topic, rec.log_time, data))
        elif kind == "truncated":
            log.truncated = True
    if META_FLIGHT not in log.metadata and not any(m.topic in TOPICS for m in log.messages):
        raise FlightLogError(f"{log.path}: not a flightd flight log (no {META_FLIGHT} metadata "
                             "and none of its topics)")
    return log


def is_flight_log(path: str | Path) -> bool:
    """True where ``path`` is an MCAP file written by flightd (its header's ``library``, the
    first record, so a file cut right after it still counts) or whose first channel is a
    flight log's."""
    try:
        for kind, rec in iter_records(path):
            if kind == "header" and rec.library == LIBRARY:
                return True
            if kind == "channel":  # a ROS 2 bag's /scan is CDR, a flight log's JSON
                return rec.topic in TOPICS and rec.message_encoding == "json"
            if kind == "message":
                return False
    except FlightLogError:
        return False
    return False
