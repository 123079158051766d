"""Zenoh telemetry: publish what the daemon sees and does, never let it disturb the flight.

Why it is built this way:

* **Nothing here may block or raise into the control loop.** :meth:`Telemetry.publish` only puts
  the payload on a bounded queue (oldest dropped and counted when full); a background thread
  encodes JSON and calls zenoh. If zenoh cannot be imported or the session cannot be opened, it
  logs once and every call becomes a no-op — Zenoh being absent changes nothing in flight.
* **Publish-only.** The drone declares publishers and a liveliness token and, by default, no
  subscriber at all: no message on any key can reach flightd. Only with
  ``abort_enabled=True`` does it subscribe to exactly ``flightd/<id>/abort``, and the only
  effect of a sample there is ``abort_requested = True`` — the supervisor can only *stop* on
  it (hover, then hold). Protect that key with Zenoh access control (``docs/jetson.md``).
* **Peer mode, explicit endpoints, scouting off** by default, so the drone never depends on a
  laptop being there and never listens on every interface by accident.

Key space (``<id>`` = ``vehicle_id``)::

    flightd/<id>/scan      LaserScan-like dict, see scan_payload()
    flightd/<id>/command   the velocity command handed to the vehicle
    flightd/<id>/vehicle   VehicleState fields (flightd.vehicle_state), at most 10 Hz
    flightd/<id>/safety    supervisor state
    flightd/<id>/event     one safety/lifecycle event with its reason
    flightd/<id>/stats     loop statistics (latency_ms_p50/p99, inference_ms, distance_m, …)
    flightd/<id>/alive     liveliness token (present while the daemon runs)
    flightd/<id>/abort     (subscribed only when abort_enabled)

Encoding: JSON (``application/json``). Every sample is ``{"seq": n, "stamp": unix_s, "kind":
kind, "data": payload}``; numpy arrays become lists (float arrays rounded to 1 mm / 1e-3),
non-finite floats become ``null``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import queue
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from flightd.errors import SettingError
from flightd.perception import PerceptionConfig

log = logging.getLogger("flightd.telemetry")

__all__ = [
    "KINDS",
    "Telemetry",
    "TelemetryConfig",
    "TelemetryConfigError",
    "decode_sample",
    "encode_sample",
    "key_for",
    "scan_payload",
    "zenoh_config_dict",
]

#: The publishable kinds (each is the last chunk of the key).
KINDS = ("scan", "command", "vehicle", "safety", "event", "stats")
_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream|ws)/.+")


class TelemetryConfigError(SettingError):
    """A bad telemetry setting; ``field_name`` names it."""


@dataclass(frozen=True)
class TelemetryConfig:
    """Zenoh telemetry settings (the ``telemetry:`` section of flightd.yaml).

    ``listen`` / ``connect`` are zenoh endpoints such as ``tcp/0.0.0.0:7447`` or
    ``tls/192.168.1.10:7447``. ``config_file``: an optional full zenoh JSON5 config (TLS, users,
    access control); the explicit fields here are applied on top of it.
    """

    vehicle_id: str = "drone1"
    enabled: bool = True
    mode: Literal["peer", "client"] = "peer"
    listen: tuple[str, ...] = ()  # Zenoh endpoints to listen on, e.g. tcp/0.0.0.0:7447
    connect: tuple[str, ...] = ()  # Zenoh endpoints to connect to, e.g. tcp/192.168.1.10:7447
    scouting: bool = False
    abort_enabled: bool = False  # if true, a message on flightd/<id>/abort can stop the drone
    queue_size: int = 256  # publish queue; the oldest sample is dropped when it is full
    config_file: str | None = None  # full zenoh JSON5 config (TLS, access control), optional
    scan_every: int = 1  # publish every n-th scan (1 = all)

    def __post_init__(self) -> None:
        # lists from YAML become tuples so the dataclass stays hashable and frozen
        object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "connect", tuple(self.connect))
        if not _ID_RE.match(str(self.vehicle_id)):
            raise TelemetryConfigError(
                f"vehicle_id {self.vehicle_id!r}: use 1-64 letters, digits, '_' or '-' "
                "(it becomes one Zenoh key chunk)", "vehicle_id")
        if self.mode not in ("peer", "client"):
            raise TelemetryConfigError(
                f"telemetry.mode {self.mode!r}: expected 'peer' or 'client'", "mode")
        for name in ("listen", "connect"):
            for ep in getattr(self, name):
                if not isinstance(ep, str) or not _ENDPOINT_RE.match(ep):
                    raise TelemetryConfigError(
                        f"telemetry.{name} endpoint {ep!r} is not a zenoh endpoint such as "
                        "tcp/192.168.1.10:7447", name)
        if self.mode == "client" and not self.connect:
            raise TelemetryConfigError(
                "telemetry.mode 'client' needs at least one telemetry.connect endpoint",
                "connect")
        if not isinstance(self.queue_size, int) or not 1 <= self.queue_size <= 100_000:
            raise TelemetryConfigError(
                f"telemetry.queue_size {self.queue_size!r}: expected 1..100000", "queue_size")
        if not isinstance(self.scan_every, int) or self.scan_every < 1:
            raise TelemetryConfigError(
                f"telemetry.scan_every {self.scan_every!r}: expected an integer >= 1",
                "scan_every")


def key_for(vehicle_id: str, kind: str) -> str:
    """``flightd/<vehicle_id>/<kind>``."""
    return f"flightd/{vehicle_id}/{kind}"


def zenoh_config_dict(cfg: TelemetryConfig) -> dict:
    """The zenoh settings flightd applies (on top of ``cfg.config_file`` if given)."""
    d: dict[str, Any] = {
        "mode": cfg.mode,
        "scouting": {
            "multicast": {"enabled": bool(cfg.scouting)},
            "gossip": {"enabled": bool(cfg.scouting)},
        },
        # an explicit (possibly empty) listen list: never zenoh's default tcp/[::]:0 on all NICs
        "listen": {"endpoints": list(cfg.listen)},
        "connect": {"endpoints": list(cfg.connect)},
    }
    if cfg.connect:
        d["connect"]["retry"] = {"period_init_ms": 250, "period_max_ms": 1000}
    return d


def _jsonable(obj: Any) -> Any:
    """Make ``obj`` strict-JSON-safe: arrays → lists, non-finite → None, dataclasses → dicts."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(dataclasses.asdict(obj))
    try:
        import numpy as np
    except ImportError:  # pragma: no cover - numpy is a base dependency
        np = None  # type: ignore[assignment]
    if np is not None:
        if isinstance(obj, np.ndarray):
            if obj.dtype.kind == "f":
                a = np.round(obj.astype(np.float64), 3)
                return [x if math.isfinite(x) else None for x in a.tolist()]
            return obj.tolist()
        if isinstance(obj, np.generic):
            return _jsonable(obj.item())
    return str(obj)


