"""Replay sources for the dry-run: recorded LiDAR revolutions, in the sensor's own convention.

Every source yields :class:`Revolution` ``(t, angle_cw_deg, distance_m)``: seconds, RPLIDAR
clockwise angles in [0, 360) and metres with 0 = no return — exactly what the live driver
hands to perception, so a replay exercises the same code path as a flight.

* :func:`replay_capture` — an ``rplidar_driver`` RPLCAP capture (raw serial bytes), decoded
  by the driver's *real* protocol core (:func:`rplidar_driver.capture.replay_scans`).
* :func:`replay_bag` — ROS 1 bags, ROS 2 bags (sqlite3 or MCAP storage) and bare ``.mcap``
  files with ``sensor_msgs/LaserScan``, read with ``rosbags`` (what ``rplidar_ros`` users
  already record). LaserScan angles are **counter-clockwise** in the laser frame (REP 103);
  they are converted to the sensor-CW convention here, at the edge, and a range that is
  ``+inf``, NaN or outside ``[range_min, range_max]`` becomes 0 (invalid). The laser frame's
  x axis is taken as the sensor's 0° mark: set ``lidar.mount_yaw_deg`` to the yaw of the
  laser frame in the body, as for a live sensor.
* :func:`replay_flight_log` — the ``/lidar/revolution`` messages of a flightd flight log
  (:mod:`flightd.flightlog`), read front to back so a file cut short replays up to its end.
* :func:`open_replay` — picks one of them from the file's content.

Errors are :class:`ReplayError` with a message naming the file and the problem.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from flightd.flightlog import REVOLUTION

LASERSCAN = "sensor_msgs/msg/LaserScan"
RPLCAP_MAGIC = b"RPLCAP"
FLIGHT_LOG_TOPIC = REVOLUTION  # the flight log topic replayed


class ReplayError(ValueError):
    """A recording that cannot be replayed (missing, unknown format, no LaserScan, damaged)."""


class Revolution(NamedTuple):
    """One revolution: completion time (s), sensor CW angles (deg), distances (m, 0 = invalid)
    and the samples' qualities (0..255) where the source reports them (the driver, a capture,
    a flight log of either), else None (LaserScan bags)."""

    t: float
    angle_cw_deg: np.ndarray
    distance_m: np.ndarray
    quality: np.ndarray | None = None


def from_scan(scan: Any) -> Revolution:
    """An ``rplidar_driver.scan.Scan`` (CW ``angle_deg``, ``distance_m`` 0 = invalid)."""
    q = getattr(scan, "quality", None)
    return Revolution(float(scan.timestamp), np.asarray(scan.angle_deg, dtype=np.float64),
                      np.asarray(scan.distance_m, dtype=np.float64),
                      None if q is None else np.asarray(q))


def laserscan_to_revolution(msg: Any, t: float | None = None) -> Revolution:
    """``sensor_msgs/LaserScan`` (CCW, +inf/NaN/out of range = no return) → :class:`Revolution`."""
    ranges = np.asarray(msg.ranges, dtype=np.float64)
    n = ranges.shape[0]
    ccw_rad = float(msg.angle_min) + np.arange(n) * float(msg.angle_increment)
    angle_cw = np.mod(-np.degrees(ccw_rad), 360.0)
    rmin, rmax = float(msg.range_min), float(msg.range_max)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(ranges) & (ranges >= rmin) & (ranges <= rmax) & (ranges > 0)
    dist = np.where(valid, ranges, 0.0)
    if t is None:
        t = float(msg.header.stamp.sec) + float(msg.header.stamp.nanosec) * 1e-9
    return Revolution(float(t), angle_cw, dist)


def replay_capture(path: str | Path) -> Iterator[Revolution]:
    """Revolutions of an RPLCAP capture, through ``rplidar_driver``'s real decoder."""
    p = Path(path)
    try:
        from rplidar_driver.capture import replay_scans
        from rplidar_driver.errors import RPLidarError
    except ImportError as e:  # pragma: no cover - rplidar_driver ships with flightd
        raise ReplayError(f"{p}: replaying a capture needs rplidar_driver ({e})") from None
    try:
        for scan in replay_scans(p):
            yield from_scan(scan)
    except RPLidarError as e:
        raise ReplayError(f"{p}: {e}") from None


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def replay_bag(path: str | Path, topic: str | None = None) -> Iterator[Revolution]:
    """``sensor_msgs/LaserScan`` messages of a ROS 1 bag, ROS 2 bag directory or ``.mcap``.

    ``topic``: which topic to read; by default the only LaserScan topic (an error names the
    candidates when there are several). The revolution time is the message header stamp.
    """
    p = Path(path)
    try:
        from rosbags.highlevel import AnyReader
    except ImportError:  # pragma: no cover - rosbags is in the replay/test extras
        raise ReplayError(f"{p}: reading bags needs the 'rosbags' package "
                          "(pip install 'flightd[replay]')") from None
    if not p.exists():
        raise ReplayError(f"{p}: recording not found")
    try:
        reader = AnyReader([p], default_typestore=_typestore())
        reader.open()
    except Exception as e:  # rosbags raises several unrelated types for damaged files
        raise ReplayError(f"{p}: cannot open as a ROS bag or MCAP file ({e})") from None
    try:
        scans = sorted({c.topic for c in reader.connections if c.msgtype == LASERSCAN})
        if topic is not None:
            if topic not in scans:
                others = sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})
                raise ReplayError(f"{p}: no {LASERSCAN} on topic {topic!r}; the recording has "
                                  f"{', '.join(others) or 'no topics'}")
            chosen = topic
        elif len(scans) == 1:
            chosen = scans[0]
        elif not scans:
            others = sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})
            raise ReplayError(f"{p}: no {LASERSCAN} messages; the recording has "
                              f"{', '.join(others) or 'no topics'}")
        else:
            raise ReplayError(f"{p}: several LaserScan topics ({', '.join(scans)}); "
                              "choose one with --topic")
        conns = [c for c in reader.connections if c.topic == chosen]
        for conn, _t_ns, raw in reader.messages(connections=conns):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as e:
                raise ReplayError(f"{p}: damaged {chosen} message ({e})") from None
            rev = laserscan_to_revolution(msg)
            if not math.isfinite(rev.t) or rev.t <= 0:
                rev = rev._replace(t=_t_ns * 1e-9)
            yield rev
    finally:
        reader.close()


