"""The plots of the flight report (:mod:`flightd.report`), each an inline SVG string.

matplotlib is imported here only, when a page is drawn (the ``report`` extra); figures are
built on :class:`matplotlib.figure.Figure` directly (no pyplot, no global state), text is
drawn as paths so the page needs no font, and ids are salted so the same log gives the same
bytes.
"""

from __future__ import annotations

import io
import re
from typing import TYPE_CHECKING, Any

import numpy as np

from flightd.safety import SAFETY_KINDS, State

if TYPE_CHECKING:
    from flightd.compare import Comparison

# ``rep`` below is a :class:`flightd.report.FlightReport` (not imported: that module imports
# this one when it draws a page)
FlightReport = Any

#: supervisor state → band colour (the states of :class:`flightd.safety.State`)
STATE_COLOURS = {
    State.IDLE.value: "#d9d9d9", State.STANDBY.value: "#9ecae1",
    State.ENGAGING.value: "#c6dbef", State.ENGAGED.value: "#31a354",
    State.STOPPING.value: "#fd8d3c", State.HANDING_BACK.value: "#fdd0a2",
    State.LOCKED_OUT.value: "#de2d26",
}
_OTHER_STATE = "#bcbddc"
_WIDTH_IN = 10.0


def figures(rep: FlightReport, comparison: Comparison | None = None) -> list[tuple[str, str, str]]:
    """(name, title, svg) of every plot of the page, in page order."""
    import matplotlib
    from matplotlib.figure import Figure

    plots: list[tuple[str, str, Any]] = [
        ("map", "Track over the LiDAR map it built (world frame)", _map),
        ("obstacle", "Closest obstacle against time (/scan, nearest finite range)", _obstacle),
        ("velocity", "Commanded against measured velocity (body FLU)", _velocity),
        ("safety", "Safety timeline (supervisor states, events marked)", _safety),
        ("latency", "Revolution → setpoint latency (/command/sent)", _latency),
    ]
    if rep.poses.extras:
        plots.append(("vehicle", "Attitude and battery (/vehicle/state)", _vehicle))
    out = []
    with matplotlib.rc_context({"svg.fonttype": "path", "svg.hashsalt": "flightd-report",
                                "font.size": 9, "axes.grid": True, "grid.alpha": 0.3}):
        for name, title, draw in plots:
            fig = Figure(figsize=(_WIDTH_IN, 3.2), layout="constrained")
            draw(fig, rep, comparison)
            out.append((name, title, _svg(fig)))
    return out


def _svg(fig: Any) -> str:
    buf = io.StringIO()
    fig.savefig(buf, format="svg", metadata={"Date": None, "Creator": None})
    s = buf.getvalue()
    # the RDF metadata block says only "matplotlib, image": dropped, with the XML prolog
    return re.sub(r"<metadata>.*?</metadata>\s*", "", s[s.index("<svg"):], count=1, flags=re.S)


def _rel(rep: FlightReport, t: Any) -> Any:
    return np.asarray(t, dtype=np.float64) - rep.t_start


def _engaged_spans(ax: Any, rep: FlightReport) -> None:
    for i, g in enumerate(rep.engagements):
        end = g.t_end if g.t_end is not None else rep.t_end
        ax.axvspan(g.t_start - rep.t_start, end - rep.t_start, color="#31a354", alpha=0.08,
                   lw=0, label="engaged" if i == 0 else None)


def _no_data(ax: Any, what: str) -> None:
    ax.text(0.5, 0.5, f"no {what} in this file", ha="center", va="center",
            transform=ax.transAxes, color="#888")


