"""``flightd report FLIGHT.mcap`` — one flight log (:mod:`flightd.flightlog`) → one HTML page.

The page is self-contained: the plots are inline SVG drawn by matplotlib (the ``report``
extra, imported only here and in :mod:`flightd.report_plots`), with no network, scripts,
external style sheets or fonts. This module derives every figure of the page from the
log — the outcome, distances, the map points in the world frame, the series of the plots —
with pure functions; :mod:`flightd.report_plots` draws them.

Times are the daemon's clock (``t`` of each payload); a payload without one (a
``foxglove.LaserScan`` need not carry it) takes its MCAP log time moved back onto that clock.
"""

from __future__ import annotations

import argparse
import html
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from flightd import flightlog, frames
from flightd.control import to_engage_frame
from flightd.perception import PerceptionConfig, in_sectors
from flightd.safety import SAFETY_KINDS

if TYPE_CHECKING:
    from flightd.compare import Comparison

EXTRA = "report"  # the pip extra that brings matplotlib and mcap
MAP_CELL_M = 0.1  # map points are decimated to one per cell of this size
MAP_MAX_POINTS = 4000  # and at most this many (the most often hit cells), to keep the SVG small
POSE_MAX_AGE_S = 0.5  # a revolution further than this from any pose estimate is not mapped


class ReportError(ValueError):
    """A flight log the report cannot be made of, or a missing dependency: one line."""


# ---------------------------------------------------------------------------- time
def clock_offset_s(log: flightlog.FlightLog) -> float:
    """MCAP log time (s) less the daemon clock ``t``: the median over payloads with a ``t``."""
    d = [m.log_time_ns * 1e-9 - m.data["t"] for m in log.messages
         if isinstance(m.data.get("t"), (int, float))]
    return float(np.median(d)) if d else 0.0


def msg_time(m: flightlog.Message, offset_s: float) -> float:
    t = m.data.get("t")
    return float(t) if isinstance(t, (int, float)) else m.log_time_ns * 1e-9 - offset_s


def _num(x: Any) -> float:
    """A JSON number, or NaN for null / missing / not a number."""
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else math.nan


# ---------------------------------------------------------------------------- the recorded config
def recorded_perception(log: flightlog.FlightLog) -> tuple[PerceptionConfig, str]:
    """The LiDAR mounting and ranges the flight was flown with, and where they came from: the
    recorded config as :mod:`flightd.compare` reads it; the defaults where there is none or it
    cannot be read (the page is still drawn, and says so)."""
    from flightd.compare import CompareError
    from flightd.compare import recorded_perception as flown_with

    if not log.metadata.get(flightlog.META_CONFIG):
        return PerceptionConfig(), "defaults: no config recorded"
    try:
        return flown_with(log), "recorded config"
    except CompareError as e:
        return PerceptionConfig(), f"defaults: {e}"