def replay_flight_log(path: str | Path) -> Iterator[Revolution]:
    """The LiDAR revolutions a flightd flight log recorded, as they were received."""
    from flightd.flightlog import FlightLogError, read_flight, revolution_arrays

    try:
        log = read_flight(path)
    except FlightLogError as e:
        raise ReplayError(str(e)) from None
    revs = log.topic(FLIGHT_LOG_TOPIC)
    if not revs:
        cut = " (the file is cut short before its first complete chunk)" if log.truncated else ""
        raise ReplayError(f"{path}: the flight log has no {FLIGHT_LOG_TOPIC} messages{cut}")
    for m in revs:
        d = m.data
        try:
            angle, dist, quality = revolution_arrays(d)
            yield Revolution(float(d["t"]), angle, dist, quality)
        except (KeyError, TypeError, ValueError) as e:
            raise ReplayError(f"{path}: damaged {FLIGHT_LOG_TOPIC} message ({e})") from None


def detect_format(path: str | Path) -> str:
    """``"capture"`` (RPLCAP), ``"flightlog"`` (a flightd flight log) or ``"bag"`` (ROS 1/2
    bag, other MCAP), from the content/layout."""
    p = Path(path)
    if not p.exists():
        raise ReplayError(f"{p}: recording not found")
    if p.is_dir():
        return "bag"
    with open(p, "rb") as f:
        head = f.read(8)
    if head.startswith(RPLCAP_MAGIC):
        return "capture"
    if head.startswith(b"\x89MCAP"):
        from flightd.flightlog import is_flight_log

        if is_flight_log(p):
            return "flightlog"
    if head.startswith(b"\x89MCAP") or head.startswith(b"#ROSBAG") or p.suffix in (
        ".bag", ".mcap", ".db3"
    ):
        return "bag"
    raise ReplayError(f"{p}: unknown recording format (expected an rplidar_driver RPLCAP "
                      "capture, a ROS 1/2 bag or an MCAP file)")


def open_replay(path: str | Path, topic: str | None = None) -> Iterator[Revolution]:
    """Revolutions of any supported recording (see the module docstring)."""
    kind = detect_format(path)
    if kind == "capture":
        if topic is not None:
            raise ReplayError(f"{path}: --topic applies to bags, not to an RPLCAP capture")
        return replay_capture(path)
    if kind == "flightlog":
        if topic not in (None, FLIGHT_LOG_TOPIC):
            raise ReplayError(f"{path}: a flight log's revolutions are on {FLIGHT_LOG_TOPIC}, "
                              f"not {topic!r}")
        return replay_flight_log(path)
    return replay_bag(path, topic)


def count_revolutions(path: str | Path, topic: str | None = None) -> int:
    """How many revolutions :func:`open_replay` yields (it reads the whole recording)."""
    return sum(1 for _ in open_replay(path, topic))
