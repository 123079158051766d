"""PX4's velocity response to flightd's commands as a model: the experiments, the model's
simulation, its fits, per-experiment metrics, the traces' file and the result table.

The response ``y`` to the command ``u`` (held from each send),
``dy/dt = clip((u(t − delay) − y)/tau, ±max_acc)``, fitted as lag only, lag + delay, and lag
+ delay + acceleration limit (a limit the fit never reaches, or that explains < 5 % of the
error, is reported as null), and a two-lag model (a fast and a slow lag in parallel, the
shape of a PI velocity loop against drag), each with its RMS error — per axis over all its
experiments and per axis and magnitude, for the truth and for the estimate. The model runs
from the first experiment on, so each experiment's leftover motion carries into the next.
Measured directly per experiment: overshoot (peak of the hold over its steady value), the
overshoot past 0 after the stop, the gain, the peak acceleration, the true track's angle
from the command; and the command → vehicle link latency. :func:`compare` sets one run's true
response against another's (truth and estimate), experiment by experiment.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flightd.control import lag_alpha

AXES = ("forward", "left")
MODELS = ("lag", "lag+delay", "lag+delay+acc", "2lag+delay")
_FIT_DT = 0.01  # s, the model's integration step


# --------------------------------------------------------------------------- experiments
@dataclass(frozen=True)
class Experiment:
    """A desired velocity along ``axis``: 0 for ``lead_s``, up to ``magnitude`` (a step, or a
    ramp at ``ramp_acc``), held ``hold_s`` once the limited command is there, then a step to 0
    and ``settle_s`` of 0."""

    axis: str
    shape: str
    magnitude: float
    hold_s: float = 3.0
    lead_s: float = 0.2
    settle_s: float = 1.5
    ramp_acc: float = 0.3
    max_acc: float = 0.6

    @property
    def name(self) -> str:
        return f"{self.axis}-{self.shape}-{self.magnitude:g}"

    def rise_s(self) -> float:
        """Time the (limited) command takes to reach the magnitude."""
        if self.shape == "raw":
            return 0.0
        acc = min(self.ramp_acc, self.max_acc) if self.shape == "ramp" else self.max_acc
        return self.magnitude / acc

    def fall_s(self) -> float:
        return 0.0 if self.shape == "raw" else self.magnitude / self.max_acc

    def duration_s(self) -> float:
        return self.lead_s + self.rise_s() + self.hold_s + self.fall_s() + self.settle_s

    def desired(self, t: float) -> float:
        """The desired speed along the axis ``t`` s after the experiment's start."""
        t -= self.lead_s
        if t < 0 or t >= self.rise_s() + self.hold_s:
            return 0.0
        return min(self.magnitude, self.ramp_acc * t) if self.shape == "ramp" else self.magnitude


def plan(axes: Sequence[str], shapes: Sequence[str], magnitudes: Sequence[float],
         raw_magnitudes: Sequence[float], **kw: float) -> list[Experiment]:
    out = [Experiment(a, s, m, **kw) for a in axes for s in shapes if s != "raw"
           for m in magnitudes]
    out += [Experiment(a, "raw", m, **kw) for a in axes for m in raw_magnitudes]
    return out


# --------------------------------------------------------------------------- the model
def shifted_hold_average(t_cmd: np.ndarray, u_cmd: np.ndarray, grid: np.ndarray,
                         delay: float) -> np.ndarray:
    """Mean of the zero-order-held command, delayed by ``delay``, over each grid interval
    ``[grid[k], grid[k+1])`` (the command before the first send is the first command). Exact,
    so a fit sees the delay continuously rather than in grid steps."""
    t_cmd = np.asarray(t_cmd, float)
    u_cmd = np.asarray(u_cmd, float)
    cum = np.concatenate([[0.0], np.cumsum(u_cmd[:-1] * np.diff(t_cmd))])

    def integral(q: np.ndarray) -> np.ndarray:
        i = np.clip(np.searchsorted(t_cmd, q, side="right") - 1, 0, len(t_cmd) - 1)
        return cum[i] + u_cmd[i] * (q - t_cmd[i])

    q = grid - delay
    return np.diff(integral(q)) / np.diff(grid)