# ---------------------------------------------------------------------------- series
@dataclass
class Poses:
    """The vehicle's pose and velocity estimates (``/vehicle/state``), sorted by time."""

    t: np.ndarray
    north: np.ndarray
    east: np.ndarray
    yaw_deg: np.ndarray
    vn: np.ndarray
    ve: np.ndarray
    in_air: np.ndarray
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # roll_deg, battery_v, ...

    EXTRA_FIELDS = ("roll_deg", "pitch_deg", "battery_v", "battery_remaining")

    @classmethod
    def of(cls, log: flightlog.FlightLog, offset_s: float) -> Poses:
        ms = sorted(log.topic("/vehicle/state"), key=lambda m: msg_time(m, offset_s))
        col = {k: np.array([_num(m.data.get(k)) for m in ms]) for k in
               ("north_m", "east_m", "yaw_deg", "vn", "ve")}
        extras = {k: np.array([_num(m.data.get(k)) for m in ms]) for k in cls.EXTRA_FIELDS}
        return cls(np.array([msg_time(m, offset_s) for m in ms]), col["north_m"], col["east_m"],
                   col["yaw_deg"], col["vn"], col["ve"],
                   np.array([m.data.get("in_air") is True for m in ms], dtype=bool),
                   {k: v for k, v in extras.items() if np.isfinite(v).any()})

    def known(self) -> np.ndarray:
        """Where position and heading are finite."""
        return np.isfinite(self.north) & np.isfinite(self.east) & np.isfinite(self.yaw_deg)

    def nearest(self, t: float, max_age_s: float = POSE_MAX_AGE_S) -> int | None:
        """Index of the known pose nearest in time to ``t`` (None: none within ``max_age_s``)."""
        idx = np.flatnonzero(self.known())
        if not idx.size:
            return None
        ts = self.t[idx]
        j = int(np.searchsorted(ts, t))
        cands = [c for c in (j - 1, j) if 0 <= c < len(ts)]
        best = min(cands, key=lambda c: abs(ts[c] - t))
        return int(idx[best]) if abs(ts[best] - t) <= max_age_s else None

    def path_length_m(self) -> float:
        ok = np.isfinite(self.north) & np.isfinite(self.east)
        n, e = self.north[ok], self.east[ok]
        return float(np.hypot(np.diff(n), np.diff(e)).sum()) if n.size > 1 else 0.0

    def body_velocity(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t, forward, left) of the measured velocity, NED turned into body FLU by the yaw."""
        ok = np.isfinite(self.vn) & np.isfinite(self.ve) & np.isfinite(self.yaw_deg)
        fl = [frames.ned_velocity_to_body_flu(a, b, y)
              for a, b, y in zip(self.vn[ok], self.ve[ok], self.yaw_deg[ok])]
        arr = np.array(fl).reshape(-1, 2)
        return self.t[ok], arr[:, 0], arr[:, 1]


def scan_to_world(angle_cw_deg: Sequence[float], distance_m: Sequence[float], north: float,
                  east: float, yaw_deg: float, pcfg: PerceptionConfig) -> np.ndarray:
    """One RPLIDAR revolution at pose (north, east, yaw) → ``(k, 2)`` world (north, east)
    points of its valid returns: in range, outside the blanked sectors."""
    d = np.asarray(distance_m, dtype=np.float64)
    a = np.asarray(angle_cw_deg, dtype=np.float64)
    if a.shape != d.shape:
        return np.empty((0, 2))
    body = np.asarray(frames.lidar_cw_to_body_ccw_deg(a, pcfg.mount_yaw_deg, pcfg.upside_down))
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d) & (d >= max(pcfg.range_min_m, 1e-9)) & (d <= pcfg.range_max_m)
    if pcfg.blanked_sectors_deg:
        ok &= ~in_sectors(body, pcfg.blanked_sectors_deg)
    th = np.deg2rad(body[ok])
    x, y = d[ok] * np.cos(th), d[ok] * np.sin(th)  # body FLU
    # the body → NED rotation is the velocity one, applied to the two body unit vectors
    fwd = frames.body_flu_to_ned_velocity(1.0, 0.0, yaw_deg)
    left = frames.body_flu_to_ned_velocity(0.0, 1.0, yaw_deg)
    return np.column_stack([north + x * fwd[0] + y * left[0], east + x * fwd[1] + y * left[1]])


def map_points(log: flightlog.FlightLog, poses: Poses, pcfg: PerceptionConfig,
               offset_s: float) -> tuple[np.ndarray, int]:
    """Decimated world (north, east) map points of every revolution with a pose near in time,
    and the number of raw points they stand for."""
    pts = []
    for m in log.topic("/lidar/revolution"):
        i = poses.nearest(msg_time(m, offset_s))
        if i is None:
            continue
        try:
            a, d, _ = flightlog.revolution_arrays(m.data)
        except (KeyError, TypeError, ValueError):
            continue
        pts.append(scan_to_world(a, d, poses.north[i], poses.east[i], poses.yaw_deg[i], pcfg))
    if not pts:
        return np.empty((0, 2)), 0
    allp = np.concatenate(pts)
    return decimate(allp), len(allp)


def decimate(points: np.ndarray, cell_m: float = MAP_CELL_M,
             max_points: int = MAP_MAX_POINTS) -> np.ndarray:
    """One point (the cell centre) per occupied ``cell_m`` cell, the most often hit first."""
    if not len(points):
        return points
    cells, counts = np.unique(np.floor(points / cell_m).astype(np.int64), axis=0,
                              return_counts=True)
    keep = np.argsort(-counts, kind="stable")[:max_points]
    return (cells[keep] + 0.5) * cell_m


def closest_obstacle(log: flightlog.FlightLog, offset_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(t, nearest finite range) of each ``/scan``."""
    ts, rs = [], []
    for m in log.topic("/scan"):
        r = [x for x in (_num(v) for v in m.data.get("ranges") or []) if math.isfinite(x)]
        if r:
            ts.append(msg_time(m, offset_s))
            rs.append(min(r))
    return np.array(ts), np.array(rs)