# ---------------------------------------------------------------------------- the plots
def _map(fig: Any, rep: FlightReport, comparison: Comparison | None) -> None:
    fig.set_size_inches(_WIDTH_IN, 6.0)
    ax = fig.add_subplot()
    p = rep.poses
    pts, n_raw = rep.map_points()
    if len(pts):  # east right, north up (a map seen from above)
        ax.scatter(pts[:, 1], pts[:, 0], s=2.0, c="#333", marker="s", lw=0,
                   label=f"LiDAR returns ({len(pts)} cells of {rep.pcfg.range_max_m:g} m "
                         f"range, from {n_raw} points)")
    ok = np.isfinite(p.north) & np.isfinite(p.east)
    if ok.any():
        ax.plot(p.east[ok], p.north[ok], color="#3182bd", lw=1.0, label="position estimate")
        for i, g in enumerate(rep.engagements):
            end = g.t_end if g.t_end is not None else rep.t_end
            sel = ok & (p.t >= g.t_start) & (p.t <= end)
            ax.plot(p.east[sel], p.north[sel], color="#31a354", lw=2.2,
                    label="engaged" if i == 0 else None)
        ax.plot(p.east[ok][0], p.north[ok][0], "o", color="#3182bd", ms=6, label="start")
        ax.plot(p.east[ok][-1], p.north[ok][-1], "s", color="#3182bd", ms=6, label="end")
        for e in rep.events:
            if e.get("kind") not in SAFETY_KINDS:
                continue
            i = p.nearest(e["t"], np.inf)
            if i is not None:
                ax.plot(p.east[i], p.north[i], "x", color="#de2d26", ms=8, mew=2)
                ax.annotate(str(e["kind"]), (p.east[i], p.north[i]), xytext=(5, 5),
                            textcoords="offset points", color="#de2d26", fontsize=8)
    else:
        _no_data(ax, "position estimate")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=7)


def _obstacle(fig: Any, rep: FlightReport, comparison: Comparison | None) -> None:
    ax = fig.add_subplot()
    t, r = rep.closest_obstacle()
    _engaged_spans(ax, rep)
    if t.size:
        ax.plot(_rel(rep, t), r, color="#756bb1", lw=1.2, label="closest obstacle")
        i = int(np.argmin(r))
        ax.plot(_rel(rep, t[i]), r[i], "v", color="#de2d26",
                label=f"minimum {r[i]:.2f} m at {t[i] - rep.t_start:.1f} s")
        ax.set_ylim(0, max(1.0, float(r.max()) * 1.05))
        ax.legend(loc="upper right", fontsize=7)
    else:
        _no_data(ax, "/scan")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("range (m)")


def _velocity(fig: Any, rep: FlightReport, comparison: Comparison | None) -> None:
    fig.set_size_inches(_WIDTH_IN, 4.8)
    axes = fig.subplots(2, 1, sharex=True)
    tc, fc, lc = rep.commands()
    tm, fm, lm = rep.poses.body_velocity()
    span = max(rep.t_end - rep.t_start, 1e-3)
    for k, (ax, name, cmd, meas) in enumerate(zip(axes, ("forward", "left"), (fc, lc), (fm, lm))):
        _engaged_spans(ax, rep)
        if tc.size:
            ax.step(_rel(rep, tc), cmd, where="post", color="#e6550d", lw=1.2,
                    label="commanded (/command/sent)")
        if tm.size:
            ax.plot(_rel(rep, tm), meas, color="#3182bd", lw=1.0,
                    label="measured (vehicle NED velocity → body)")
        if comparison is not None and comparison.t:
            ct = _rel(rep, comparison.t)
            ax.plot(ct, [v[k] for v in comparison.recorded], color="#636363", lw=0.8, ls=":",
                    label="recorded policy output")
            ax.plot(ct, [v[k] for v in comparison.replayed], color="#7b3294", lw=1.2, ls="--",
                    label=f"{comparison.policy} (open loop)")
            for j, (a, b, dv) in enumerate(comparison.segments):
                ax.axvspan(a - rep.t_start, b - rep.t_start, color="#c2a5cf", alpha=0.45, lw=0,
                           label=(f"differs by > {comparison.threshold_m_s:g} m/s"
                                  if j == 0 else None))
                if k == 0 and b - a >= 0.03 * span:  # a label only where it fits
                    ax.annotate(f"{dv:.2f}", (a - rep.t_start, 1.0),
                                xycoords=("data", "axes fraction"), xytext=(1, -9),
                                textcoords="offset points", fontsize=6, color="#7b3294")
        if not (tc.size or tm.size):
            _no_data(ax, "commands or velocity")
        ax.set_ylabel(f"{name} (m/s)")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside upper center", ncol=5,
               fontsize=7)
    axes[1].set_xlabel("time (s)")