def simulate(t_cmd: np.ndarray, u_cmd: np.ndarray, t_out: np.ndarray, *, delay: float,
             tau: float, max_acc: float | None = None, slow_tau: float | None = None,
             slow_frac: float = 0.0, y0: float = 0.0, t_start: float | None = None,
             dt: float = _FIT_DT) -> np.ndarray:
    """The model's response at ``t_out``, from ``y0`` at ``t_start`` (default ``t_out[0]``):
    ``dy/dt = clip((u(t − delay) − y)/tau, ±max_acc)`` (``max_acc`` None: no limit); with
    ``slow_tau``, the sum of two such lags (no limit), ``slow_frac`` of it through the slow one
    — what a PI velocity loop against linear drag looks like."""
    t_out = np.asarray(t_out, float)
    t0 = float(t_out[0]) if t_start is None else float(t_start)
    n = max(2, math.ceil((t_out[-1] - t0) / dt) + 2)
    grid = t0 + dt * np.arange(n + 1)
    u = shifted_hold_average(t_cmd, u_cmd, grid, delay)

    def lag(tau_: float) -> np.ndarray:
        from scipy.signal import lfilter

        a = lag_alpha(dt, tau_)
        z, _ = lfilter([a], [1.0, -(1.0 - a)], u, zi=[(1.0 - a) * y0])
        return np.concatenate([[y0], z])

    if slow_tau is not None:
        y = (1.0 - slow_frac) * lag(tau) + slow_frac * lag(slow_tau)
    elif max_acc is None or not math.isfinite(max_acc):
        y = lag(tau)
    else:
        a = lag_alpha(dt, tau)
        lim = max_acc * dt
        y = np.empty(n + 1)
        v = y[0] = y0
        for k, uk in enumerate(u.tolist()):
            dv = a * (uk - v)
            v += lim if dv > lim else (-lim if dv < -lim else dv)
            y[k + 1] = v
    return np.interp(t_out, grid, y)


@dataclass
class Segment:
    """A command along one axis and the response measured at ``t`` (the samples a fit
    compares); the model starts from ``y_start`` at ``t_start`` (default: the first samples).
    Starting it at the beginning of a run carries each experiment's state into the next."""

    t_cmd: np.ndarray
    u_cmd: np.ndarray
    t: np.ndarray
    y: np.ndarray
    t_start: float | None = None
    y_start: float | None = None

    def start(self) -> tuple[float, float]:
        t0 = float(self.t[0]) if self.t_start is None else self.t_start
        y0 = (float(np.mean(self.y[: max(1, min(5, len(self.y)))])) if self.y_start is None
              else self.y_start)
        return t0, y0


def _residuals(segs: Sequence[Segment], **p) -> np.ndarray:
    out = []
    for s in segs:
        t0, y0 = s.start()
        out.append(simulate(s.t_cmd, s.u_cmd, s.t, y0=y0, t_start=t0, **p) - s.y)
    return np.concatenate(out)


def _peak_model_acc(segs: Sequence[Segment], delay: float, tau: float) -> float:
    peak = 0.0
    for s in segs:
        t0, y0 = s.start()
        t = np.arange(s.t[0], s.t[-1], _FIT_DT)
        if len(t) >= 3:
            y = simulate(s.t_cmd, s.u_cmd, t, delay=delay, tau=tau, y0=y0, t_start=t0)
            peak = max(peak, float(np.max(np.abs(np.diff(y))) / _FIT_DT))
    return peak


def _ls(segs: Sequence[Segment], names: Sequence[str], x0: Sequence[float],
        lo: Sequence[float], hi: Sequence[float], **fixed) -> tuple[float, dict]:
    from scipy.optimize import least_squares

    x0 = np.clip(np.asarray(x0, float), np.asarray(lo) + 1e-9, np.asarray(hi) - 1e-9)
    r = least_squares(lambda x: _residuals(segs, **fixed, **dict(zip(names, x))), x0,
                      bounds=(lo, hi), diff_step=1e-3)
    return float(np.sum(r.fun ** 2)), {**fixed, **dict(zip(names, map(float, r.x)))}