def commands(log: flightlog.FlightLog, offset_s: float,
             topic: str = "/command/sent") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ms = log.topic(topic)
    return (np.array([msg_time(m, offset_s) for m in ms]),
            np.array([_num(m.data.get("forward")) for m in ms]),
            np.array([_num(m.data.get("left")) for m in ms]))


def latencies_ms(log: flightlog.FlightLog) -> np.ndarray:
    v = np.array([_num(m.data.get("latency_ms")) for m in log.topic("/command/sent")])
    return v[np.isfinite(v)]


def state_bands(log: flightlog.FlightLog, offset_s: float, events: list[dict[str, Any]],
                t_end: float) -> list[tuple[float, float, str]]:
    """(start, end, supervisor state) runs from ``/safety/state``, or from the events'
    ``to`` states where the file has no state messages."""
    pts = sorted((msg_time(m, offset_s), str(m.data.get("state")))
                 for m in log.topic("/safety/state"))
    if not pts:
        pts = [(e["t"], str(e.get("to"))) for e in events]
    bands: list[tuple[float, float, str]] = []
    for t, s in pts:
        if bands and bands[-1][2] == s:
            continue
        if bands:
            bands[-1] = (bands[-1][0], t, bands[-1][2])
        bands.append((t, t_end, s))
    return bands


# ---------------------------------------------------------------------------- the outcome
#: how an engagement's end reads, by the kind of the event that ended it
_END_WORDS = {
    "goal_reached": "goal reached",
    "rc_override": "pilot took over",
    "landed": "landed while engaged",
    "link_lost": "stopped by safety: vehicle link lost",
}


@dataclass
class Engagement:
    t_start: float
    t_end: float | None = None  # None: the file ends while engaged
    end_kind: str = ""
    end_reason: str = ""
    distance_m: float = math.nan  # along the engage heading, at the end

    @property
    def outcome(self) -> str:
        if not self.end_kind:
            return "ended while engaged"
        if self.end_kind in _END_WORDS:
            return _END_WORDS[self.end_kind]
        if self.end_kind in SAFETY_KINDS:
            return f"stopped by safety: {self.end_kind.replace('_', ' ')}"
        return f"ended by {self.end_kind.replace('_', ' ')}"


def safety_events(log: flightlog.FlightLog, offset_s: float) -> list[dict[str, Any]]:
    ev = [{**m.data, "t": msg_time(m, offset_s)} for m in log.topic("/safety/event")]
    return sorted(ev, key=lambda e: e["t"])


def engagements(events: list[dict[str, Any]]) -> list[Engagement]:
    """Each ``engaged`` event starts one; the first later event out of ``engaged`` ends it."""
    out: list[Engagement] = []
    for e in events:
        kind = str(e.get("kind", ""))
        if kind == "engaged" and e.get("to") == "engaged":
            out.append(Engagement(e["t"]))
        elif out and out[-1].t_end is None and e.get("from") == "engaged" \
                and e.get("to") != "engaged":
            out[-1].t_end, out[-1].end_kind = e["t"], kind
            out[-1].end_reason = str(e.get("reason", ""))
    return out


