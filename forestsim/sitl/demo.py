"""A SITL flight end to end: the forest world in this process, the real ``flightd`` as a child.

Why a child process: that is how the daemon runs on the drone (systemd starts
``flightd --config ...``), and it proves the daemon needs nothing from forestsim — it only
sees a serial port (the virtual RPLIDAR's pty) and a UDP port (the virtual PX4).

:class:`DaemonProcess` starts/stops/kills ``python -m flightd.cli`` with a generated
config and parses its INFO log (safety transitions) and its ``--json`` summary;
:class:`Flight` puts a :class:`~forestsim.sitl.world.SitlWorld`, a daemon and the scripted
pilot together (the pilot starts only once the daemon is connected and the LiDAR streams,
as a real pilot waits for the ground station to show "ready"); :func:`fly` runs one flight
to its outcome — what ``forestsim sitl demo`` prints.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from forestsim.sitl.pilot import PilotPlan
from forestsim.sitl.real_px4 import die_with_parent
from forestsim.sitl.world import SitlOptions, SitlWorld

__all__ = ["DaemonProcess", "Flight", "FlightReport", "fly"]

_EVENT_RE = re.compile(r"safety: (\w+) → (\w+) \((\w+)\): (.*)$")


class DaemonProcess:
    """``flightd --config CONFIG`` as a child process, its logs in files (never a pipe that
    could fill up and stall the daemon)."""

    def __init__(self, config: Path, workdir: Path, *, extra_args: tuple[str, ...] = (),
                 env: dict[str, str] | None = None, name: str = "flightd") -> None:
        self.config = Path(config)
        self.workdir = Path(workdir)
        self.extra_args = tuple(extra_args)
        self.env = env
        self.name = name
        self.proc: subprocess.Popen | None = None
        self.t_start = 0.0
        self.stdout_path = self.workdir / f"{name}.stdout"
        self.stderr_path = self.workdir / f"{name}.stderr"

    def start(self) -> DaemonProcess:
        cmd = [sys.executable, "-m", "flightd.cli", "--config", str(self.config),
               "--log-level", "INFO", "--json", "--quiet", *self.extra_args]
        env = dict(os.environ)
        env["XDG_STATE_HOME"] = str(self.workdir / "state")  # its flight logs stay in workdir
        env.update(self.env or {})
        env["PYTHONUNBUFFERED"] = "1"
        with open(self.stdout_path, "wb") as out, open(self.stderr_path, "wb") as err:
            self.proc = subprocess.Popen(cmd, stdout=out, stderr=err, env=env,
                                         stdin=subprocess.DEVNULL, preexec_fn=die_with_parent)
        self.t_start = time.monotonic()
        return self

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def poll(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def stop(self, timeout_s: float = 8.0) -> int | None:
        """SIGTERM (the daemon requests hold if it is in control and prints its summary),
        SIGKILL if it does not exit in ``timeout_s``; reaps it. Idempotent."""
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5.0)
        return p.returncode

    def kill(self) -> None:
        """SIGKILL: the daemon dies mid-flight without a word (a crash, an OOM kill)."""
        p = self.proc
        if p is not None and p.poll() is None:
            p.kill()
            p.wait(5.0)

    def stderr(self) -> str:
        try:
            return self.stderr_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def events(self) -> list[dict[str, str]]:
        """The supervisor's transitions, parsed from the INFO log, in order."""
        out = []
        for line in self.stderr().splitlines():
            m = _EVENT_RE.search(line)
            if m:
                out.append({"from": m[1], "to": m[2], "kind": m[3], "reason": m[4]})
        return out

    def summary(self) -> dict[str, Any] | None:
        """The daemon's ``--json`` summary (its last stdout line), once it has exited."""
        try:
            lines = self.stdout_path.read_text(errors="replace").strip().splitlines()
        except FileNotFoundError:
            return None
        with contextlib.suppress(IndexError, json.JSONDecodeError):
            return json.loads(lines[-1])
        return None


@dataclass
class FlightReport:
    result: dict[str, Any]
    reason: str
    daemon_events: list[dict[str, str]] = field(default_factory=list)
    daemon_summary: dict[str, Any] | None = None
    daemon_exit: int | None = None
    latency_ms: list[float] = field(default_factory=list)


