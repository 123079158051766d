"""Measure PX4's velocity response to flightd's commands, and fit a model of it.

    python tools/fit_px4_response.py --out runs/px4_response              # PX4 SITL (SIH)
    python tools/fit_px4_response.py --vehicle virtual --compare runs/px4_response \
        --out runs/px4_response_virtual                                    # the virtual PX4
    python tools/fit_px4_response.py --from-traces runs/px4_response --out runs/refit

The flight: the vehicle boots (``--vehicle real``: PX4 SITL via
:class:`forestsim.sitl.real_px4.RealPX4`, EKF2 matched to SIH, from ``--px4-dir`` or
``$PX4_SITL_DIR``; ``virtual``: :class:`forestsim.sitl.px4.VirtualPX4`), a ground-station
pilot takes off, and once it hovers in HOLD flightd's own adapter
(:class:`flightd.vehicle.Vehicle`, the daemon's MAVSDK command path) streams hover and enters
OFFBOARD. Then each experiment: a desired body velocity along ``forward`` or ``left``, a
``step`` or a ``ramp`` (``--ramp-acc``) to each of ``--magnitudes``, held ``--hold`` s, back
to 0 — through flightd's own limiter (``flightd.control.limit_speed`` at ``--max-speed``,
``limit_acceleration`` at ``--max-acc``, default the daemon's limit without a policy,
``DEFAULT_MAX_ACC_M_S2``, at ``--rate`` Hz as ``flightd.safety`` applies it once per LiDAR
revolution) — and ``raw`` steps without the acceleration limit (the only input that could
show one of PX4's own). Altitude is held as the daemon holds it.

``traces.csv`` (time from the run's start): the commands as sent, the setpoints as the
vehicle received them, the true body velocity (for the real PX4 SIH's state from
HIL_STATE_QUATERNION at 50 Hz, rotated with the true yaw) and PX4's estimate as flightd sees
it (MAVSDK telemetry, rotated with the estimated yaw).

``fit.json`` and a table: the fits and metrics of :mod:`forestsim.sitl.response_fit`;
``--compare DIR``: this run's true response against DIR's, experiment by experiment.

Another airframe: ``--px4-dir`` and ``--set PARAM=VALUE``. Another vehicle:
:func:`forestsim.sitl.response_flight.fly` needs only a vehicle flightd can fly in OFFBOARD and
a ground truth with ``velocity()`` (north, east, down m/s) and ``pose()`` (…, yaw ° clockwise
from north), such as a bench vehicle with a motion-capture truth.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path

from forestsim.sitl.response_fit import (
    AXES,
    Experiment,
    Record,
    analyse,
    compare,
    plan,
    read_traces,
    recommend,
    table,
    write_traces,
)
from forestsim.sitl.response_flight import fly, wait_until


async def measure(a: argparse.Namespace, experiments: list[Experiment]) -> tuple[Record, dict]:
    """Boot the vehicle, take off, enter OFFBOARD through flightd's adapter, fly, hand back."""
    from flightd.vehicle import Vehicle
    from forestsim.sitl.world import free_udp_port

    port = a.port or free_udp_port()
    t0 = time.monotonic()
    meta: dict = {"vehicle": a.vehicle, "loadavg_1min_start": os.getloadavg()[0]}
    script = "arm@0.5,takeoff@armed+0.5"
    if a.vehicle == "real":
        from forestsim.sitl.real_px4 import RealPX4

        px4 = RealPX4(port, px4_dir=a.px4_dir, params={"MIS_TAKEOFF_ALT": a.takeoff_alt,
                                                       **a.params})
        meta.update(px4_dir=str(px4.px4_dir), ekf2="matched", params=px4.params)
    else:
        from forestsim.sitl.px4 import PX4_SIH_RESPONSE, PX4_SIH_STOCK_RESPONSE, VirtualPX4

        given = (("tau_s", a.tau), ("delay_s", a.delay), ("max_acc_m_s2", a.acc),
                 ("slow_tau_s", a.slow_tau), ("slow_frac", a.slow_frac))
        presets = {"sih": PX4_SIH_RESPONSE, "sih-stock": PX4_SIH_STOCK_RESPONSE, "lag": {}}
        kw = {**presets[a.response],
              **{k: v for k, v in given if v is not None}}
        px4 = VirtualPX4(port, params={"MIS_TAKEOFF_ALT": a.takeoff_alt, **a.params}, **kw)
        m = px4.model
        meta.update(response=a.response, tau_s=m.tau_s, delay_s=m.delay_s,
                    max_acc_m_s2=m.max_acc_m_s2, slow_tau_s=m.slow_tau_s, slow_frac=m.slow_frac)
    px4.start()
    link = Vehicle()
    try:
        px4.run_script(script)
        await link.connect(f"udpin://0.0.0.0:{port}", 30.0)
        print(f"{a.vehicle} PX4 up after {time.monotonic() - t0:.1f} s; taking off", flush=True)

        def hovering() -> bool:
            s = link.state
            return (s.flight_mode == "HOLD" and s.landed_state == "IN_AIR"
                    and abs(-s.down_m - a.takeoff_alt) < 0.3 and math.hypot(s.vn, s.ve, s.vd) < 0.1)

        await wait_until(hovering, 60.0, "the vehicle did not hover in HOLD at altitude")
        await asyncio.sleep(1.0)
        for _ in range(15):  # stream hover as the daemon does before it asks for OFFBOARD
            await link.set_velocity_body_flu(0.0, 0.0, 0.0, 0.0)
            await asyncio.sleep(0.1)
        await link.start_offboard()
        await wait_until(lambda: link.state.flight_mode == "OFFBOARD", 5.0,
                    "the vehicle did not enter OFFBOARD")
        print(f"OFFBOARD after {time.monotonic() - t0:.1f} s; flying {len(experiments)} "
              f"experiments ({sum(e.duration_s() for e in experiments):.0f} s)", flush=True)
        rec = await fly(link, px4, experiments, max_speed=a.max_speed, max_acc=a.max_acc,
                        rate_hz=a.rate, t0=t0)
        # what the vehicle received: MAVSDK's FRD body velocity, as FLU
        rec.rows += [(s.t - t0, "received", s.vx, -s.vy, -s.vz, math.nan)
                     for s in px4.setpoints()]
        rec.rows.sort(key=lambda r: r[0])
        meta["modes"] = [(round(m.t - t0, 3), m.mode, m.reason) for m in px4.mode_log()
                         if m.t >= t0]
        await link.stop_offboard()
    finally:
        await link.close()
        px4.stop()
    meta.update(wall_s=time.monotonic() - t0, loadavg_1min_end=os.getloadavg()[0])
    return rec, meta