def outcome(engs: list[Engagement], final_state: str | None, truncated: bool) -> str:
    """The flight's outcome: how its last engagement ended."""
    if not engs:
        return f"never engaged (final state {final_state or 'unknown'})"
    last = engs[-1]
    words = last.outcome
    if not last.end_kind and truncated:
        words = "file cut short while engaged"
    elif not last.end_kind and final_state and final_state != "engaged":
        words = f"ended while {final_state.replace('_', ' ')}"
    return words if len(engs) == 1 else f"{words} (engagement {len(engs)} of {len(engs)})"


def engagement_distances(engs: list[Engagement], poses: Poses) -> None:
    """Fill each engagement's distance along its engage heading (the supervisor's goal
    measure), from the pose at its start to the pose at its end."""
    for g in engs:
        i0 = poses.nearest(g.t_start)
        i1 = poses.nearest(g.t_end if g.t_end is not None else math.inf, math.inf)
        if i0 is None or i1 is None:
            continue
        g.distance_m = to_engage_frame(poses.north[i1], poses.east[i1],
                                       (poses.north[i0], poses.east[i0]), poses.yaw_deg[i0])[0]


# ---------------------------------------------------------------------------- the whole report
@dataclass
class FlightReport:
    """Everything the page shows, derived from one flight log."""

    log: flightlog.FlightLog
    offset_s: float
    poses: Poses
    pcfg: PerceptionConfig
    mounting_source: str
    events: list[dict[str, Any]]
    engagements: list[Engagement]
    final_state: str | None
    t_start: float
    t_end: float

    @classmethod
    def of(cls, log: flightlog.FlightLog) -> FlightReport:
        off = clock_offset_s(log)
        times = [msg_time(m, off) for m in log.messages]
        if not times:
            raise ReportError(f"{log.path}: the flight log holds no messages")
        poses = Poses.of(log, off)
        pcfg, source = recorded_perception(log)
        events = safety_events(log, off)
        states = sorted(((msg_time(m, off), m.data.get("state"))
                         for m in log.topic("/safety/state")), key=lambda x: x[0])
        final = (str(states[-1][1]) if states else
                 str(events[-1].get("to")) if events else None)
        engs = engagements(events)
        engagement_distances(engs, poses)
        return cls(log, off, poses, pcfg, source, events, engs, final, min(times), max(times))

    def map_points(self) -> tuple[np.ndarray, int]:
        return map_points(self.log, self.poses, self.pcfg, self.offset_s)

    def closest_obstacle(self) -> tuple[np.ndarray, np.ndarray]:
        return closest_obstacle(self.log, self.offset_s)

    def commands(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return commands(self.log, self.offset_s)

    def latencies_ms(self) -> np.ndarray:
        return latencies_ms(self.log)

    def state_bands(self) -> list[tuple[float, float, str]]:
        return state_bands(self.log, self.offset_s, self.events, self.t_end)

    def summary(self) -> dict[str, Any]:
        """The summary box, as label → value (numbers already worded with their units)."""
        engs = self.engagements
        p = self.poses
        air = p.t[p.in_air]
        overrides = sum(1 for e in self.events if e.get("kind") == "rc_override")
        n_safety = sum(1 for e in self.events if e.get("kind") in SAFETY_KINDS)
        dist = [g.distance_m for g in engs if math.isfinite(g.distance_m)]
        engaged_s = sum((g.t_end if g.t_end is not None else self.t_end) - g.t_start
                        for g in engs)
        pol = self.log.metadata.get(flightlog.META_POLICY, {})
        lat = latencies_ms(self.log)
        out: dict[str, Any] = {
            "outcome": outcome(engs, self.final_state, self.log.truncated),
            "distance along the engage heading": (
                f"{dist[-1]:.1f} m (last engagement)"
                + (f"; {sum(dist):.1f} m over all {len(dist)}" if len(dist) > 1 else "")
                if dist else "— (never engaged)"),
            "path length of the position estimate": f"{p.path_length_m():.1f} m",
            "flight time": (f"{air[-1] - air[0]:.1f} s in the air" if air.size > 1 else
                            "— (never in the air)")
            + f"; recording {self.t_end - self.t_start:.1f} s",
            "engagements": f"{len(engs)} ({engaged_s:.1f} s engaged)",
            "overrides (RC)": str(overrides),
            "safety events": str(n_safety),
            "commands sent": (f"{len(self.log.topic('/command/sent'))}"
                              + (f"; latency p50 {np.percentile(lat, 50):.2f} ms, "
                                 f"p99 {np.percentile(lat, 99):.2f} ms" if lat.size else "")),
            # the file name: the page travels, the drone's directory layout does not matter
            "policy": Path(pol["path"]).name if pol.get("path") else "— (not recorded)",
            "policy sha256": pol.get("sha256", "— (not recorded)"),
            "LiDAR mounting": (f"yaw {self.pcfg.mount_yaw_deg:g}°, "
                               f"{'upside down' if self.pcfg.upside_down else 'upright'} "
                               f"({self.mounting_source})"),
            "file": (f"{self.log.path.name}: TRUNCATED — cut short, read up to its last "
                     "complete chunk" if self.log.truncated else f"{self.log.path.name}: complete"),
        }
        for k, label, scale, unit in (("battery_v", "battery voltage", 1.0, " V"),
                                      ("battery_remaining", "battery remaining", 100.0, " %")):
            v = p.extras.get(k)
            if v is not None:
                f = v[np.isfinite(v)] * scale
                out[label] = f"{f[0]:.2f}{unit} → {f[-1]:.2f}{unit}"
        return out


def render_html(rep: FlightReport, comparison: Comparison | None = None) -> str:
    """The page: the summary box, then each plot as inline SVG."""
    try:
        import matplotlib  # noqa: F401 - the optional dependency, checked before drawing
    except ImportError:
        raise ReportError(f"drawing the report needs matplotlib: pip install 'flightd[{EXTRA}]'"
                          ) from None
    from flightd import report_plots

    figs = report_plots.figures(rep, comparison)
    rows = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(str(v))}</td></tr>"
                   for k, v in rep.summary().items())
    if comparison is not None:
        rows += (f"<tr><th>compared with {html.escape(comparison.policy)}</th>"
                 f"<td>{html.escape(comparison_words(comparison.summary()))}</td></tr>")
    ev_rows = "".join(
        f"<tr class=\"{'safety' if e.get('kind') in SAFETY_KINDS else ''}\">"
        f"<td>{e['t'] - rep.t_start:.2f}</td><td>{html.escape(str(e.get('kind', '')))}</td>"
        f"<td>{html.escape(str(e.get('from', '')))} → {html.escape(str(e.get('to', '')))}</td>"
        f"<td>{html.escape(str(e.get('reason', '')))}</td></tr>" for e in rep.events)
    sections = "".join(
        f'<section class="plot" id="plot-{name}" data-plot="{name}"><h2>{html.escape(title)}'
        f"</h2>{svg}</section>" for name, title, svg in figs)
    trunc = ('<p class="warn">This file was cut short (no footer): the report shows what was '
             "recorded up to its last complete chunk.</p>" if rep.log.truncated else "")
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<title>flightd flight report — {html.escape(rep.log.path.name)}</title>"
        f"<style>{_CSS}</style></head><body>"
        f"<h1>Flight report: {html.escape(rep.log.path.name)}</h1>{trunc}"
        f'<table class="summary" id="summary">{rows}</table>{sections}'
        '<section id="events"><h2>Safety events</h2><table class="events"><tr><th>t (s)</th>'
        f"<th>kind</th><th>state</th><th>reason</th></tr>{ev_rows}</table></section>"
        "</body></html>\n")