def fit_models(segs: Sequence[Segment], models: Sequence[str] = MODELS, *,
               max_delay: float = 0.5, slow: tuple[float, float] | None = None) -> dict:
    """Least-squares fits of ``models`` to the segments, from one coarse grid. Each: ``delay_s``,
    ``tau_s``, ``max_acc_m_s2`` (None: not in the model, or — ``lag+delay+acc`` — a limit the
    fitted model never reaches or that explains < 5 % of the RMS error, which is then in
    ``max_acc_unconfirmed_m_s2``), ``slow_tau_s`` / ``slow_frac`` (``2lag+delay``),
    ``rms_m_s`` and ``samples``. ``slow``: ``2lag+delay`` with the slow lag fixed at
    (``slow_tau``, ``slow_frac``) — for inputs too short to show it."""
    bad = [m for m in models if m not in MODELS]
    if bad:
        raise ValueError(f"model must be one of {', '.join(MODELS)}, not {bad[0]!r}")
    segs = [s for s in segs if len(s.t) >= 3 and len(s.t_cmd) >= 1]
    if not segs:
        raise ValueError("nothing to fit: no segment has samples")
    n = sum(len(s.t) for s in segs)
    # a coarse grid of the linear lag (fast), then local refinements
    grid = [(float(np.sum(_residuals(segs, delay=d, tau=tau) ** 2)), d, tau)
            for d in np.arange(0.0, max_delay + 1e-9, 0.025) for tau in np.geomspace(0.03, 3, 14)]
    out: dict = {}

    def put(model: str, sse: float, p: dict, **extra) -> None:
        out[model] = {"delay_s": p["delay"], "tau_s": p["tau"], "max_acc_m_s2": p.get("max_acc"),
                      "slow_tau_s": p.get("slow_tau"), "slow_frac": p.get("slow_frac"),
                      "rms_m_s": math.sqrt(sse / n), "samples": n, **extra}

    if "lag" in models:
        tau0 = min(g for g in grid if g[1] == 0.0)[2]
        put("lag", *_ls(segs, ["tau"], [tau0], [0.005], [10.0], delay=0.0))
    if set(models) - {"lag"}:
        _, d0, tau0 = min(grid)
        sse, p = _ls(segs, ["delay", "tau"], [d0, tau0], [0.0, 0.005], [max_delay, 10.0])
        put("lag+delay", sse, p)
    if "lag+delay+acc" in models:
        peak = _peak_model_acc(segs, p["delay"], p["tau"])
        fits = [_ls(segs, ["delay", "tau", "max_acc"], [p["delay"], p["tau"], k * peak],
                    [0.0, 0.005, 0.05], [max_delay, 10.0, 50.0]) for k in (0.5, 0.8)
                if k * peak > 0.05]
        best = (sse, p, None)
        if fits:
            sse_a, pa = min(fits, key=lambda f: f[0])
            best = ((sse_a, pa, None) if sse_a < 0.95 ** 2 * sse and pa["max_acc"] < 0.98
                    * _peak_model_acc(segs, pa["delay"], pa["tau"]) else (sse, p, pa["max_acc"]))
        put("lag+delay+acc", best[0], best[1], max_acc_unconfirmed_m_s2=best[2])
    if "2lag+delay" in models and slow is not None:
        put("2lag+delay", *min((_ls(segs, ["delay", "tau"], [p["delay"], p["tau"] * kf],
                                    [0.0, 0.005], [max_delay, 10.0], slow_tau=slow[0],
                                    slow_frac=slow[1]) for kf in (0.3, 0.6)),
                               key=lambda f: f[0]))
    elif "2lag+delay" in models:
        sse2, p2 = min((_ls(segs, ["delay", "tau", "slow_tau", "slow_frac"],
                            [p["delay"], p["tau"] * kf, ts, fr], [0.0, 0.005, 0.05, 0.0],
                            [max_delay, 10.0, 60.0, 0.95])
                        for kf, ts, fr in ((0.5, 3.0, 0.3), (0.7, 8.0, 0.2), (0.4, 1.5, 0.5))),
                       key=lambda f: f[0])
        if p2["slow_tau"] < p2["tau"]:  # name the faster one tau
            p2.update(tau=p2["slow_tau"], slow_tau=p2["tau"], slow_frac=1.0 - p2["slow_frac"])
        put("2lag+delay", sse2, p2)
    return {m: out[m] for m in models}


