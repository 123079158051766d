"""flightd's telemetry served live to the Foxglove app (``flightd-monitor --foxglove``).

A Foxglove WebSocket server (the ``foxglove-sdk`` package, the ``foxglove`` extra, imported only
when a server is started) on the laptop; the monitor hands it every decoded telemetry sample.
In the app: *Open connection → Foxglove WebSocket → ws://HOST:PORT*, and import
``docs/foxglove_layout.json``. What it serves:

* ``/scan``: ``foxglove.LaserScan`` in the scan's frame (``base_link``, angles CCW from forward,
  REP 103);
* ``/obstacle_distance``: the ``OBSTACLE_DISTANCE`` sectors sent to PX4, as a
  ``foxglove.LaserScan`` in ``base_link`` (one range per sector, at its centre; ``inf`` =
  nothing within range, ``nan`` = unknown);
* ``/tf``: ``foxglove.FrameTransform`` world → base_link, ``/track/pose``:
  ``foxglove.PoseInFrame``, ``/track/path``: ``foxglove.PosesInFrame`` (the last
  :data:`TRACK_POSES` positions) — all in :data:`WORLD_FRAME`, ENU (x east, y north, z up) with
  the body FLU, converted once here from PX4's local NED;
* ``/flightd/<kind>`` for vehicle, safety, event, command and stats: the sample's ``data`` as
  JSON. ``/flightd/vehicle`` gains ``velocity_flu`` (forward, left, up m/s), the measured
  velocity in the frame of ``/flightd/command``, so a plot can put the two side by side.
"""

from __future__ import annotations

import math
import re
from collections import deque
from typing import Any

from flightd.frames import ned_to_enu_xy, ned_velocity_to_body_flu
from flightd.obstacle import ObstacleDistance
from flightd.telemetry import KINDS

__all__ = [
    "BODY_FRAME",
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "MISSING_EXTRA",
    "TOPICS",
    "WORLD_FRAME",
    "FoxgloveLive",
    "FoxgloveLiveError",
    "enu_pose",
    "parse_endpoint",
]

DEFAULT_HOST = "127.0.0.1"  # the laptop only: the data is the drone's, not the network's
DEFAULT_PORT = 8765  # Foxglove's (and foxglove_bridge's) usual WebSocket port
WORLD_FRAME = "world"
BODY_FRAME = "base_link"
#: Positions kept in ``/track/path``: a minute of the daemon's 10 Hz vehicle stream.
TRACK_POSES = 600
MISSING_EXTRA = '--foxglove needs the foxglove extra (pip install "flightd[foxglove]")'

SCAN_TOPIC = "/scan"
OBSTACLE_TOPIC = "/obstacle_distance"
TF_TOPIC = "/tf"
POSE_TOPIC = "/track/pose"
PATH_TOPIC = "/track/path"
JSON_KINDS = tuple(k for k in KINDS if k != "scan")
#: Every topic the server advertises.
TOPICS = (SCAN_TOPIC, OBSTACLE_TOPIC, TF_TOPIC, POSE_TOPIC, PATH_TOPIC,
          *(f"/flightd/{k}" for k in JSON_KINDS))


class FoxgloveLiveError(Exception):
    """The server cannot start; the message is one line for the user."""


def parse_endpoint(text: str) -> tuple[str, int]:
    """``PORT``, ``HOST:PORT`` or ``[IPV6]:PORT`` → (host, port); the host defaults to
    :data:`DEFAULT_HOST`. Port 0 asks for any free port."""
    m = re.fullmatch(r"(?:(\[[0-9A-Fa-f:.]+\]|[^:\[\]]+):)?(\d{1,5})", text.strip())
    if m is None:
        raise ValueError("expected PORT or HOST:PORT, e.g. 8765 or 0.0.0.0:8765")
    host, port = m.group(1) or DEFAULT_HOST, int(m.group(2))
    if port > 65535:
        raise ValueError(f"port {port} is not in 0..65535")
    return host.strip("[]"), port


def enu_pose(north: float, east: float, down: float, yaw_deg: float
             ) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """PX4 local NED position and heading (degrees clockwise from north) → the world ENU
    position and the body FLU orientation as a quaternion (x, y, z, w).

    The nose points along NED (cos ψ, sin ψ), which is ENU (sin ψ, cos ψ): an ENU yaw of
    90° − ψ, counter-clockwise from east. An unknown heading gives the identity rotation.
    """
    x, y = ned_to_enu_xy(north, east)
    fx, fy = ned_to_enu_xy(math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg)))
    if not (math.isfinite(fx) and math.isfinite(fy)):
        return (x, y, -down), (0.0, 0.0, 0.0, 1.0)
    half = math.atan2(fy, fx) / 2.0
    return (x, y, float(-down)), (0.0, 0.0, math.sin(half), math.cos(half))


def _num(v: Any, default: float = math.nan) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else default


def _bind_error(host: str, port: int, exc: Exception) -> str:
    detail = re.sub(r"^FoxgloveError:\s*", "", str(exc))
    if "in use" in detail.lower():
        return f"--foxglove {host}:{port}: the port is already in use ({detail})"
    return f"--foxglove {host}:{port}: cannot listen there ({detail})"