def comparison_words(s: dict[str, Any]) -> str:
    """A :meth:`flightd.compare.Comparison.summary` in one sentence."""
    def ms(key: str) -> str:
        v = s.get(key)
        return f"{v:.2f}" if isinstance(v, (int, float)) else "—"

    words = (f"{s.get('n_differ', '?')} of {s.get('n', '?')} revolutions differ by more than "
             f"{s.get('threshold_m_s', '?')} m/s, in {s.get('segments', '?')} segments; "
             f"|Δv| mean {ms('mean_dv_m_s')}, p95 {ms('p95_dv_m_s')}, max {ms('max_dv_m_s')} m/s "
             "(open loop)")
    for key, what in (("skipped", "revolutions the recorded policy did not act on"),
                      ("failed", "revolutions the other policy could not act on"),
                      ("rebuilt_differs", "revolutions whose rebuilt observation is not the "
                                          "recorded one")):
        if s.get(key):
            words += f"; {s[key]} {what}"
    return words


_CSS = (
    "body{font-family:sans-serif;margin:1.5em;max-width:1100px;color:#222}"
    "h1{font-size:1.4em}h2{font-size:1.1em;margin:1.2em 0 .3em}"
    "table{border-collapse:collapse}th,td{padding:2px 10px;text-align:left;vertical-align:top}"
    ".summary{border:1px solid #888;background:#f6f6f6}.summary th{white-space:nowrap}"
    ".events td,.events th{border-bottom:1px solid #ddd;font-size:.9em}.events .safety{color:#b00}"
    ".warn{background:#fee;border:1px solid #c00;padding:.4em}"
    "section.plot svg{width:100%;height:auto;max-width:1000px;display:block}")