def step_metrics(seg: Segment, magnitude: float, t_reach: float, t_hold_end: float,
                 t_zero: float, cross: Segment | None = None) -> dict:
    """Measured: the steady value (mean of the hold's last second), overshoot (the hold's
    peak over it, as a fraction of it), the overshoot past 0 after the stop (of the
    magnitude), the gain, the peak acceleration (over 0.1 s) before the release, and with
    ``cross`` (the response 90° counter-clockwise) the track's angle from the command (CCW)."""
    t, y = seg.t, seg.y
    hold = (t >= max(t_reach, t_hold_end - 1.0)) & (t < t_hold_end)
    steady = float(np.mean(y[hold])) if hold.any() else math.nan
    rise = (t >= t_reach) & (t < t_hold_end)
    peak = float(np.max(y[rise])) if rise.any() else math.nan
    after = t >= t_zero
    undershoot = float(-np.min(y[after])) if after.any() else math.nan
    # the true acceleration (differences over 0.1 s) before the release, and its peak
    g = np.arange(t[0], t_hold_end, 0.02) if len(t) > 1 else np.empty(0)
    acc = np.diff(np.interp(g, t, y)[::5]) / 0.1 if len(g) > 10 else np.zeros(1)
    track = c = math.nan
    if cross is not None and hold.any() and len(cross.t) > 1:
        c = float(np.mean(np.interp(t[hold], cross.t, cross.y)))
        track = math.degrees(math.atan2(c, steady))
    return {"steady_m_s": steady, "cross_m_s": c, "track_deg": track,
            "peak_acc_m_s2": float(np.max(np.abs(acc))),
            "overshoot": (peak - steady) / steady if steady > 1e-6 else math.nan,
            "stop_overshoot": max(0.0, undershoot) / magnitude,
            "gain": steady / magnitude}



@dataclass
class Record:
    """What a flight measured (rows: t s from the run's start, source, FLU m/s, yaw °)."""

    rows: list[tuple] = field(default_factory=list)
    windows: list[dict] = field(default_factory=list)



def write_traces(path: Path, rec: Record) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "source", "forward_m_s", "left_m_s", "up_m_s", "yaw_deg"])
        for r in rec.rows:
            w.writerow([f"{r[0]:.4f}", r[1], *(f"{x:.4f}" for x in r[2:])])


def read_traces(path: Path) -> list[tuple]:
    with path.open(newline="") as f:
        rd = csv.reader(f)
        head = next(rd, None)
        if head is None or head[:2] != ["t_s", "source"]:
            raise ValueError(f"{path}: not a traces.csv written by this tool")
        return [(float(r[0]), r[1], *map(float, r[2:])) for r in rd]


def _series(rows: Sequence[tuple], source: str, axis: str) -> tuple[np.ndarray, np.ndarray]:
    col = 2 + AXES.index(axis)
    sel = [(r[0], r[col]) for r in rows if r[1] == source]
    if not sel:
        return np.empty(0), np.empty(0)
    arr = np.asarray(sel)
    return arr[:, 0], arr[:, 1]