def encode_sample(kind: str, payload: Any, seq: int, stamp: float | None = None) -> bytes:
    """The JSON bytes of one telemetry sample."""
    env = {
        "seq": seq,
        "stamp": time.time() if stamp is None else stamp,
        "kind": kind,
        "data": _jsonable(payload),
    }
    return json.dumps(env, separators=(",", ":"), allow_nan=False).encode()


def decode_sample(data: bytes | str) -> dict:
    """Inverse of :func:`encode_sample`; raises ValueError on anything that is not a sample."""
    try:
        env = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"telemetry sample is not JSON: {exc}") from None
    if not isinstance(env, dict) or "data" not in env or "kind" not in env:
        raise ValueError("telemetry sample lacks 'kind'/'data'")
    return env


def scan_payload(
    ranges_m: Sequence[float] | Any,
    angle_min_rad: float,
    angle_increment_rad: float,
    *,
    range_min_m: float = PerceptionConfig.range_min_m,
    range_max_m: float = PerceptionConfig.range_max_m,
    t: float | None = None,
    frame_id: str = "laser",
) -> dict:
    """A compact scan payload, laid out like ``sensor_msgs/LaserScan`` (angles CCW, REP 103).

    Invalid returns should be NaN/inf (they travel as ``null``). ``t`` is the revolution's
    completion time (monotonic) if known.
    """
    return {
        "frame_id": frame_id,
        "t": t,
        "angle_min": float(angle_min_rad),
        "angle_increment": float(angle_increment_rad),
        "range_min": float(range_min_m),
        "range_max": float(range_max_m),
        "ranges": ranges_m,
    }


_STOP = object()


@dataclass
class _Counters:
    published: int = 0
    dropped: int = 0
    errors: int = 0
    by_kind: dict[str, int] = field(default_factory=dict)