# --------------------------------------------------------------------------- CLI
def _arg(parse: Callable[[str], object], what: str):
    """An argparse type: ``parse(text)``, any error (or a falsy check) → 'TEXT: expected WHAT'."""
    def typed(text: str):
        try:
            v = parse(text)
        except (ValueError, TypeError, KeyError):
            v = None
        if v is None:
            raise argparse.ArgumentTypeError(f"{text!r}: expected {what}")
        return v
    return typed


def _num(text: str, lo: float = 0.0, strict: bool = True, hi: float = math.inf) -> float | None:
    v = float(text)
    return v if math.isfinite(v) and (v > lo if strict else v >= lo) and v <= hi else None


def _list(text: str, item: Callable[[str], object]) -> list | None:
    vals = [item(x.strip()) for x in text.split(",") if x.strip()]
    return vals if all(v is not None for v in vals) else None


_positive = _arg(_num, "a number > 0")
_nonneg = _arg(lambda t: _num(t, strict=False), "a number >= 0")
_speeds = _arg(lambda t: _list(t, lambda x: _num(x, hi=5.0)), "comma-separated speeds in (0, 5]")
_param = _arg(lambda t: (t.split("=")[0].strip(), float(t.split("=", 1)[1])) if "=" in t
              and t.split("=")[0].strip() else None, "PARAM=NUMBER")


def _names(allowed: Sequence[str]):
    return _arg(lambda t: _list(t, lambda x: x if x in allowed else None) or None,
                f"a comma-separated list of {', '.join(allowed)}")


