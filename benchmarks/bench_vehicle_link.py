#!/usr/bin/env python3
"""Vehicle-link timings: ``flightd.vehicle.Vehicle`` (real mavsdk 4.x) against the virtual PX4.

What is measured, each repeated ``--repeat`` times (a fresh virtual PX4 *process* and a fresh
``Vehicle`` per repetition), reported as median / min / max in milliseconds:

1. **connect** — from calling ``Vehicle.connect("udpin://127.0.0.1:<port>")`` until
   (a) ``connect()`` returns, (b) the first ``VehicleState`` with ``connected=True`` reaches a
   ``states()`` consumer, (c) the first state with ``health_ok=True`` (MAVSDK's
   ``health_all_ok``: sensors, local+global position, home). The virtual PX4 is already running
   and MAVSDK needs a HEARTBEAT (1 Hz) to discover it, so (a)/(b) are mostly "wait for the next
   heartbeat": a random 0-1 s pause before each connect samples that phase uniformly, and
   (b) is also given from the heartbeat that did it (its send time reconstructed from the
   virtual PX4's boot time and mode log, see :func:`next_heartbeat`) — the wrapper's and
   MAVSDK's own share.
2. **offboard start** — airborne in HOLD (the pilot script ``arm@0.2,takeoff@0.4`` arms and
   takes off, as ``tests/test_vehicle_offboard.py`` does), then from calling
   ``Vehicle.start_offboard()`` until the consumer sees ``flight_mode == "OFFBOARD"``:
   *primed* (a hover setpoint has already streamed > ``min_stream_s``, so only the
   DO_SET_MODE round trip is timed; also split into "the virtual PX4 switched", from its mode
   log, and "start_offboard() returned", on the COMMAND_ACK) and *cold* (no stream yet, so the
   Vehicle streams hover and waits PX4's > 1 s rule first — the figure a daemon sees).
3. **setpoint one-way latency** — in OFFBOARD, ``--setpoints`` distinct velocity commands per
   repetition (unique ``forward`` values, random 80-170 ms apart so they do not lock onto
   MAVSDK's 20 Hz repeat): from just before ``set_velocity_body_flu()`` to the receive stamp
   of the first matching SET_POSITION_TARGET_LOCAL_NED in the virtual PX4's setpoint log
   (``Px4Control.setpoints()``). Both ends use ``time.monotonic()`` = Linux
   CLOCK_MONOTONIC, one clock for all processes on the machine; every reply's ``now`` is
   checked to lie inside our request window, so a clock mismatch stops the run. Also
   reported: how long the ``set_velocity_body_flu()`` await itself takes.
4. **link loss / restore** — in HOLD, ``Px4Control.set_link(False)`` (the virtual PX4 drops
   all MAVLink in both directions, as ``tests/test_vehicle_link.py`` does) until the consumer
   sees ``connected=False`` (the Vehicle's telemetry-silence watchdog: ``--link-timeout``,
   default the daemon's 1.5 s, checked every 0.2 s; the last telemetry arrived up to 40 ms
   before the cut, so a figure a little under the timeout is expected); then
   ``set_link(True)`` until ``connected=True`` again, twice: a *short* outage (restored as
   soon as the loss is reported, before MAVSDK's own heartbeat timeout: telemetry resumes
   the link) and a *long* one (``--outage`` s + random 0-1 s, after which MAVSDK has declared
   the system gone and the link comes back with the next heartbeat; also given from that
   heartbeat). MAVSDK's own heartbeat timeout is timed from the ``flightd.vehicle`` log line
   "vehicle link lost (MAVSDK heartbeat)", from the cut and from the last heartbeat before
   it (0-1 s earlier; reconstructed like the others). The long outage starts 2.5 s after the
   short one ends, so a heartbeat has arrived in between and MAVSDK's timeout starts fresh.

Method notes: the virtual PX4 runs in its own process (``forestsim.sitl.px4.Px4Process``,
which wraps ``VirtualPX4``, as the vehicle tests use it) so it does not share a GIL with
the Vehicle's event loop; it is scripted over its JSON control port. One ``states()``
consumer stamps every state on arrival and all "until the Vehicle reports" times are taken
from those stamps. The start of a link cut is stamped just before the control request (its
round trip is < 1 ms on loopback, so cut-to-report times are upper bounds by that much). All
ports are free UDP ports (bound to port 0). Repetitions are pooled: connect/offboard/restore
give one sample per repetition, link loss two, setpoint latency ``--setpoints``.

Limitations found in the APIs (measured from outside instead): ``Vehicle`` does not expose
MAVSDK's ``is_armable`` (its ``health_ok`` is ``health_all_ok``, which excludes it), so
"armable" is not timed (the virtual PX4 reports PREARM healthy from its first SYS_STATUS);
``Vehicle`` merges MAVSDK's connection state and its own watchdog into one ``connected``
flag, so MAVSDK's heartbeat timeout is only visible through the log line above; the virtual
PX4 does not log when it sent a heartbeat, hence the reconstruction in
:func:`next_heartbeat`: it gives when a heartbeat was *due*; the virtual PX4 sends it on its
next 50 Hz physics tick, so a reconstructed send time can be up to 20 ms early and the
"after heartbeat" figures are upper bounds by that much (and a heartbeat due just before the
restore but sent just after it cannot be attributed: that sample is skipped, with a note).

There are no peers to compare against (no other MAVSDK wrapper, real PX4 or PX4 SITL is
measured here); the figures are absolute, for this machine and this virtual PX4. The machine
is shared: the header prints the CPU count and load average, and other jobs inflate and
spread the figures.

Usage::

    python benchmarks/bench_vehicle_link.py [--repeat 5] [--setpoints 20] [--json out.json]

About 20 s per repetition (take-off, offboard and two link outages run in real time);
``--verbose`` echoes the flightd/MAVSDK log lines, ``--json FILE`` writes all samples.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import os
import platform
import random
import socket
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from flightd.vehicle import Vehicle, VehicleError, VehicleState
from forestsim.sitl.px4 import Px4Process

SCRIPT = "arm@0.2,takeoff@0.4"  # as tests/test_vehicle_offboard.py

#: metric key → (label for the table, what it times); the table prints them in this order.
METRICS: dict[str, str] = {
    "connect_returned": "connect: connect() returned",
    "connect_link_up": "connect: first state connected",
    "connect_after_hb": "connect: link up after heartbeat",
    "connect_healthy": "connect: first state health_ok",
    "offboard_primed_px4": "offboard primed: PX4 switched",
    "offboard_primed_ack": "offboard primed: call returned",
    "offboard_primed_seen": "offboard primed: state OFFBOARD",
    "offboard_cold_seen": "offboard cold: state OFFBOARD",
    "setpoint_call": "setpoint: set_velocity await",
    "setpoint_oneway": "setpoint: one-way to PX4",
    "link_loss_detect": "link loss: state connected=False",
    "mavsdk_loss_short": "link loss: MAVSDK hb timeout (short)",
    "mavsdk_loss_long": "link loss: MAVSDK hb timeout (long)",
    "mavsdk_loss_short_since_hb": "  ... since last hb (short)",
    "mavsdk_loss_long_since_hb": "  ... since last hb (long)",
    "link_restore_short": "link restore (short outage)",
    "link_restore_long": "link restore (long outage)",
    "link_restore_long_after_hb": "link restore (long): after hb",
}


class LinkLog(logging.Handler):
    """Stamps (``time.monotonic``) the ``flightd.vehicle`` log records.

    Why: ``Vehicle`` merges MAVSDK's own connection state (heartbeat timeout) with its
    telemetry-silence watchdog into one ``connected`` flag; only its log lines say which layer
    declared the loss, so they are the one outside view of MAVSDK's heartbeat timeout.
    """

    def __init__(self, echo: bool) -> None:
        super().__init__(logging.DEBUG)
        self.echo = echo
        self.records: list[tuple[float, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        self.records.append((time.monotonic(), msg))
        if self.echo:
            print(f"#   log {record.name} {record.levelname}: {msg}", file=sys.stderr)

    def first(self, message: str, after: float, before: float) -> float | None:
        for t, msg in self.records:
            if after <= t <= before and msg == message:
                return t
        return None


links = LinkLog(echo=False)


def next_heartbeat(modes: list[dict], after: float) -> float | None:
    """When the virtual PX4 sent its first HEARTBEAT at/after ``after`` (its clock = ours).

    Not logged by the virtual PX4, so reconstructed from its mode log: periodic heartbeats
    are due every 1.0 s from boot (the first ``modes`` entry; sent on the next 50 Hz tick,
    so up to 20 ms after the time returned here) and one extra is sent with every mode or
    arming change.
    """
    if not modes:
        return None
    boot = modes[0]["t"]
    periodic = boot + max(0, math.ceil(after - boot))
    extra = [m["t"] for m in modes[1:] if m["t"] >= after]
    return min([periodic, *extra])


def last_heartbeat(modes: list[dict], before: float) -> float | None:
    """When the virtual PX4 last sent a HEARTBEAT before ``before`` (same reconstruction)."""
    if not modes:
        return None
    boot = modes[0]["t"]
    periodic = boot + max(0, math.floor(before - boot))
    extra = [m["t"] for m in modes[1:] if m["t"] < before]
    return max([periodic, *extra])


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class StepError(Exception):
    """A benchmark step did not complete; the message names the step."""


class StateLog:
    """Consumes ``Vehicle.states()`` and stamps every state on arrival (``time.monotonic``).

    Why one consumer for everything: waiting with a fresh ``states()`` iterator per step
    would miss transitions that happen before the iterator subscribes (e.g. the mode
    change racing ``start_offboard()``'s return); a log can be searched after the fact.
    """

    def __init__(self, vehicle: Vehicle) -> None:
        self.vehicle = vehicle
        self.entries: list[tuple[float, VehicleState]] = []
        self._changed = asyncio.Event()
        self._task: asyncio.Task | None = None

    def start(self) -> None:
        self._task = asyncio.create_task(self._run(), name="bench-state-log")

    async def _run(self) -> None:
        async for st in self.vehicle.states():
            self.entries.append((time.monotonic(), st))
            self._changed.set()

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task

    def find(self, pred: Callable[[VehicleState], bool], after: float) -> float | None:
        for t, st in self.entries:
            if t >= after and pred(st):
                return t
        return None

    async def wait(
        self, what: str, pred: Callable[[VehicleState], bool], after: float, timeout: float
    ) -> float:
        """Arrival time of the first state at/after ``after`` that satisfies ``pred``."""
        deadline = time.monotonic() + timeout
        while True:
            t = self.find(pred, after)
            if t is not None:
                return t
            left = deadline - time.monotonic()
            if left <= 0:
                last = self.entries[-1][1] if self.entries else None
                raise StepError(f"{what}: not seen within {timeout:g} s (last state {last})")
            self._changed.clear()
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._changed.wait(), left)


def _ms(dt: float) -> float:
    return dt * 1000.0


@dataclass
class RepResult:
    values: dict[str, list[float]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def add(self, key: str, seconds: float) -> None:
        self.values.setdefault(key, []).append(_ms(seconds))


async def one_repetition(args: argparse.Namespace, rep: int) -> RepResult:
    res = RepResult()
    port = free_udp_port()
    px4 = Px4Process(port, script=SCRIPT)
    ctl = px4.control
    v = Vehicle(link_timeout_s=args.link_timeout)
    log = StateLog(v)
    step = "start"
    try:
        # 1. connect
        step = "connect"
        log.start()
        # connect() completes on the first HEARTBEAT (1 Hz): a random wait samples the
        # heartbeat phase uniformly (a fixed start-up delay would lock it to one value)
        await asyncio.sleep(random.uniform(0.0, 1.0))
        t0 = time.monotonic()
        await v.connect(f"udpin://127.0.0.1:{port}", 10.0)
        res.add("connect_returned", time.monotonic() - t0)
        t_up = await log.wait("link up", lambda s: s.connected, t0, 5.0)
        res.add("connect_link_up", t_up - t0)
        t_hb = next_heartbeat(ctl.modes(), t0)
        if t_hb is not None and t_hb <= t_up:
            res.add("connect_after_hb", t_up - t_hb)
        else:
            res.notes.append("connect: no heartbeat due before link up: 'after hb' skipped")
        t_h = await log.wait("health_ok", lambda s: s.connected and s.health_ok, t0, 10.0)
        res.add("connect_healthy", t_h - t0)

        # 2a. offboard, primed stream
        step = "airborne"
        await log.wait(
            "airborne in HOLD",
            lambda s: s.in_air and s.flight_mode == "HOLD" and s.down_m < -2.3,
            t0,
            20.0,
        )
        step = "offboard (primed)"
        await v.set_velocity_body_flu(0.0, 0.0, 0.0, 0.0)
        await asyncio.sleep(v.min_stream_s + 0.2)
        t0 = time.monotonic()
        await v.start_offboard()
        res.add("offboard_primed_ack", time.monotonic() - t0)
        t_m = await log.wait("OFFBOARD", lambda s: s.flight_mode == "OFFBOARD", t0, 5.0)
        res.add("offboard_primed_seen", t_m - t0)
        switched = [m["t"] for m in ctl.modes() if m["mode"] == "OFFBOARD" and m["t"] >= t0]
        if switched:
            res.add("offboard_primed_px4", switched[0] - t0)
        else:
            res.notes.append("virtual PX4 mode log has no OFFBOARD entry after the request")

        # 3. setpoint one-way latency, in OFFBOARD
        step = "setpoint latency"
        late = 0
        for k in range(args.setpoints):
            fwd = (0.001 * (k + 1) + 0.0001 * rep) * (1 if k % 2 == 0 else -1)
            t0 = time.monotonic()
            await v.set_velocity_body_flu(fwd, 0.0, 0.0, 0.0)
            res.add("setpoint_call", time.monotonic() - t0)
            await asyncio.sleep(random.uniform(0.08, 0.17))
            q0 = time.monotonic()
            reply = ctl.setpoints(since=t0 - 0.001, limit=50)
            q1 = time.monotonic()
            if not q0 <= reply["now"] <= q1:
                raise StepError(
                    f"virtual PX4 clock {reply['now']:.6f} outside our window "
                    f"[{q0:.6f}, {q1:.6f}]: the two processes do not share a monotonic clock"
                )
            hits = [
                s["t"] for s in reply["setpoints"] if abs(s["vx"] - fwd) < 1e-6 and s["t"] >= t0
            ]
            if not hits:
                raise StepError(f"setpoint {k} (forward {fwd:+.4f}) never reached the vehicle")
            lat = min(hits) - t0
            res.add("setpoint_oneway", lat)
            late += lat > 0.040  # the immediate send missed; a 20 Hz repeat delivered it
        if late:
            res.notes.append(f"{late} setpoint(s) arrived > 40 ms after the call")

        # 2b. offboard, cold (no stream: the Vehicle streams hover and waits min_stream_s)
        step = "offboard (cold)"
        t_stop = time.monotonic()
        await v.stop_offboard()
        t_hold = await log.wait("HOLD after stop", lambda s: s.flight_mode == "HOLD", t_stop, 5.0)
        await asyncio.sleep(max(0.0, t_hold + 0.7 - time.monotonic()))  # PX4 stream gap > 0.5 s
        t0 = time.monotonic()
        await v.start_offboard()
        t_m = await log.wait("OFFBOARD (cold)", lambda s: s.flight_mode == "OFFBOARD", t0, 5.0)
        res.add("offboard_cold_seen", t_m - t0)
        t_stop = time.monotonic()
        await v.stop_offboard()
        await log.wait("HOLD", lambda s: s.flight_mode == "HOLD", t_stop, 5.0)

        # 4. link loss and restore, in HOLD
        for kind in ("short", "long"):
            step = f"link loss ({kind} outage)"
            # > one heartbeat period since the last restore: otherwise MAVSDK's heartbeat
            # clock still counts the previous outage and declares the next one early
            await asyncio.sleep(0.5 if kind == "short" else 2.5)
            t0 = time.monotonic()
            ctl.set_link(False)
            t_down = await log.wait(
                "link down", lambda s: not s.connected, t0, args.link_timeout + 5.0
            )
            res.add("link_loss_detect", t_down - t0)
            if kind == "long":  # + random: restore at a uniformly sampled heartbeat phase
                end = t0 + args.outage + random.uniform(0.0, 1.0)
                await asyncio.sleep(max(0.0, end - time.monotonic()))
            t1 = time.monotonic()
            ctl.set_link(True)
            t_back = await log.wait("link up again", lambda s: s.connected, t1, 10.0)
            res.add(f"link_restore_{kind}", t_back - t1)
            if kind == "long":
                t_hb = next_heartbeat(ctl.modes(), t1)
                if t_hb is not None and t_hb <= t_back:
                    res.add("link_restore_long_after_hb", t_back - t_hb)
                else:  # due just before set_link(True), sent on the tick after it
                    res.notes.append(
                        f"long-outage restore ({_ms(t_back - t1):.1f} ms) had no heartbeat due "
                        "after the restore: 'after hb' sample skipped"
                    )
            t_lost = links.first("vehicle link lost (MAVSDK heartbeat)", t0, t1)
            if t_lost is not None:
                res.add(f"mavsdk_loss_{kind}", t_lost - t0)
                t_last = last_heartbeat(ctl.modes(), t0)
                if t_last is not None:
                    res.add(f"mavsdk_loss_{kind}_since_hb", t_lost - t_last)
            elif kind == "long":
                res.notes.append(f"MAVSDK did not declare the link lost within {args.outage:g} s")
        return res
    except (VehicleError, StepError, TimeoutError, RuntimeError, asyncio.TimeoutError) as exc:
        raise StepError(f"repetition {rep + 1}, step {step!r}: {exc}") from None
    finally:
        await log.stop()
        await v.close()
        px4.stop()


def summarize(samples: list[float]) -> dict:
    return {
        "n": len(samples),
        "median": statistics.median(samples),
        "min": min(samples),
        "max": max(samples),
    }


def positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {n}")
    return n


def positive_float(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (x > 0 and math.isfinite(x)):
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return x


def machine_facts() -> dict:
    from importlib.metadata import version

    load = os.getloadavg()
    return {
        "cpu_count": os.cpu_count(),
        "loadavg_1_5_15": [round(x, 2) for x in load],
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "mavsdk": version("mavsdk"),
        "pymavlink": version("pymavlink"),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=positive_int, default=5, help="repetitions (default 5)")
    ap.add_argument(
        "--setpoints", type=positive_int, default=20, help="latency samples per repetition"
    )
    ap.add_argument(
        "--link-timeout",
        type=positive_float,
        default=1.5,
        help="Vehicle link_timeout_s, telemetry silence = link lost (default 1.5, the daemon's)",
    )
    ap.add_argument(
        "--outage", type=positive_float, default=4.0, help="long link outage, s (default 4)"
    )
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    ap.add_argument(
        "--verbose", action="store_true", help="echo flightd/MAVSDK log lines to stderr"
    )
    args = ap.parse_args(argv)
    # flightd's link warnings are expected here (we cut the link); capture them instead of
    # letting logging's last-resort handler print them between the table lines
    links.echo = args.verbose
    for name in ("flightd.vehicle", "flightd.mavsdk"):
        lg = logging.getLogger(name)
        lg.setLevel(logging.INFO if name == "flightd.vehicle" else logging.WARNING)
        lg.addHandler(links)
        lg.propagate = False
    if args.outage <= args.link_timeout + 0.5:
        ap.error(f"--outage ({args.outage:g} s) must exceed --link-timeout + 0.5 s")

    facts = machine_facts()
    print(
        f"# vehicle link benchmark — {facts['processor']}, {facts['cpu_count']} CPUs, "
        f"load avg {' '.join(f'{x:.2f}' for x in facts['loadavg_1_5_15'])} (1/5/15 min), "
        f"Python {facts['python']}, mavsdk {facts['mavsdk']}, pymavlink {facts['pymavlink']}"
    )
    print(
        "# shared machine: other jobs' load distorts these figures; "
        f"repeat {args.repeat}, {args.setpoints} setpoints/rep, link_timeout "
        f"{args.link_timeout:g} s, long outage {args.outage:g} s"
    )
    pooled: dict[str, list[float]] = {k: [] for k in METRICS}
    runs: list[dict] = []
    failures: list[str] = []
    t_start = time.monotonic()
    for rep in range(args.repeat):
        try:
            r = asyncio.run(asyncio.wait_for(one_repetition(args, rep), 120.0))
        except asyncio.TimeoutError:
            failures.append(f"repetition {rep + 1}: did not finish within 120 s")
            print(f"# {failures[-1]}", file=sys.stderr)
            continue
        except StepError as exc:
            failures.append(str(exc))
            print(f"# {exc}", file=sys.stderr)
            continue
        for k, vals in r.values.items():
            pooled[k].extend(vals)
        runs.append({"values_ms": r.values, "notes": r.notes})
        brief = "  ".join(
            f"{k}={statistics.median(r.values[k]):.1f}"
            for k in (
                "connect_healthy",
                "offboard_primed_seen",
                "setpoint_oneway",
                "link_loss_detect",
            )
            if k in r.values
        )
        print(f"# rep {rep + 1}: {brief} ms" + (f"  ({'; '.join(r.notes)})" if r.notes else ""))
    wall = time.monotonic() - t_start
    load_after = [round(x, 2) for x in os.getloadavg()]

    summary = {k: summarize(v) for k, v in pooled.items() if v}
    print()
    print(f"{'metric':36s} {'n':>4s} {'median_ms':>10s} {'min_ms':>9s} {'max_ms':>9s}")
    for k, label in METRICS.items():
        if k not in summary:
            print(f"{label:36s} {0:4d} {'-':>10s} {'-':>9s} {'-':>9s}")
            continue
        s = summary[k]
        print(f"{label:36s} {s['n']:4d} {s['median']:10.2f} {s['min']:9.2f} {s['max']:9.2f}")
    print(
        f"# {len(runs)}/{args.repeat} repetitions ok in {wall:.0f} s; "
        f"load avg after {' '.join(f'{x:.2f}' for x in load_after)}"
    )
    if args.json:
        out = {
            "machine": {**facts, "loadavg_after": load_after},
            "config": {
                "repeat": args.repeat,
                "setpoints_per_rep": args.setpoints,
                "link_timeout_s": args.link_timeout,
                "long_outage_s": args.outage,
                "pilot_script": SCRIPT,
            },
            "metrics_ms": {k: {"label": METRICS[k], **summary[k]} for k in summary},
            "runs": runs,
            "failures": failures,
            "wall_s": wall,
        }
        try:
            with open(args.json, "w", encoding="utf-8") as f:
                json.dump(out, f, indent=1)
        except OSError as exc:
            print(f"error: cannot write --json {args.json}: {exc}", file=sys.stderr)
            return 2
        print(f"# wrote {args.json}")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
