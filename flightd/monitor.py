"""``flightd-monitor``: the laptop side of flightd's Zenoh telemetry.

It subscribes to ``flightd/<vehicle-id>/**`` (see :mod:`flightd.telemetry` for the key space and
payloads) and shows a live terminal dashboard — supervisor state, flight mode, distance flown,
nearest obstacle, the sectors sent to PX4's collision prevention, loop latency — with an
optional live polar plot of the scan and those sectors (``--plot``,
matplotlib), an optional flight log (``--record FILE.mcap``) that Foxglove opens, and an
optional live Foxglove WebSocket server (``--foxglove [HOST:]PORT``, see
:mod:`flightd.foxglove_live`). The log holds:

* ``/scan``: ``sensor_msgs/msg/LaserScan``, ROS 2 CDR (schema ``ros2msg``) — the 3D panel shows
  it in frame ``laser``, and ``flightd --dry-run`` / rosbags can replay the same file;
* ``/flightd/<kind>`` for vehicle, safety, event, command and stats: schemaless JSON, for
  Foxglove's plot, state-transition and raw-message panels.

The monitor only subscribes; it never publishes anything to the drone.

Examples::

    flightd-monitor --connect tcp/192.168.1.20:7447
    flightd-monitor --connect tcp/192.168.1.20:7447 --record flight.mcap --plot
    flightd-monitor --connect tcp/192.168.1.20:7447 --foxglove   # ws://127.0.0.1:8765
    flightd-monitor --listen tcp/127.0.0.1:7447 --duration 10 --json --no-dashboard
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import queue
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flightd.telemetry import KINDS, TelemetryConfig, decode_sample, zenoh_config_dict

log = logging.getLogger("flightd.monitor")

__all__ = ["McapRecorder", "MonitorState", "main"]

SCAN_TOPIC = "/scan"
LASERSCAN = "sensor_msgs/msg/LaserScan"


# --- the dashboard model: a pure fold over samples ------------------------------------------------
@dataclass
class MonitorState:
    """What the dashboard shows, folded from received samples (no I/O, easy to test)."""

    samples: int = 0
    by_kind: Counter = field(default_factory=Counter)
    alive: bool | None = None
    safety_state: str = "?"
    flight_mode: str = "?"
    armed: bool | None = None
    connected: bool | None = None
    north_m: float = math.nan
    east_m: float = math.nan
    down_m: float = math.nan
    distance_m: float = 0.0
    distance_from_stats: bool = False
    nearest_m: float = math.nan
    nearest_bearing_deg: float = math.nan
    latency_ms_p50: float = math.nan
    latency_ms_p99: float = math.nan
    command: dict = field(default_factory=dict)
    last_event: str = ""
    events: list[str] = field(default_factory=list)
    last_stamp: float = math.nan
    last_scan: dict | None = None
    #: the scan's OBSTACLE_DISTANCE sectors as sent to PX4 (``obstacle_distance`` of the scan)
    obstacles: dict | None = None
    bad_samples: int = 0

    def apply(self, kind: str, env: dict) -> None:
        """Fold one decoded sample (``decode_sample`` output) for ``flightd/<id>/<kind>``."""
        data = env.get("data")
        self.samples += 1
        self.by_kind[kind] += 1
        if isinstance(env.get("stamp"), (int, float)):
            self.last_stamp = float(env["stamp"])
        if not isinstance(data, dict):
            return
        if kind == "vehicle":
            self.flight_mode = str(data.get("flight_mode", self.flight_mode))
            self.armed = data.get("armed", self.armed)
            self.connected = data.get("connected", self.connected)
            n, e = _num(data.get("north_m")), _num(data.get("east_m"))
            if math.isfinite(n) and math.isfinite(e):
                if (
                    not self.distance_from_stats
                    and math.isfinite(self.north_m)
                    and math.isfinite(self.east_m)
                ):
                    self.distance_m += math.hypot(n - self.north_m, e - self.east_m)
                self.north_m, self.east_m = n, e
            self.down_m = _num(data.get("down_m"), self.down_m)
        elif kind == "safety":
            self.safety_state = str(data.get("state", data.get("mode", self.safety_state)))
        elif kind == "stats":
            for key, attr in (
                ("latency_ms_p50", "latency_ms_p50"),
                ("latency_ms_p99", "latency_ms_p99"),
                ("latency_ms", "latency_ms_p50"),
            ):
                if key in data:
                    setattr(self, attr, _num(data[key]))
            if "distance_m" in data and math.isfinite(_num(data["distance_m"])):
                self.distance_m = _num(data["distance_m"])
                self.distance_from_stats = True
        elif kind == "command":
            self.command = data
        elif kind == "event":
            text = str(data.get("event", data.get("name", "?")))
            if data.get("reason"):
                text += f": {data['reason']}"
            self.last_event = text
            self.events = [*self.events[-19:], text]
        elif kind == "scan":
            self.last_scan = data
            self.nearest_m, self.nearest_bearing_deg = nearest_obstacle(data)
            od = data.get("obstacle_distance")
            self.obstacles = od if isinstance(od, dict) else None


def _num(v: Any, default: float = math.nan) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else default


def nearest_obstacle(scan: dict) -> tuple[float, float]:
    """(range m, bearing deg CCW from forward) of the closest valid return, NaN if none."""
    ranges = scan.get("ranges") or []
    rmin = _num(scan.get("range_min"), 0.0)
    rmax = _num(scan.get("range_max"), math.inf)
    a0, inc = _num(scan.get("angle_min"), 0.0), _num(scan.get("angle_increment"), 0.0)
    best, best_i = math.inf, -1
    for i, r in enumerate(ranges):
        if isinstance(r, (int, float)) and rmin <= r <= rmax and r < best:
            best, best_i = float(r), i
    if best_i < 0:
        return math.nan, math.nan
    return best, math.degrees(a0 + inc * best_i) % 360.0


#: OBSTACLE_DISTANCE's "unknown" (flightd.obstacle.UINT16_MAX; the monitor imports no numpy code)
_UNKNOWN_CM = 65535


def obstacle_sectors(od: dict) -> list[float]:
    """The used sectors in metres, clockwise from the nose: ``inf`` = nothing within range,
    ``nan`` = unknown (blanked)."""
    d = od.get("distances") or []
    inc = _num(od.get("increment_f"), 0.0)
    n = round(360.0 / inc) if inc > 0 else 0
    top = _num(od.get("max_distance"), math.inf)
    out = []
    for v in d[:n]:
        if not isinstance(v, (int, float)) or v == _UNKNOWN_CM:
            out.append(math.nan)
        else:
            out.append(math.inf if v > top else v / 100.0)
    return out


def sector_strip(sectors: list[float]) -> str:
    """One character per sector, from the nose clockwise: ``#`` < 2 m, ``+`` < 5 m, ``-``
    farther, ``.`` nothing within range, ``?`` unknown."""
    def ch(r: float) -> str:
        if math.isnan(r):
            return "?"
        return "#" if r < 2.0 else "+" if r < 5.0 else "-" if math.isfinite(r) else "."
    return "".join(ch(r) for r in sectors)


# --- MCAP flight log ------------------------------------------------------------------------------
class McapRecorder:
    """Writes LaserScan (ROS 2 CDR) and the other kinds (JSON) into one MCAP file."""

    def __init__(self, path: str | Path) -> None:
        from mcap.writer import Writer
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        self._ts = get_typestore(Stores.ROS2_HUMBLE)
        self._fh = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._w = Writer(self._fh)
        self._w.start(profile="ros2", library="flightd-monitor")
        msgdef, _ = self._ts.generate_msgdef(LASERSCAN, ros_version=2)
        scan_schema = self._w.register_schema(LASERSCAN, "ros2msg", msgdef.encode())
        self._scan_channel = self._w.register_channel(SCAN_TOPIC, "cdr", scan_schema)
        # Schemaless JSON channels (schema id 0): Foxglove reads them, and rosbags (the replay
        # path) skips them — it rejects 'jsonschema' schemas with a KeyError.
        self._json_channels: dict[str, int] = {
            kind: self._w.register_channel(f"/flightd/{kind}", "json", 0)
            for kind in KINDS
            if kind != "scan"
        }
        self._seq: Counter = Counter()
        self.counts: Counter = Counter()

    def write(self, kind: str, env: dict, recv_ns: int) -> None:
        stamp = env.get("stamp")
        pub_ns = int(stamp * 1e9) if isinstance(stamp, (int, float)) else recv_ns
        data = env.get("data")
        if kind == "scan":
            if not isinstance(data, dict):
                return
            raw = self._laserscan_cdr(data, pub_ns)
            channel = self._scan_channel
        elif kind in self._json_channels:
            raw = json.dumps(data, separators=(",", ":")).encode()
            channel = self._json_channels[kind]
        else:
            return
        self._seq[kind] += 1
        self._w.add_message(channel, recv_ns, raw, pub_ns, self._seq[kind])
        self.counts[kind] += 1

    def _laserscan_cdr(self, scan: dict, stamp_ns: int) -> bytes:
        import numpy as np

        types = self._ts.types
        ranges = np.array(
            [r if isinstance(r, (int, float)) else math.nan for r in scan.get("ranges") or []],
            dtype=np.float32,
        )
        a0 = _num(scan.get("angle_min"), 0.0)
        inc = _num(scan.get("angle_increment"), 0.0)
        header = types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](
                sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
            ),
            frame_id=str(scan.get("frame_id") or "laser"),
        )
        msg = types[LASERSCAN](
            header=header,
            angle_min=a0,
            angle_max=a0 + inc * max(len(ranges) - 1, 0),
            angle_increment=inc,
            time_increment=0.0,
            scan_time=_num(scan.get("scan_time"), 0.0),
            range_min=_num(scan.get("range_min"), 0.0),
            range_max=_num(scan.get("range_max"), 0.0),
            ranges=ranges,
            intensities=np.zeros(0, dtype=np.float32),
        )
        return bytes(self._ts.serialize_cdr(msg, LASERSCAN))

    def close(self) -> None:
        if self._fh is not None and not self._fh.closed:
            self._w.finish()
            self._fh.close()


# --- views ----------------------------------------------------------------------------------------
def _fmt(v: float, unit: str = "", nd: int = 2) -> str:
    return f"{v:.{nd}f}{unit}" if isinstance(v, (int, float)) and math.isfinite(v) else "—"


def render_dashboard(st: MonitorState, vehicle_id: str, rate_hz: dict[str, float]) -> Any:
    """A rich renderable of the dashboard."""
    from rich.table import Table

    t = Table(title=f"flightd / {vehicle_id}", show_header=False, expand=False)
    t.add_column("what", style="bold")
    t.add_column("value")
    alive = {None: "unknown", True: "[green]alive[/]", False: "[red]gone[/]"}[st.alive]
    t.add_row("daemon", alive)
    t.add_row("supervisor", st.safety_state)
    link = {None: "?", True: "up", False: "[red]LOST[/]"}[st.connected]
    armed = {None: "?", True: "[yellow]armed[/]", False: "disarmed"}[st.armed]
    t.add_row("flight mode", f"{st.flight_mode}  ({armed}, link {link})")
    t.add_row("position NED", f"{_fmt(st.north_m)}, {_fmt(st.east_m)}, {_fmt(st.down_m)} m")
    t.add_row("distance flown", _fmt(st.distance_m, " m", 1))
    t.add_row(
        "nearest obstacle", f"{_fmt(st.nearest_m, ' m')} at {_fmt(st.nearest_bearing_deg, '°', 0)}"
    )
    if st.obstacles:
        sec = obstacle_sectors(st.obstacles)
        finite = [(r, i) for i, r in enumerate(sec) if math.isfinite(r)]
        inc = _num(st.obstacles.get("increment_f"), 0.0)
        near = (f"nearest {min(finite)[0]:.2f} m at {min(finite)[1] * inc:.0f}° cw"
                if finite else "nothing within range")
        t.add_row("PX4 sectors", f"{near}, {sum(math.isnan(r) for r in sec)} unknown")
        t.add_row("", sector_strip(sec))
    t.add_row(
        "loop latency",
        f"p50 {_fmt(st.latency_ms_p50, ' ms')}  p99 {_fmt(st.latency_ms_p99, ' ms')}",
    )
    if st.command:
        t.add_row("command", json.dumps(st.command, separators=(",", ":"))[:80])
    t.add_row("last event", st.last_event or "—")
    t.add_row("rates", "  ".join(f"{k} {v:.0f}Hz" for k, v in sorted(rate_hz.items())) or "—")
    return t


class PolarPlot:
    """Live polar plot of the last scan (matplotlib, imported only when asked for)."""

    def __init__(self) -> None:
        import matplotlib.pyplot as plt

        self._plt = plt
        plt.ion()
        self.fig = plt.figure("flightd scan")
        self.ax = self.fig.add_subplot(projection="polar")
        self.ax.set_theta_zero_location("N")  # forward up, CCW positive like the body frame
        (self.line,) = self.ax.plot([], [], ".", markersize=3)
        (self.sectors,) = self.ax.plot([], [], "-", linewidth=1)  # what PX4 is sent

    def update(self, scan: dict | None) -> None:
        if not scan:
            return
        ranges = scan.get("ranges") or []
        a0, inc = _num(scan.get("angle_min"), 0.0), _num(scan.get("angle_increment"), 0.0)
        th = [a0 + inc * i for i, r in enumerate(ranges) if isinstance(r, (int, float))]
        rr = [r for r in ranges if isinstance(r, (int, float))]
        self.line.set_data(th, rr)
        od = scan.get("obstacle_distance")
        if isinstance(od, dict):
            inc = _num(od.get("increment_f"), 0.0)
            sec = obstacle_sectors(od)
            # clockwise sectors on the CCW plot; free and unknown sectors drawn at 0
            self.sectors.set_data([-math.radians(i * inc) for i in range(len(sec))] + [0.0],
                                  [r if math.isfinite(r) else 0.0 for r in [*sec, *sec[:1]]])
        self.ax.set_rmax(max([*rr, 1.0]))
        self._plt.pause(0.001)


# --- main -----------------------------------------------------------------------------------------
NO_SAMPLES_HINT_S = 5.0  # the daemon publishes several times a second: silence this long is a setup


def no_samples_hint(cfg: TelemetryConfig) -> str:
    """What a monitor that hears nothing most likely lacks: the drone must listen (or connect)
    on an endpoint the monitor reaches, since flightd opens none by default."""
    where = ", ".join(cfg.connect) or ", ".join(cfg.listen)
    return (f"flightd-monitor: no samples on flightd/{cfg.vehicle_id}/** via {where}. The drone "
            "opens no Zenoh endpoint by default: set telemetry.listen: [tcp/0.0.0.0:7447] in its "
            "flightd.yaml (or flightd --telemetry --set 'telemetry.listen=[tcp/0.0.0.0:7447]') "
            "and --connect tcp/<drone>:7447 here; check --vehicle-id")


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="flightd-monitor",
        description="Live dashboard and MCAP recorder for flightd's Zenoh telemetry.",
    )
    ap.add_argument("--vehicle-id", default="drone1", help="vehicle id (default drone1)")
    ap.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint of the drone, e.g. tcp/192.168.1.20:7447 (repeatable; "
        "default tcp/127.0.0.1:7447 when no --listen is given)",
    )
    ap.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    ap.add_argument("--mode", choices=("peer", "client"), default="peer")
    ap.add_argument("--scouting", action="store_true", help="enable multicast/gossip scouting")
    ap.add_argument("--zenoh-config", metavar="FILE", help="zenoh JSON5 config (TLS, users)")
    ap.add_argument("--record", metavar="FILE.mcap", help="write a Foxglove-readable flight log")
    ap.add_argument("--plot", action="store_true", help="live polar plot of the scan (matplotlib)")
    ap.add_argument(
        "--foxglove",
        nargs="?",
        const="",
        metavar="[HOST:]PORT",
        help="serve the telemetry live to the Foxglove app as a Foxglove WebSocket server "
        "(default 127.0.0.1:8765; 0.0.0.0:8765 for other machines; pip install "
        "\"flightd[foxglove]\")",
    )
    ap.add_argument("--once", action="store_true", help="exit after the first sample")
    ap.add_argument("--duration", type=float, default=0.0, help="exit after S seconds")
    ap.add_argument("--no-dashboard", action="store_true", help="no live terminal dashboard")
    ap.add_argument("--json", action="store_true", help="last stdout line: a JSON summary")
    args = ap.parse_args(argv)
    if not args.connect and not args.listen:
        args.connect = ["tcp/127.0.0.1:7447"]
    if args.duration < 0 or not math.isfinite(args.duration):
        ap.error(f"--duration {args.duration}: must be a finite number >= 0")
    if args.record and not args.record.endswith(".mcap"):
        ap.error(f"--record {args.record!r}: the file name must end in .mcap")
    if args.foxglove is not None:
        from flightd.foxglove_live import DEFAULT_HOST, DEFAULT_PORT, parse_endpoint

        try:
            args.foxglove = parse_endpoint(args.foxglove or f"{DEFAULT_HOST}:{DEFAULT_PORT}")
        except ValueError as exc:
            ap.error(f"--foxglove {args.foxglove!r}: {exc}")
    return args


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``flightd-monitor``. Exit status: 0 ok, 1 runtime error, 2 bad usage."""
    args = _parse(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        tcfg = TelemetryConfig(
            vehicle_id=args.vehicle_id,
            mode=args.mode,
            listen=tuple(args.listen),
            connect=tuple(args.connect),
            scouting=args.scouting,
            config_file=args.zenoh_config,
        )
    except ValueError as exc:
        print(f"flightd-monitor: {exc}", file=sys.stderr)
        return 2
    fox = None
    if args.foxglove is not None:  # before zenoh: a missing extra or a busy port fails at once
        from flightd.foxglove_live import FoxgloveLive, FoxgloveLiveError

        try:
            fox = FoxgloveLive(*args.foxglove)
        except FoxgloveLiveError as exc:
            print(f"flightd-monitor: {exc}", file=sys.stderr)
            return 2
        print(f"flightd-monitor: Foxglove WebSocket server on {fox.url}", file=sys.stderr)
    try:
        import zenoh
    except ImportError as exc:
        if fox is not None:
            fox.close()
        print(f"flightd-monitor: zenoh is not installed ({exc})", file=sys.stderr)
        return 1

    samples: queue.Queue = queue.Queue(maxsize=10_000)
    prefix = f"flightd/{tcfg.vehicle_id}/"

    def on_sample(s: Any) -> None:
        with contextlib.suppress(queue.Full):
            samples.put_nowait(("data", str(s.key_expr), s.payload.to_bytes(), time.time_ns()))

    def on_alive(s: Any) -> None:
        with contextlib.suppress(queue.Full):
            samples.put_nowait(("alive", str(s.kind).rsplit(".", 1)[-1], b"", time.time_ns()))

    try:
        zcfg = zenoh.Config.from_file(args.zenoh_config) if args.zenoh_config else zenoh.Config()
        for key, value in zenoh_config_dict(tcfg).items():
            zcfg.insert_json5(key, json.dumps(value))
        session = zenoh.open(zcfg)
    except Exception as exc:
        if fox is not None:
            fox.close()
        print(f"flightd-monitor: cannot open zenoh session: {exc}", file=sys.stderr)
        return 1

    recorder = None
    if args.record:
        try:
            recorder = McapRecorder(args.record)
        except (ImportError, OSError) as exc:
            session.close()
            if fox is not None:
                fox.close()
            why = (f"--record needs mcap and rosbags ({exc})" if isinstance(exc, ImportError)
                   else f"cannot write {args.record}: {exc}")
            print(f"flightd-monitor: {why}", file=sys.stderr)
            return 1
    plot = None
    if args.plot:
        try:
            plot = PolarPlot()
        except Exception as exc:  # no matplotlib or no display: the dashboard still works
            print(f"flightd-monitor: --plot unavailable ({exc})", file=sys.stderr)

    st = MonitorState()
    dashboard = not args.no_dashboard and sys.stdout.isatty()
    if dashboard:
        try:
            import rich  # noqa: F401
        except ImportError:
            print("flightd-monitor: no dashboard (pip install rich)", file=sys.stderr)
            dashboard = False
    live = None
    rates: dict[str, float] = {}
    window: list[tuple[float, str]] = []
    t0 = time.monotonic()
    deadline = t0 + args.duration if args.duration > 0 else math.inf
    hinted = False
    try:
        session.declare_subscriber(prefix + "**", on_sample)
        session.liveliness().declare_subscriber(prefix + "alive", on_alive, history=True)
        if dashboard:
            from rich.live import Live

            live = Live(render_dashboard(st, tcfg.vehicle_id, rates), refresh_per_second=4)
            live.start()
        last_draw = 0.0
        while time.monotonic() < deadline:
            try:
                what, key, raw, recv_ns = samples.get(timeout=0.1)
            except queue.Empty:
                what = ""
            if what == "alive":
                st.alive = key == "PUT"
            elif what == "data":
                kind = key[len(prefix) :] if key.startswith(prefix) else key
                try:
                    env = decode_sample(raw)
                except ValueError:
                    st.bad_samples += 1
                    continue
                st.apply(kind, env)
                if recorder is not None:
                    recorder.write(kind, env, recv_ns)
                if fox is not None:
                    fox.write(kind, env, recv_ns)
                now = time.monotonic()
                window.append((now, kind))
                if args.once:
                    break
            now = time.monotonic()
            if not hinted and st.samples == 0 and now - t0 >= NO_SAMPLES_HINT_S:
                hinted = True
                print(no_samples_hint(tcfg), file=sys.stderr)
            if now - last_draw >= 0.25:
                last_draw = now
                window = [(t, k) for t, k in window if now - t <= 2.0]
                rates = {k: c / 2.0 for k, c in Counter(k for _, k in window).items()}
                if live is not None:
                    live.update(render_dashboard(st, tcfg.vehicle_id, rates))
                if plot is not None:
                    plot.update(st.last_scan)
    except KeyboardInterrupt:
        pass
    finally:
        if live is not None:
            live.stop()
        if recorder is not None:
            recorder.close()
        if fox is not None:
            fox.close()
        session.close()
    summary = {
        "samples": st.samples,
        "by_kind": dict(st.by_kind),
        "bad_samples": st.bad_samples,
        "alive": st.alive,
        "flight_mode": st.flight_mode,
        "safety_state": st.safety_state,
        "distance_m": round(st.distance_m, 3),
        "nearest_m": st.nearest_m if math.isfinite(st.nearest_m) else None,
        "recorded": str(recorder.path) if recorder else None,
        "recorded_counts": dict(recorder.counts) if recorder else None,
        "foxglove": fox.url if fox else None,
        "foxglove_counts": dict(fox.counts) if fox else None,
    }
    if st.samples == 0 and not hinted:
        print(no_samples_hint(tcfg), file=sys.stderr)
    if args.json:
        print(json.dumps(summary))
    elif not dashboard:
        print(f"flightd-monitor: {st.samples} samples {dict(st.by_kind)}")
    if args.once and st.samples == 0:
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