def _fail(msg: str) -> None:
    print(f"fit_px4_response: error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    from flightd.config import VehicleConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="output directory")
    ap.add_argument("--vehicle", choices=("real", "virtual"), default="real")
    ap.add_argument("--px4-dir", help="PX4 SITL build (default: $PX4_SITL_DIR)")
    ap.add_argument("--set", dest="params", action="append", type=_param, default=[],
                    metavar="PARAM=VALUE", help="a PX4 parameter at boot (repeatable)")
    ap.add_argument("--from-traces", type=Path, metavar="DIR",
                    help="fit the traces.csv + fit.json of an earlier run instead of flying")
    ap.add_argument("--compare", type=Path, metavar="DIR",
                    help="a run to compare this one's response with (its traces.csv)")
    ap.add_argument("--axes", type=_names(AXES), default=list(AXES))
    ap.add_argument("--shapes", type=_names(("step", "ramp")), default=["step", "ramp"])
    ap.add_argument("--magnitudes", type=_speeds, default=[0.3, 0.6, 1.0, 1.5])
    ap.add_argument("--raw-magnitudes", type=lambda t: _speeds(t) if t.strip() else [],
                    default=[1.5], help="raw steps (no acceleration limit); '' for none")
    ap.add_argument("--max-speed", type=_positive, default=1.5)
    ap.add_argument("--max-acc", type=_positive, default=VehicleConfig().acc_limit_m_s2)
    ap.add_argument("--ramp-acc", type=_positive, default=None,
                    help="slope of the ramps, m/s² (default: half of --max-acc)")
    ap.add_argument("--rate", type=_positive, default=10.0, help="command updates, Hz")
    ap.add_argument("--hold", type=_positive, default=3.0)
    ap.add_argument("--settle", type=_positive, default=1.5)
    ap.add_argument("--takeoff-alt", type=_positive, default=2.5)
    ap.add_argument("--port", type=int, default=0, help="flightd's UDP port (0: a free one)")
    ap.add_argument("--response", choices=("sih", "sih-stock", "lag"), default="sih",
                    help="virtual PX4: PX4_SIH_RESPONSE (fitted against PX4 SITL SIH), "
                         "PX4_SIH_STOCK_RESPONSE (with PX4's stock velocity gains) or its plain "
                         "0.3 s lag; --tau … override single values")
    ap.add_argument("--tau", type=_positive, default=None, help="virtual PX4: its lag, s")
    ap.add_argument("--delay", type=_nonneg, default=None, help="virtual PX4: its delay, s")
    ap.add_argument("--acc", type=_nonneg, default=None,
                    help="virtual PX4: its acceleration limit, m/s² (0: none)")
    ap.add_argument("--slow-tau", type=_nonneg, default=None,
                    help="virtual PX4: its slow lag, s (0: none)")
    ap.add_argument("--slow-frac", type=_nonneg, default=None,
                    help="virtual PX4: the part of its response through the slow lag")
    a = ap.parse_args(argv)
    a.params = dict(a.params)
    if a.ramp_acc is None:
        a.ramp_acc = a.max_acc / 2.0
    if not 0 <= a.port < 65536:
        _fail(f"--port {a.port}: must be 0..65535")
    if a.vehicle == "real" and any(x is not None for x in (a.tau, a.delay, a.acc, a.slow_tau,
                                                            a.slow_frac)):
        _fail("--tau/--delay/--acc/--slow-* set the virtual PX4; the real one is what it is")
    if a.slow_frac is not None and a.slow_frac > 1:
        _fail(f"--slow-frac {a.slow_frac}: must be in [0, 1]")
    for d, what in ((a.from_traces, "--from-traces"), (a.compare, "--compare")):
        for f in ("traces.csv", "fit.json"):
            if d is not None and not (d / f).is_file():
                _fail(f"{what} {d}: no {f} there")
    if a.vehicle == "real" and a.from_traces is None:
        from forestsim.sitl.real_px4 import Px4SitlError, find_px4

        try:
            find_px4(a.px4_dir)
        except Px4SitlError as exc:
            _fail(str(exc))
    return a


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    exps = plan(a.axes, a.shapes, a.magnitudes, a.raw_magnitudes, hold_s=a.hold,
                settle_s=a.settle, ramp_acc=a.ramp_acc, max_acc=a.max_acc)
    config = {"max_speed_m_s": a.max_speed, "max_acc_m_s2": a.max_acc, "rate_hz": a.rate,
              "ramp_acc_m_s2": a.ramp_acc, "experiments": [asdict(e) for e in exps]}
    try:
        ref = ref_rows = None
        if a.compare is not None:
            ref = json.loads((a.compare / "fit.json").read_text())
            ref_rows, _ = read_traces(a.compare / "traces.csv"), ref["windows"]
        if a.from_traces is not None:
            old = json.loads((a.from_traces / "fit.json").read_text())
            rows = read_traces(a.from_traces / "traces.csv")
            windows, meta, config = old["windows"], old["run"], old["config"]
    except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:
        print(f"error: reading an earlier run: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    if a.from_traces is None:
        try:
            rec, meta = asyncio.run(measure(a, exps))
        except Exception as exc:  # PX4 missing, failed boot, refusals: one line
            from forestsim.sitl.real_px4 import Px4SitlError

            print(f"error: {exc}".splitlines()[0] if isinstance(exc, Px4SitlError)
                  else f"error: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 2 if isinstance(exc, Px4SitlError) else 1
        rows, windows = rec.rows, rec.windows
    print("fitting", flush=True)
    result = analyse(rows, windows)
    result["recommend"] = recommend(result)
    comparison = None
    if ref is not None:
        comparison = compare(rows, windows, ref_rows, ref["windows"])
        result["compare"] = {"reference": str(a.compare), "reference_run": ref["run"],
                             "experiments": comparison}
    a.out.mkdir(parents=True, exist_ok=True)
    write_traces(a.out / "traces.csv", Record(list(rows), list(windows)))
    (a.out / "fit.json").write_text(json.dumps(
        {"run": meta, "config": config, "windows": windows, **result}, indent=1,
        default=float) + "\n")
    print(table(result, comparison))
    print(f"wrote {a.out / 'fit.json'} and {a.out / 'traces.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