class Flight:
    """World + daemon + pilot for one SITL flight; everything is torn down on exit.

    ``config`` overrides sections of the generated flightd config (e.g.
    ``{"geofence": {"forward_max_m": 4}}``); ``env`` is added to the daemon's environment.
    """

    def __init__(self, opts: SitlOptions | None = None, plan: PilotPlan | None = None, *,
                 telemetry: bool | str = False, config: dict[str, dict] | None = None,
                 env: dict[str, str] | None = None, workdir: str | Path | None = None,
                 ready_timeout_s: float = 60.0, order: str = "world_first") -> None:
        if order not in ("world_first", "daemon_first"):
            raise ValueError(f"order must be 'world_first' or 'daemon_first', not {order!r}")
        self.order = order
        self.opts = opts or SitlOptions()
        self.plan = plan or PilotPlan(takeoff_alt_m=self.opts.takeoff_alt_m)
        self.telemetry = telemetry
        self.config_overrides = config or {}
        self.env = env
        self._own_dir = workdir is None
        self.workdir = Path(workdir or tempfile.mkdtemp(prefix="forestsim-sitl-"))
        self.ready_timeout_s = ready_timeout_s
        self.world = SitlWorld(self.opts)
        self.daemon: DaemonProcess | None = None
        self.config_path = self.workdir / "flightd.yaml"
        self._n_daemons = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Flight:
        """World, daemon, pilot. ``order="daemon_first"``: the daemon starts before the
        vehicle boots, as systemd starts it at power-on."""
        try:
            self.world.start(vehicle=self.order == "world_first")
            self.world.write_flightd_config(self.config_path, self.plan.engagement,
                                            self.telemetry, **self.config_overrides)
            self.start_daemon()
            if self.order == "daemon_first":
                time.sleep(1.0)
                self.world.start_vehicle()
            self.wait_daemon_ready()
            self.world.vehicle.run_script(self.plan.script())
        except BaseException:
            self.stop()
            raise
        return self

    def start_daemon(self) -> DaemonProcess:
        """Start a (new) daemon on the same config; the old one must have exited."""
        self._n_daemons += 1
        name = "flightd" if self._n_daemons == 1 else f"flightd{self._n_daemons}"
        self.daemon = DaemonProcess(self.config_path, self.workdir, env=self.env,
                                    name=name).start()
        return self.daemon

    def wait_daemon_ready(self) -> None:
        """Until the daemon talks MAVLink to the vehicle and the LiDAR streams."""
        t_end = time.monotonic() + self.ready_timeout_s
        hb0 = self.world.vehicle.received_counts().get("HEARTBEAT", 0)
        revs0 = len(self.world.revolution_times)
        while time.monotonic() < t_end:
            assert self.daemon is not None
            if self.daemon.poll() is not None:
                raise RuntimeError(f"flightd exited with status {self.daemon.poll()} before it "
                                   f"was ready:\n{self.daemon.stderr()[-3000:]}")
            hb = self.world.vehicle.received_counts().get("HEARTBEAT", 0)
            if hb - hb0 >= 2 and len(self.world.revolution_times) - revs0 >= 5:
                return
            time.sleep(0.1)
        raise TimeoutError(f"flightd not ready after {self.ready_timeout_s:g} s (no MAVLink "
                           f"heartbeat or no LiDAR stream):\n{self.daemon.stderr()[-3000:]}")

    def stop(self) -> None:
        if self.daemon is not None:
            self.daemon.stop()
        self.world.stop()

    def cleanup(self) -> None:
        if self._own_dir:
            shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> Flight:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
        self.cleanup()

    # ------------------------------------------------------------------ waiting
    def wait_for(self, pred, timeout_s: float, what: str, poll_s: float = 0.05) -> dict:
        """Poll the world's status until ``pred(status)``; raises TimeoutError naming ``what``
        with the daemon's last log lines."""
        t_end = time.monotonic() + timeout_s
        while True:
            st = self.world.status()
            if pred(st):
                return st
            if time.monotonic() > t_end:
                tail = self.daemon.stderr()[-2500:] if self.daemon else ""
                raise TimeoutError(f"{what} did not happen within {timeout_s:g} s; world "
                                   f"status {st}\nflightd log tail:\n{tail}")
            time.sleep(poll_s)

    def wait_engaged(self, timeout_s: float = 30.0) -> dict:
        return self.wait_for(lambda s: s["engaged"] and s["mode"] == "OFFBOARD", timeout_s,
                             "engagement (vehicle in OFFBOARD)")

    def run_to_outcome(self, timeout_s: float, handback_grace_s: float = 1.0,
                       progress=None) -> str:
        """Fly until the world has a verdict, the daemon hands back control or exits, or
        ``timeout_s`` passes; returns the reason."""
        t_end = time.monotonic() + timeout_s
        while True:
            st = self.world.status()
            if progress is not None:
                progress(st)
            if st["outcome"] != "running":
                return st["reason"]
            code = self.daemon.poll() if self.daemon else None
            if code is not None:
                self.world.mark_aborted(f"flightd exited with status {code}")
                return f"flightd exited with status {code}"
            left = self.world.left_offboard_t
            if st["engaged"] and left is not None and time.monotonic() - left > handback_grace_s:
                why = f"vehicle left OFFBOARD (now {st['mode']})"
                ev = self.daemon.events() if self.daemon else []
                if ev:
                    why += f"; flightd: {ev[-1]['kind']}: {ev[-1]['reason']}"
                self.world.mark_aborted(why)
                return why
            if time.monotonic() > t_end:
                self.world.mark_aborted(f"no verdict within {timeout_s:g} s")
                return f"no verdict within {timeout_s:g} s"
            time.sleep(0.1)

    # ------------------------------------------------------------------ measurements
    def setpoint_latencies_ms(self, since: float | None = None) -> list[float]:
        """Scan-to-setpoint latency seen at the vehicle, per revolution where it shows.

        A revolution completes at the sensor at a known time (the emulator's angle wraps).
        Between two decisions the daemon's setpoints move in a straight line towards the
        last policy output (its acceleration limit), so the first setpoint whose horizontal
        increment turns by more than 10° marks the arrival of a new decision; its latency
        is its receive time minus the last revolution completed before it. Decisions that
        do not turn the command (a steady policy) are not measured — a biased sample, but
        every sample is a real scan → setpoint delay through the whole stack.
        """
        return latencies_from_logs(list(self.world.revolution_times),
                                   self.world.vehicle.setpoints(since))