def _safety(fig: Any, rep: FlightReport, comparison: Comparison | None) -> None:
    fig.set_size_inches(_WIDTH_IN, 2.6)
    ax = fig.add_subplot()
    bands = rep.state_bands()
    seen: set[str] = set()
    for a, b, s in bands:
        ax.broken_barh([(a - rep.t_start, max(b - a, 1e-3))], (0, 1),
                       color=STATE_COLOURS.get(s, _OTHER_STATE),
                       label=s.replace("_", " ") if s not in seen else None)
        seen.add(s)
    span = max(rep.t_end - rep.t_start, 1e-3)
    level, last_x = 0, -np.inf
    for e in rep.events:
        x = e["t"] - rep.t_start
        safety = e.get("kind") in SAFETY_KINDS
        ax.axvline(x, color="#de2d26" if safety else "#444", lw=1.4 if safety else 0.7,
                   ls="-" if safety else ":")
        level = level + 1 if x - last_x < 0.06 * span else 0  # labels of close events stack
        last_x = x
        ax.text(x, 1.04 + 0.28 * (level % 3), str(e.get("kind", "")), fontsize=7,
                color="#de2d26" if safety else "#444", ha="left", va="bottom")
    if not bands:
        _no_data(ax, "supervisor state")
    ax.set_ylim(0, 1.95)
    ax.set_yticks([])
    ax.set_xlim(0, max(rep.t_end - rep.t_start, 0.1))
    ax.set_xlabel("time (s)")
    if seen:
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.35), ncol=len(seen), fontsize=7)


def _latency(fig: Any, rep: FlightReport, comparison: Comparison | None) -> None:
    fig.set_size_inches(_WIDTH_IN, 2.8)
    ax = fig.add_subplot()
    lat = rep.latencies_ms()
    if lat.size:
        ax.hist(lat, bins=min(60, max(10, lat.size // 10)), color="#6baed6",
                edgecolor="#3182bd", lw=0.5)
        for q, ls in ((50, "-"), (99, "--")):
            v = float(np.percentile(lat, q))
            ax.axvline(v, color="#de2d26", ls=ls, lw=1, label=f"p{q} {v:.2f} ms")
        ax.legend(loc="upper right", fontsize=7)
    else:
        _no_data(ax, "command latency")
    ax.set_xlabel("latency (ms)")
    ax.set_ylabel("setpoints")


def _vehicle(fig: Any, rep: FlightReport, comparison: Comparison | None) -> None:
    p = rep.poses
    t = _rel(rep, p.t)
    att = [k for k in ("roll_deg", "pitch_deg") if k in p.extras]
    bat = [k for k in ("battery_v", "battery_remaining") if k in p.extras]
    axes = fig.subplots(1, int(bool(att)) + int(bool(bat)), squeeze=False)[0]
    if att:
        ax = axes[0]
        for k, colour in zip(att, ("#e6550d", "#3182bd")):
            ax.plot(t, p.extras[k], color=colour, lw=0.9, label=k.replace("_deg", " (°)"))
        ax.set_xlabel("time (s)")
        ax.set_ylabel("attitude (°)")
        ax.legend(loc="upper right", fontsize=7)
    if bat:
        ax = axes[-1]
        first = ax
        for k in bat:
            if k == "battery_remaining" and "battery_v" in bat:
                ax = first.twinx()
                ax.grid(False)
            pct = k == "battery_remaining"
            ax.plot(t, p.extras[k] * (100.0 if pct else 1.0),
                    color="#756bb1" if pct else "#31a354", lw=1.2, ls="--" if pct else "-",
                    label="remaining (%)" if pct else "voltage (V)")
            ax.set_ylabel("battery remaining (%)" if pct else "battery (V)")
            ax.legend(loc="upper right" if pct else "lower left", fontsize=7)
        first.set_xlabel("time (s)")