def segment(rows: Sequence[tuple], windows: Sequence[dict], source: str = "truth",
            t_run: float | None = None) -> Segment:
    """The ``source`` samples inside ``windows`` (experiments along one axis) against the
    whole command along that axis, the model starting at ``t_run`` (default: the first
    window's start) from the samples there."""
    axis = windows[0]["axis"]
    t_c, u_c = _series(rows, "command", axis)
    t_y, y = _series(rows, source, axis)
    t_run = min(w["t_start"] for w in windows) if t_run is None else t_run
    sel = np.zeros(len(t_y), bool)
    for w in windows:
        sel |= (t_y >= w["t_start"]) & (t_y < w["t_end"])
    first = (t_y >= t_run) & (t_y < t_run + 0.1)
    y0 = float(np.mean(y[first])) if first.any() else 0.0
    keep = t_c >= t_run - 1.0
    return Segment(t_c[keep], u_c[keep], t_y[sel], y[sel], t_start=t_run, y_start=y0)


def _cross(rows: Sequence[tuple], w: dict) -> Segment:
    """The true response along the axis 90° counter-clockwise of ``w``'s."""
    other = {**w, "axis": "left" if w["axis"] == "forward" else "forward"}
    s = segment(rows, [other])
    return s if w["axis"] == "forward" else Segment(s.t_cmd, -s.u_cmd, s.t, -s.y)


def link_latency(rows: Sequence[tuple]) -> dict:
    """Send → vehicle-receive time of each command that changed (MAVSDK repeats the rest)."""
    cmds = [r for r in rows if r[1] == "command"]
    recv = [r for r in rows if r[1] == "received"]
    lat, j, prev = [], 0, None
    for c in cmds:
        if prev is not None and abs(c[2] - prev[2]) < 1e-4 and abs(c[3] - prev[3]) < 1e-4:
            prev = c
            continue
        prev = c
        while j < len(recv) and recv[j][0] < c[0] - 1e-3:
            j += 1
        for r in recv[j:j + 20]:
            if abs(r[2] - c[2]) < 1e-4 and abs(r[3] - c[3]) < 1e-4 and r[0] - c[0] < 0.5:
                lat.append(r[0] - c[0])
                break
    if not lat:
        return {"p50_ms": None, "p99_ms": None, "n": 0}
    q = np.percentile(np.asarray(lat) * 1e3, [50, 99])
    return {"p50_ms": float(q[0]), "p99_ms": float(q[1]), "n": len(lat)}


def analyse(rows: Sequence[tuple], windows: Sequence[dict], say=print) -> dict:
    """Fits of every model per axis (all its experiments) and per axis and magnitude, each
    for the truth and for the estimate; the measured figures per experiment and per axis."""
    if not windows:
        raise ValueError("no experiments were flown")
    result: dict = {"axes": {}, "groups": [], "experiments": [],
                    "link_latency": link_latency(rows), "timing": {}}
    for src in ("command", "truth"):  # a loaded machine shows here first
        gaps = np.diff([r[0] for r in rows if r[1] == src]) * 1e3
        if len(gaps):
            result["timing"][src] = dict(zip(("p50_ms", "p99_ms", "max_ms"),
                                             map(float, np.percentile(gaps, [50, 99, 100]))))
    t_run = min(w["t_start"] for w in windows)
    for w in windows:
        ex = dict(w)
        if "t_zero" in w and "t_reach" in w:
            ex.update(step_metrics(segment(rows, [w]), w["magnitude"], w["t_reach"],
                                   w["t_hold_end"], w["t_zero"], _cross(rows, w)))
        result["experiments"].append(ex)
    for axis in AXES:
        ws = [w for w in windows if w["axis"] == axis]
        if not ws:
            continue
        entry: dict = {s: fit_models([segment(rows, ws, s, t_run)])
                       for s in ("truth", "estimate")}
        say(f"  fitted {axis}")
        mets = [e for e in result["experiments"] if e["axis"] == axis
                and e["shape"] != "raw" and "gain" in e]
        for k in ("overshoot", "stop_overshoot"):
            vals = [m[k] for m in mets if math.isfinite(m[k])]
            entry[f"{k}_max"] = max(vals) if vals else None
        ok = [m for m in mets if math.isfinite(m["track_deg"])]  # speed-weighted mean
        entry["track_deg_mean"] = math.degrees(math.atan2(
            sum(m["cross_m_s"] for m in ok), sum(m["steady_m_s"] for m in ok))) if ok else None
        pairs = [(segment(rows, [w]), segment(rows, [w], "estimate")) for w in ws]
        err = [np.interp(t.t, e.t, e.y) - t.y for t, e in pairs if min(len(t.t), len(e.t)) > 1]
        entry["estimate_error_rms_m_s"] = (float(np.sqrt(np.mean(np.concatenate(err) ** 2)))
                                           if err else None)
        result["axes"][axis] = entry
        for mag in sorted({w["magnitude"] for w in ws}):
            group = [w for w in ws if w["magnitude"] == mag]
            t0 = max(t_run, min(w["t_start"] for w in group) - 10.0)  # the state carries in
            for source in ("truth", "estimate"):
                pooled = entry[source]["2lag+delay"]
                slow = (pooled["slow_tau_s"], pooled["slow_frac"])  # too slow to see here
                seg = segment(rows, group, source, t0)
                result["groups"].append({
                    "axis": axis, "magnitude": mag, "source": source,
                    "experiments": [w["name"] for w in group],
                    "fit": {**fit_models([seg], MODELS[:3]),
                            **fit_models([seg], ("2lag+delay",), slow=slow)}})
    return result