def latencies_from_logs(rev_times: list[float], setpoints: list, min_turn_deg: float = 10.0,
                        max_ms: float = 150.0) -> list[float]:
    """See :meth:`Flight.setpoint_latencies_ms`."""
    import bisect

    out: list[float] = []
    prev = None
    prev_inc = None
    last_rev_used = None
    cos_min = math.cos(math.radians(min_turn_deg))
    for sp in setpoints:
        if sp.type_mask & (0b111 << 3):  # not a velocity setpoint
            continue
        v = (sp.vx, sp.vy)
        if prev is None:
            prev = v
            continue
        inc = (v[0] - prev[0], v[1] - prev[1])
        prev = v
        n = math.hypot(*inc)
        if n < 1e-6:  # MAVSDK's 20 Hz repeat of the same setpoint
            continue
        if prev_inc is not None:
            c = (inc[0] * prev_inc[0] + inc[1] * prev_inc[1]) / (n * math.hypot(*prev_inc))
            if c < cos_min:
                i = bisect.bisect_right(rev_times, sp.t) - 1
                if i >= 0 and i != last_rev_used:
                    lat = (sp.t - rev_times[i]) * 1e3
                    if 0.0 <= lat <= max_ms:
                        out.append(lat)
                        last_rev_used = i
        prev_inc = inc
    return out


def fly(opts: SitlOptions, plan: PilotPlan | None = None, *, telemetry: bool | str = False,
        timeout_s: float | None = None, progress=None, render: str | None = None,
        config: dict[str, dict] | None = None) -> FlightReport:
    """One SITL flight to its outcome (what ``forestsim sitl demo`` does)."""
    plan = plan or PilotPlan(takeoff_alt_m=opts.takeoff_alt_m)
    opts = replace(opts, max_time_s=opts.max_time_s)
    limit = timeout_s if timeout_s is not None else opts.max_time_s + 40.0
    with Flight(opts, plan, telemetry=telemetry, config=config) as f:
        reason = f.run_to_outcome(limit, progress=progress)
        result = f.world.result()
        lat = f.setpoint_latencies_ms()
        f.daemon.stop()
        report = FlightReport(result=result, reason=reason, daemon_events=f.daemon.events(),
                              daemon_summary=f.daemon.summary(), daemon_exit=f.daemon.poll(),
                              latency_ms=lat)
        if render:
            from forestsim.sim.render import save_flight_png

            o = f.opts
            save_flight_png(render, f.world.trees_xy, f.world.trees_r, f.world.path_xy(),
                            result["outcome"], f.world.cfg.task.goal_x_m,
                            title=f"SITL forest {o.seed}/{o.episode} — {result['outcome']}, "
                                  f"{result['time_s']:.1f} s (flightd + virtual PX4 + RPLIDAR)",
                            radius=f.world.radius)
    return report