def read(flight: str | Path) -> flightlog.FlightLog:
    """:func:`flightd.flightlog.read_flight`, its errors as :class:`ReportError`."""
    try:
        return flightlog.read_flight(flight)
    except ImportError as e:
        raise ReportError(f"reading a flight log needs {e.name}: pip install 'flightd[{EXTRA}]'")\
            from None
    except flightlog.FlightLogError as e:
        raise ReportError(str(e)) from None


def write_report(flight: str | Path, out: str | Path | None = None,
                 comparison: Comparison | None = None) -> Path:
    """Read ``flight`` and write its page to ``out`` (default: beside it, ``.html``)."""
    src = Path(flight)
    dst = Path(out) if out is not None else src.with_suffix(".html")
    page = render_html(FlightReport.of(read(src)), comparison)
    dst.write_text(page, encoding="utf-8")
    return dst


# ---------------------------------------------------------------------------- command line
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="flightd report",
                                 description="A flight log (MCAP) → one self-contained HTML page.")
    ap.add_argument("flight", type=Path, help="the flight log (.mcap)")
    ap.add_argument("--out", "-o", type=Path, help="the page (default: FLIGHT.html beside it)")
    ap.add_argument("--policy", type=Path, metavar="OTHER.onnx",
                    help="overlay another policy's commands on this flight, open loop "
                         "(flightd.compare), and mark where they differ")
    args = ap.parse_args(argv)
    try:
        comparison = None if args.policy is None else _compare(args.flight, args.policy)
        out = write_report(args.flight, args.out, comparison)
    except ReportError as e:
        print(f"flightd report: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"flightd report: {e.filename or args.out}: {e.strerror}", file=sys.stderr)
        return 2
    except Exception as e:  # last resort: still one line, with the type for bug reports
        print(f"flightd report: internal error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    print(out)
    return 0


def _compare(flight: Path, policy: Path) -> Comparison:
    from flightd.compare import CompareError, compare_flight

    try:
        return compare_flight(read(flight), policy)
    except CompareError as e:
        raise ReportError(str(e)) from None