def recommend(result: dict, physics_dt: float = 0.02) -> dict:
    """The pooled truth fits, averaged over the axes, in the simulator's terms: a first-order
    lag (``velocity_tau_s``, the delay in physics steps, the acceleration limit) and the
    two-lag response (as :data:`forestsim.sitl.px4.PX4_SIH_RESPONSE` spells it)."""
    axes = [result["axes"][a]["truth"] for a in result["axes"]]

    def mean(model: str, key: str):
        vals = [f[model][key] for f in axes]
        return None if any(v is None for v in vals) else round(float(np.mean(vals)), 3)

    if not axes:
        return {}
    fo, tl = "lag+delay+acc", "2lag+delay"
    return {"first_order": {"velocity_tau_s": mean(fo, "tau_s"), "delay_s": mean(fo, "delay_s"),
                            "delay_steps": round(mean(fo, "delay_s") / physics_dt),
                            "max_acc_m_s2": mean(fo, "max_acc_m_s2")},
            "two_lag": {k: mean(tl, k) for k in ("delay_s", "tau_s", "slow_tau_s", "slow_frac")},
            "physics_dt_s": physics_dt}


def compare(rows: Sequence[tuple], windows: Sequence[dict], ref_rows: Sequence[tuple],
            ref_windows: Sequence[dict]) -> list[dict]:
    """Per experiment in both runs, aligned on the profile's start, on a 50 Hz grid: RMS and
    largest difference of this run's true response from the reference's, and the RMS from
    the reference's estimate (what its autopilot believed it flew)."""
    ref = {w["name"]: w for w in ref_windows}
    out = []
    for w in windows:
        r = ref.get(w["name"])
        if r is None:
            continue
        a, b, e = (segment(rows, [w]), segment(ref_rows, [r]),
                   segment(ref_rows, [r], "estimate"))
        if min(len(a.t), len(b.t), len(e.t)) < 2:
            continue
        span = min(w["t_end"] - w["t_profile"], r["t_end"] - r["t_profile"])
        g = np.arange(-0.1, span, 0.02)
        da = np.interp(g + w["t_profile"], a.t, a.y)
        db = np.interp(g + r["t_profile"], b.t, b.y)
        de = np.interp(g + r["t_profile"], e.t, e.y)
        out.append({"name": w["name"], "rms_m_s": float(np.sqrt(np.mean((da - db) ** 2))),
                    "max_abs_m_s": float(np.max(np.abs(da - db))),
                    "rms_vs_estimate_m_s": float(np.sqrt(np.mean((da - de) ** 2)))})
    return out


def _f(x, fmt: str = ".3f") -> str:
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:{fmt}}"


def _row(cols: Sequence[tuple[str, int]], vals: Sequence[str]) -> str:
    return " ".join(f"{v:<{w}s}" if i == 0 else f"{v:>{w}s}"
                    for i, (v, (_, w)) in enumerate(zip(vals, cols)))