class FoxgloveLive:
    """A Foxglove WebSocket server fed with decoded telemetry samples (``write``)."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *,
                 name: str = "flightd", track_poses: int = TRACK_POSES) -> None:
        try:
            import foxglove
            from foxglove import channels as fch
            from foxglove import messages as fm
        except ImportError:
            raise FoxgloveLiveError(MISSING_EXTRA) from None
        self._fm = fm
        # its own context, so nothing else logged in this process reaches the app; kept
        # referenced, since the channels leave the server with it
        self._ctx = ctx = foxglove.Context()
        self._scan = fch.LaserScanChannel(SCAN_TOPIC, context=ctx)
        self._sectors = fch.LaserScanChannel(OBSTACLE_TOPIC, context=ctx)
        self._tf = fch.FrameTransformChannel(TF_TOPIC, context=ctx)
        self._pose = fch.PoseInFrameChannel(POSE_TOPIC, context=ctx)
        self._path = fch.PosesInFrameChannel(PATH_TOPIC, context=ctx)
        self._json = {k: foxglove.Channel(f"/flightd/{k}", context=ctx,
                                          schema={"type": "object", "title": f"flightd.{k}"})
                      for k in JSON_KINDS}
        self._track: deque = deque(maxlen=track_poses)
        self.counts: dict[str, int] = {}
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port, context=ctx)
        except RuntimeError as exc:
            raise FoxgloveLiveError(_bind_error(host, port, exc)) from None
        self.host = host
        self.port = self._server.port

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def write(self, kind: str, env: dict, recv_ns: int) -> None:
        """Serve one decoded sample (``decode_sample`` output) of ``flightd/<id>/<kind>``."""
        data = env.get("data")
        stamp_s = _num(env.get("stamp"))
        if not 0.0 <= stamp_s < 2.0**32:  # absent or unrepresentable: the receive time
            stamp_s = recv_ns / 1e9
        ts = self._fm.Timestamp.from_epoch_secs(stamp_s)
        if kind == "scan" and isinstance(data, dict):
            self._write_scan(data, ts, recv_ns)
        elif kind in self._json:
            if kind == "vehicle" and isinstance(data, dict):
                data = self._write_track(data, ts, recv_ns)
            self._json[kind].log(data if isinstance(data, (dict, list)) else {"value": data},
                                 log_time=recv_ns)
            self._count(kind)

    def _count(self, topic: str) -> None:
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def _write_scan(self, scan: dict, ts: Any, recv_ns: int) -> None:
        fm = self._fm
        raw = scan.get("ranges")
        ranges = [_num(r) for r in raw] if isinstance(raw, list) else []
        a0, inc = _num(scan.get("angle_min"), 0.0), _num(scan.get("angle_increment"), 0.0)
        frame = str(scan.get("frame_id") or BODY_FRAME)
        self._scan.log(fm.LaserScan(timestamp=ts, frame_id=frame, start_angle=a0,
                                    end_angle=a0 + inc * max(len(ranges) - 1, 0),
                                    ranges=ranges), log_time=recv_ns)
        self._count("scan")
        od = scan.get("obstacle_distance")
        if not isinstance(od, dict):
            return
        try:
            fields = {k: od[k] for k in ("distances", "increment_f", "angle_offset",
                                         "min_distance", "max_distance")}
            sectors = ObstacleDistance(time_usec=0, increment=0, **fields).sector_ranges_m()
            step = math.radians(float(fields["increment_f"]))
            offset = math.radians(float(fields["angle_offset"]))
        except (KeyError, TypeError, ValueError, ZeroDivisionError):
            return  # a malformed sector field: the scan itself is still shown
        # sector i looks i·increment clockwise of the nose: reversed, the angles rise CCW
        n = len(sectors)
        self._sectors.log(fm.LaserScan(timestamp=ts, frame_id=BODY_FRAME,
                                       start_angle=-(offset + step * (n - 1)), end_angle=-offset,
                                       ranges=[float(r) for r in sectors[::-1]]),
                          log_time=recv_ns)
        self._count("obstacle_distance")

    def _write_track(self, v: dict, ts: Any, recv_ns: int) -> dict:
        """The world pose, transform and path of one vehicle sample; returns the JSON to serve
        (the sample with ``velocity_flu`` added when the velocity and heading are known)."""
        fm = self._fm
        yaw = _num(v.get("yaw_deg"))
        vn, ve, vd = _num(v.get("vn")), _num(v.get("ve")), _num(v.get("vd"))
        if all(math.isfinite(x) for x in (vn, ve, vd, yaw)):
            fwd, left = ned_velocity_to_body_flu(vn, ve, yaw)
            v = {**v, "velocity_flu": {"forward": fwd, "left": left, "up": -vd}}
        # an unknown altitude is drawn on the ground plane rather than dropping the position
        n, e, d = _num(v.get("north_m")), _num(v.get("east_m")), _num(v.get("down_m"), 0.0)
        if not (math.isfinite(n) and math.isfinite(e) and math.isfinite(d)):
            return v
        (x, y, z), (qx, qy, qz, qw) = enu_pose(n, e, d, yaw)
        pos, rot = fm.Vector3(x=x, y=y, z=z), fm.Quaternion(x=qx, y=qy, z=qz, w=qw)
        pose = fm.Pose(position=pos, orientation=rot)
        self._track.append(pose)
        self._tf.log(fm.FrameTransform(timestamp=ts, parent_frame_id=WORLD_FRAME,
                                       child_frame_id=BODY_FRAME, translation=pos,
                                       rotation=rot), log_time=recv_ns)
        self._pose.log(fm.PoseInFrame(timestamp=ts, frame_id=WORLD_FRAME, pose=pose),
                       log_time=recv_ns)
        if self._path.has_sinks():  # the whole path each time: built only for a subscriber
            self._path.log(fm.PosesInFrame(timestamp=ts, frame_id=WORLD_FRAME,
                                           poses=list(self._track)), log_time=recv_ns)
        self._count("track")
        return v

    def close(self) -> None:
        """Stop the server (idempotent)."""
        if self._server is not None:
            self._server.stop()
            self._server = None