class Telemetry:
    """Zenoh publisher for one vehicle. Construct, ``publish()`` freely, ``close()`` at the end.

    Attributes: ``active`` (a session is open), ``abort_requested`` (set only when
    ``abort_enabled`` and a sample arrived on ``flightd/<id>/abort``), ``abort_reason``.
    """

    def __init__(
        self,
        cfg: TelemetryConfig,
        *,
        on_abort: Callable[[str], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.active = False
        self.abort_requested = False
        self.abort_reason = ""
        self._on_abort = on_abort
        self._counters = _Counters()
        self._lock = threading.Lock()
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=cfg.queue_size)
        self._session: Any = None
        self._publishers: dict[str, Any] = {}
        self._token: Any = None
        self._subscribers: list[Any] = []
        self._thread: threading.Thread | None = None
        self._warned: set[str] = set()
        self._seq = 0
        if cfg.enabled:
            self._open()

    # -- lifecycle ------------------------------------------------------------------------------
    def _open(self) -> None:
        cfg = self.cfg
        try:
            import zenoh
        except ImportError as exc:
            log.warning("telemetry disabled: zenoh is not importable (%s)", exc)
            return
        try:
            zcfg = zenoh.Config.from_file(cfg.config_file) if cfg.config_file else zenoh.Config()
            for key, value in zenoh_config_dict(cfg).items():
                zcfg.insert_json5(key, json.dumps(value))
            self._session = zenoh.open(zcfg)
            for kind in KINDS:
                self._publishers[kind] = self._session.declare_publisher(
                    key_for(cfg.vehicle_id, kind),
                    encoding=zenoh.Encoding.APPLICATION_JSON,
                    congestion_control=zenoh.CongestionControl.DROP,
                    priority=zenoh.Priority.DATA,
                )
            self._token = self._session.liveliness().declare_token(key_for(cfg.vehicle_id, "alive"))
            if cfg.abort_enabled:
                self._subscribers.append(
                    self._session.declare_subscriber(
                        key_for(cfg.vehicle_id, "abort"), self._abort_sample
                    )
                )
        except Exception as exc:  # ZError, bad config file, port in use, …
            log.warning("telemetry disabled: cannot open zenoh session: %s", exc)
            self._teardown()
            return
        self.active = True
        self._thread = threading.Thread(target=self._run, name="flightd-telemetry", daemon=True)
        self._thread.start()
        log.info(
            "telemetry on flightd/%s/** (mode %s, listen %s, connect %s, abort %s)",
            cfg.vehicle_id,
            cfg.mode,
            list(cfg.listen) or "none",
            list(cfg.connect) or "none",
            "enabled" if cfg.abort_enabled else "off",
        )

    def close(self, timeout_s: float = 2.0) -> None:
        """Flush what is queued (up to ``timeout_s``), then close the session (idempotent)."""
        if self._thread is not None:
            with contextlib.suppress(queue.Full):
                self._queue.put(_STOP, timeout=timeout_s)
            self._thread.join(timeout_s)
            self._thread = None
        self._teardown()
        self.active = False

    def __enter__(self) -> Telemetry:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _teardown(self) -> None:
        for sub in self._subscribers:
            with contextlib.suppress(Exception):
                sub.undeclare()
        self._subscribers = []
        if self._token is not None:
            with contextlib.suppress(Exception):
                self._token.undeclare()
            self._token = None
        for pub in self._publishers.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
        self._publishers = {}
        if self._session is not None:
            with contextlib.suppress(Exception):
                self._session.close()
            self._session = None

    # -- publishing -----------------------------------------------------------------------------
    def publish(self, kind: str, payload: Any) -> None:
        """Queue ``payload`` for ``flightd/<id>/<kind>``. Never blocks, never raises.

        The payload is encoded later on the telemetry thread: hand over a dict you will not
        mutate afterwards (numpy arrays are fine).
        """
        if not self.active:
            return
        if kind not in self._publishers:
            self._warn_once(
                f"kind:{kind}",
                "telemetry: unknown kind %r ignored (known: %s)",
                kind,
                ", ".join(KINDS),
            )
            with self._lock:
                self._counters.errors += 1
            return
        item = (kind, payload, time.time())
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            with contextlib.suppress(queue.Empty):
                self._queue.get_nowait()  # drop the oldest: the newest state matters most
            with self._lock:
                self._counters.dropped += 1
            with contextlib.suppress(queue.Full):
                self._queue.put_nowait(item)

    def stats(self) -> dict:
        """``{"published", "dropped", "errors", "queued", "by_kind"}``."""
        with self._lock:
            c = self._counters
            return {
                "published": c.published,
                "dropped": c.dropped,
                "errors": c.errors,
                "queued": self._queue.qsize(),
                "by_kind": dict(c.by_kind),
            }

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            kind, payload, stamp = item
            try:
                self._seq += 1
                data = encode_sample(kind, payload, self._seq, stamp)
                self._publishers[kind].put(data)
            except Exception as exc:
                with self._lock:
                    self._counters.errors += 1
                self._warn_once(f"put:{kind}", "telemetry: publishing %s failed: %s", kind, exc)
                continue
            with self._lock:
                self._counters.published += 1
                self._counters.by_kind[kind] = self._counters.by_kind.get(kind, 0) + 1

    def _warn_once(self, key: str, msg: str, *args: Any) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(msg, *args)

    # -- the only inbound path ------------------------------------------------------------------
    def _abort_sample(self, sample: Any) -> None:
        """Runs on a zenoh thread. It can only ever *request a stop*."""
        try:
            reason = sample.payload.to_string()[:200]
        except Exception:
            reason = "<undecodable>"
        self.abort_reason = reason or "abort"
        self.abort_requested = True
        log.warning("telemetry: ABORT requested over zenoh (%s)", self.abort_reason)
        if self._on_abort is not None:
            with contextlib.suppress(Exception):
                self._on_abort(self.abort_reason)