def table(result: dict, comparison: list[dict] | None = None) -> str:
    """The fits (lag+delay+acc's parameters, every model's RMS, the two-lag fit), then the
    figures measured per experiment, then the comparison."""
    cols = [("fit", 24), ("delay", 6), ("tau", 6), ("acc", 5), ("RMS:lag", 8), ("+delay", 7),
            ("+acc", 7), ("| 2lag:d", 8), ("tau", 6), ("slow", 6), ("frac", 5), ("RMS", 7)]
    lines = [_row(cols, [c for c, _ in cols])]

    def fit_row(name: str, fits: dict) -> None:
        f, g = fits["lag+delay+acc"], fits["2lag+delay"]
        lines.append(_row(cols, [
            name, _f(f["delay_s"]), _f(f["tau_s"]), _f(f["max_acc_m_s2"], ".2f"),
            _f(fits["lag"]["rms_m_s"], ".4f"), _f(fits["lag+delay"]["rms_m_s"], ".4f"),
            _f(f["rms_m_s"], ".4f"), _f(g["delay_s"]), _f(g["tau_s"]),
            _f(g["slow_tau_s"], ".2f"), _f(g["slow_frac"], ".2f"), _f(g["rms_m_s"], ".4f")]))

    for source in ("truth", "estimate"):
        for gr in result["groups"]:
            if gr["source"] == source:
                fit_row(f"{gr['axis']} {gr['magnitude']:g} m/s ({source})", gr["fit"])
        for axis, entry in result["axes"].items():
            fit_row(f"{axis} all ({source})", entry[source])
    mcols = [("measured", 24), ("oversh", 7), ("stop", 6), ("gain", 6), ("pk acc", 7),
             ("track°", 7)]
    lines.append(_row(mcols, [c for c, _ in mcols]))
    for e in result["experiments"]:
        lines.append(_row(mcols, [
            e["name"], _f(e.get("overshoot"), ".1%"), _f(e.get("stop_overshoot"), ".1%"),
            _f(e.get("gain"), ".3f"), _f(e.get("peak_acc_m_s2"), ".2f"),
            _f(e.get("track_deg"), "+.1f")]))
    lat = result["link_latency"]
    lines.append(f"command → vehicle latency: p50 {_f(lat['p50_ms'], '.1f')} ms, "
                 f"p99 {_f(lat['p99_ms'], '.1f')} ms ({lat['n']} changed commands)")
    for src, g in result.get("timing", {}).items():
        lines.append(f"{src} intervals: p50 {g['p50_ms']:.1f} ms, p99 {g['p99_ms']:.1f} ms, "
                     f"max {g['max_ms']:.1f} ms")
    for axis, entry in result["axes"].items():
        lines.append(f"{axis}: estimate − truth RMS {_f(entry['estimate_error_rms_m_s'], '.4f')}"
                     f" m/s; true track {_f(entry['track_deg_mean'], '+.1f')}° from the "
                     "command's direction (speed-weighted over the holds)")
    for k, v in result.get("recommend", {}).items():
        if isinstance(v, dict):
            lines.append(f"model, {k.replace('_', '-')}: " + ", ".join(f"{n}={x}"
                                                                       for n, x in v.items()))
    if comparison:
        lines.append(f"{'vs reference':20s} {'RMS m/s':>8s} {'max m/s':>8s} {'RMS est':>8s}")
        for c in comparison:
            lines.append(f"{c['name']:20s} {c['rms_m_s']:8.4f} {c['max_abs_m_s']:8.4f} "
                         f"{c['rms_vs_estimate_m_s']:8.4f}")
        tot = [float(np.sqrt(np.mean([c[k] ** 2 for c in comparison])))
               for k in ("rms_m_s", "rms_vs_estimate_m_s")]
        lines.append(f"{'all':20s} {tot[0]:8.4f} {'':8s} {tot[1]:8.4f}")
    return "\n".join(lines)

