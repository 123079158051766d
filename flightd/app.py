"""The daemon: LiDAR source → perception → policy → safety supervisor → vehicle, on asyncio.

Structure: one :class:`asyncio.TaskGroup` with three tasks and a one-way flow —

* **lidar** — revolutions from the live driver (``rplidar_driver.AsyncLidar``) or a replay
  (:mod:`flightd.replay`) → :class:`Pipeline` (perception, policy, supervisor) → the sink;
* **vehicle** — vehicle states → supervisor → the sink (RC override is seen here first);
* **ticker** — 20 Hz clock ticks (stale LiDAR, link timeout, stop timers), the abort flag
  from telemetry, the systemd watchdog and the status line.

Telemetry (:mod:`flightd.telemetry`) only watches from the side: publishing is a
non-blocking queue put, and nothing received can move the drone (abort can only stop it).

The supervisor (:mod:`flightd.safety`) is pure; :class:`flightd.sink.VehicleSink` is the
only place where its decisions become vehicle calls. Mode requests run as background tasks so
that a slow ``start_offboard`` (PX4 wants a 1 s stream first) never stalls the setpoint path.

``--bridge`` runs only the LiDAR → ``OBSTACLE_DISTANCE`` feed (:mod:`flightd.obstacle`, for
PX4's collision prevention) and telemetry: no policy, no supervisor decisions, no setpoint and
no mode request ever reaches the vehicle. In a normal run the same feed runs alongside the
policy, engaged or not, whenever ``collision_prevention.enabled``.

``--dry-run`` swaps the vehicle for :class:`flightd.dryrun.DryRunVehicle` — a simulated drone
whose pilot switches to OFFBOARD once the hover stream has run a while — so the whole decision
path runs and nothing is ever sent to a real vehicle. Other modules of the package
(``vehicle``, ``telemetry``, ``notify``, ``rplidar_driver``) are imported lazily, so a
dry-run needs none of the flight hardware libraries to be importable beyond onnxruntime.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import os
import resource
import signal
import sys
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from flightd.blackbox import BlackBox, flight_files, flight_metadata
from flightd.config import Config, config_yaml
from flightd.dryrun import SAMPLE_RECORDING, DryRunVehicle, VirtualClock, paced
from flightd.frames import ned_velocity_to_body_flu
from flightd.lograte import RepeatLimiter
from flightd.obstacle import ObstacleDistance, revolution_to_obstacle_distance
from flightd.odometry import VelocityTrim, scan_points
from flightd.perception import PerceptionError, normalise, scan_to_ranges
from flightd.policy import Policy, PolicyFailure
from flightd.replay import Revolution, count_revolutions, detect_format, open_replay
from flightd.safety import (
    SAFETY_KINDS,
    AbortRequest,
    Decision,
    LidarFault,
    LidarRevolution,
    PolicyOutput,
    State,
    Supervisor,
    Tick,
)
from flightd.safety import PolicyFailure as PolicyFailureEvent
from flightd.sink import Stats, VehicleSink
from flightd.vehicle_state import VehicleState

log = logging.getLogger("flightd")

TICK_S = 0.05
#: Least time between two vehicle states published on telemetry (s).
VEHICLE_PUBLISH_S = 0.1
#: Wait before re-opening a LiDAR that failed (s).
LIDAR_RETRY_S = 1.0


class AppError(RuntimeError):
    """A start-up problem to report in one line (vehicle unreachable, LiDAR missing, ...)."""


# ---------------------------------------------------------------------------- pipeline
class Pipeline:
    """The synchronous core of one decision: revolution → observation → policy → supervisor."""

    def __init__(self, cfg: Config, policy: Policy | None,
                 supervisor: Supervisor | None = None) -> None:
        if policy is not None and cfg.vehicle.max_acc_m_s2 is None:
            # the command's acceleration limit the policy was trained with
            cfg = dataclasses.replace(cfg, vehicle=dataclasses.replace(
                cfg.vehicle, max_acc_m_s2=policy.contract.max_acc_m_s2))
        self.cfg = cfg
        # the policy's own perception steps (its contract was checked against the config)
        self.pcfg = (policy.contract.perception(cfg.perception_config()) if policy is not None
                     else cfg.perception_config())
        self.policy = policy
        self.supervisor = supervisor or Supervisor(cfg)
        self.stats = Stats()
        self.last_ranges: np.ndarray | None = None
        self.last_state: VehicleState | None = None
        # what the last revolution gave: its ranges and observation (None: perception failed)
        # and the body velocity the policy was given (None: not one it asks for)
        self.ranges: np.ndarray | None = None
        self.obs: np.ndarray | None = None
        self.body_velocity: tuple[float, float] | None = None
        self.action: tuple[float, float] | None = None  # the policy's velocity, where it gave one
        # the LiDAR velocity trim (flightd.odometry): on the command, off the policy's velocity
        od = cfg.odometry
        self.trimmer = (VelocityTrim(od) if od.enabled and policy is not None
                        and policy.needs_velocity else None)
        self.trim_measured = 0  # revolutions that measured the LiDAR's velocity
        self.trim_peak = 0.0  # the trim's largest magnitude, m/s

    def on_revolution(self, rev: Revolution, t: float) -> list[Decision]:
        sup = self.supervisor
        self.stats.revolutions += 1
        self.ranges = self.obs = self.body_velocity = self.action = None
        out = [sup.handle(LidarRevolution(t))]
        try:
            if len(rev.distance_m) == 0:
                raise PerceptionError("empty revolution")
            ranges = scan_to_ranges(rev.angle_cw_deg, rev.distance_m, self.pcfg)
        except PerceptionError as e:
            self.stats.lidar_faults += 1
            out.append(sup.handle(LidarFault(t, f"bad revolution: {e}")))
            return self._count(out)
        self.last_ranges = self.ranges = ranges
        self.stats.nearest_m = float(np.min(ranges))
        self.obs = obs = normalise(ranges, self.pcfg.range_max_m)
        if self.policy.needs_velocity and self.last_state is None:
            # no vehicle state has arrived yet (start-up): nothing to fly, and not a policy
            # failure — the supervisor hovers without a policy output
            return self._count(out)
        tx = ty = 0.0
        if self.policy.needs_velocity:
            reported = self._body_velocity()
            if self.trimmer is not None:
                pc = self.pcfg
                pts = scan_points(rev.angle_cw_deg, rev.distance_m, self.trimmer.cfg,
                                  pc.mount_yaw_deg, pc.upside_down, pc.range_min_m)
                tx, ty = self.trimmer.update(pts, rev.t, reported)
                self.trim_measured += self.trimmer.lidar_velocity is not None
                self.trim_peak = max(self.trim_peak, math.hypot(tx, ty))
            self.body_velocity = (None if reported is None
                                  else (reported[0] - tx, reported[1] - ty))
        try:
            self.action = forward, left = self.policy.act(obs, self.body_velocity)
        except PolicyFailure as e:
            self.stats.policy_failures += 1
            out.append(sup.handle(PolicyFailureEvent(t, str(e))))
        else:
            # the autopilot meets the setpoint with its estimate: ask for the policy's
            # velocity plus what the estimate is off by, so the truth meets the policy's
            out.append(sup.handle(PolicyOutput(t, forward + tx, left + ty)))
        return self._count(out)

    @property
    def trim(self) -> tuple[float, float]:
        """The LiDAR velocity trim now, m/s body FLU (zero without a trim)."""
        return self.trimmer.trim if self.trimmer is not None else (0.0, 0.0)

    def odometry_record(self) -> dict | None:
        """The trim's record so far (None: no trim): revolutions that measured the LiDAR's
        velocity, the trim now and its largest magnitude (m/s)."""
        if self.trimmer is None:
            return None
        return {"measured": self.trim_measured, "trim_m_s": [round(v, 4) for v in self.trim],
                "peak_trim_m_s": round(self.trim_peak, 4)}

    def _body_velocity(self) -> tuple[float, float] | None:
        s = self.last_state
        if s is None:
            return None
        return ned_velocity_to_body_flu(s.vn, s.ve, s.yaw_deg)

    def on_vehicle(self, state: VehicleState) -> Decision:
        self.last_state = state
        return self._count([self.supervisor.handle(state)])[0]

    def on_tick(self, t: float) -> Decision:
        return self._count([self.supervisor.handle(Tick(t))])[0]

    def on_abort(self, t: float, reason: str) -> Decision:
        return self._count([self.supervisor.handle(AbortRequest(t, reason))])[0]

    def on_lidar_fault(self, t: float, reason: str) -> Decision:
        self.stats.lidar_faults += 1
        return self._count([self.supervisor.handle(LidarFault(t, reason))])[0]

    def _count(self, decisions: list[Decision]) -> list[Decision]:
        for d in decisions:
            self.stats.transitions += len(d.events)
            self.stats.safety_events += sum(e.kind in SAFETY_KINDS for e in d.events)
            self.stats.events.extend(d.events)
        return decisions


# ---------------------------------------------------------------------------- tasks
class _GatherGroup:
    """``asyncio.TaskGroup`` for Python 3.10 (the Jetson's Python): same use, first error wins."""

    def __init__(self) -> None:
        self._tasks: list[asyncio.Task] = []

    def create_task(self, coro: Any) -> asyncio.Task:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.append(task)
        return task

    async def __aenter__(self) -> _GatherGroup:
        return self

    async def __aexit__(self, *exc: object) -> None:
        try:
            await asyncio.gather(*self._tasks)
        except BaseException:
            for t in self._tasks:
                t.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            raise


def task_group() -> Any:
    """``asyncio.TaskGroup`` where it exists (3.11+), else :class:`_GatherGroup`."""
    tg = getattr(asyncio, "TaskGroup", None)
    return tg() if tg is not None else _GatherGroup()


def first_error(exc: BaseException) -> BaseException:
    """The first leaf of an exception group (a TaskGroup wraps its children's errors)."""
    while hasattr(exc, "exceptions") and getattr(exc, "exceptions", None):
        exc = exc.exceptions[0]  # type: ignore[attr-defined]
    return exc


class _Null:
    """No-op stand-in for telemetry / notifier when they are off or not installed."""

    abort_requested = False
    abort_reason = ""

    def __getattr__(self, name: str) -> Callable[..., None]:
        return lambda *a, **k: None


# ---------------------------------------------------------------------------- the daemon
@dataclass
class RunOptions:
    dry_run: bool = False
    replay: Path | None = None  # dry-run recording (default: the shipped sample)
    topic: str | None = None
    speed: float = 1.0  # replay pace; 0 = as fast as possible
    telemetry: bool | None = None  # None: config (real runs) / off (dry-run)
    max_revolutions: int | None = None
    status: TextIO | None = None  # where the live status line goes (None: silent)
    status_interval_s: float = 1.0
    bridge: bool = False  # only the OBSTACLE_DISTANCE feed and telemetry: never commands
    # flight log: None = the config's recorder.enabled (a dry-run: off); a string = record,
    # into that directory ("" = the configured one)
    record: str | None = None


@dataclass
class Summary:
    revolutions: int
    commands: int
    safety_events: int
    transitions: int
    latency_ms_p50: float
    latency_ms_p99: float
    policy_commands: int
    requests: int
    policy_failures: int
    lidar_faults: int
    final_state: str
    distance_m: float
    inference_ms_p50: float
    cpu_s: float
    wall_s: float
    max_rss_mb: float
    interrupted: bool = False  # stopped by SIGINT (Ctrl-C)
    obstacle_messages: int = 0  # OBSTACLE_DISTANCE messages handed to MAVSDK
    flight_logs: list[str] = field(default_factory=list)  # the flight log files written
    recorder_dropped: int = 0  # messages the recorder could not keep up with
    # the LiDAR velocity trim: revolutions that measured, the last trim and its peak (m/s)
    odometry: dict | None = None
    events: list[dict] = field(default_factory=list)

    def as_json_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in vars(self).items() if k != "events"}
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in d.items()}


class Daemon:
    def __init__(self, cfg: Config, opts: RunOptions) -> None:
        self.cfg = cfg
        self.opts = opts
        self.virtual = opts.dry_run and opts.speed == 0
        self.clock: Callable[[], float] = VirtualClock() if self.virtual else time.monotonic
        self.stop = asyncio.Event()
        self.bridge = opts.bridge
        self.policy = None if opts.bridge else Policy(
            cfg.policy.resolved_path, cfg.perception_config(),
            max_speed_m_s=cfg.vehicle.max_speed_m_s, max_acc_m_s2=cfg.vehicle.max_acc_m_s2,
            scan_rate_hz=cfg.lidar.scan_rate_hz)
        if opts.dry_run and cfg.odometry.enabled:
            # the dry-run vehicle moves on the commands alone, and no LiDAR sees it move:
            # a trim measured between the two would be the difference of unrelated motions
            cfg = dataclasses.replace(cfg, odometry=dataclasses.replace(cfg.odometry,
                                                                        enabled=False))
        self.pipeline = Pipeline(cfg, self.policy)
        self.cfg = cfg = self.pipeline.cfg  # with the policy's acceleration limit
        if opts.dry_run:
            detect_format(opts.replay or SAMPLE_RECORDING)  # a bad path fails here, clearly
        self.stats = self.pipeline.stats
        self.telemetry: Any = _Null()
        self.notifier: Any = _Null()
        self.vehicle: Any = None
        self.sink: VehicleSink | None = None
        self._aborted = False
        self._last_status = 0.0
        self.interrupted = False
        self.total: int | None = None  # revolutions the dry-run will replay
        self.recording_ended = False
        self._lidar_errors = RepeatLimiter()
        self._lidar_down = False
        self._last_vehicle_pub = -math.inf
        self.obstacles: ObstacleDistance | None = None  # the last revolution's sectors
        self.obstacle_messages = 0
        self._obstacle_errors = RepeatLimiter()
        self.blackbox = BlackBox(None, cfg.perception.range_max_m)
        self.recorder_stats: dict[str, Any] = {}

    def _open_recorder(self) -> None:
        """The flight log; a recorder that cannot start is one warning, never a failed run."""
        want = self.opts.record
        if want is None and (self.opts.dry_run or not self.cfg.recorder.enabled):
            return
        rcfg = self.cfg.recorder
        if want:
            rcfg = dataclasses.replace(rcfg, dir=want)
        try:
            from flightd.recorder import Recorder

            contract = (dict(self.policy.session.get_modelmeta().custom_metadata_map)
                        if self.policy is not None else None)
            meta = flight_metadata(config_yaml(self.cfg),
                                   self.policy.path if self.policy is not None else None, contract)
            rec = Recorder(rcfg, metadata=meta, clock=self.clock)
        except Exception as e:
            log.warning("flight recorder unavailable (%s); flying without it", e)
            return
        self.blackbox = BlackBox(rec, self.cfg.perception.range_max_m)

    # -------------------------------------------------------------- side channels
    def _open_side_channels(self) -> None:
        use_tel = self.opts.telemetry
        if use_tel is None:
            use_tel = self.cfg.telemetry.enabled and not self.opts.dry_run
        if use_tel:
            try:
                from flightd.telemetry import Telemetry

                self.telemetry = Telemetry(self.cfg.telemetry_config())
            except ImportError as e:
                log.warning("telemetry unavailable (%s); flying without it", e)
        try:
            from flightd.notify import Notifier

            self.notifier = Notifier()
        except ImportError:
            self.notifier = _Null()

    def publish(self, kind: str, payload: Any) -> None:
        try:
            self.telemetry.publish(kind, payload)
        except Exception as e:  # telemetry must never break the loop
            log.debug("telemetry publish failed: %s", e)

    # -------------------------------------------------------------- tasks
    async def _lidar_task(self) -> None:
        every = self.cfg.telemetry.scan_every
        t0_rec: float | None = None
        async for rev in self._revolutions():
            if self.stats.revolutions == 0:
                # READY=1 means the LiDAR is up (as the policy and the vehicle link already are)
                self.notifier.ready(f"LiDAR up: {self._lidar_name()}")
            if self.virtual:
                t0_rec = rev.t if t0_rec is None else t0_rec
                await self._advance_virtual(rev.t - t0_rec)
            t_rev = time.perf_counter()
            if self.sink is not None:
                t = self.clock()
                decisions = self.pipeline.on_revolution(rev, t)
                self._record_revolution(rev, t)
                for i, d in enumerate(decisions):
                    await self.sink.apply(d, t_rev=t_rev if i == len(decisions) - 1 else None)
            else:
                self._bridge_revolution(rev)
                self.blackbox.revolution(self.clock(), rev.angle_cw_deg, rev.distance_m,
                                         rev.quality, self.pipeline.ranges)
            await self._feed_obstacles(rev)
            if self.stats.revolutions % every == 0 and self.pipeline.last_ranges is not None:
                self._publish_scan(rev.t)
            if (self.opts.max_revolutions is not None
                    and self.stats.revolutions >= self.opts.max_revolutions):
                break
        else:
            if self.opts.dry_run and not self.stop.is_set():
                self.recording_ended = True
                log.info("dry-run: the recording ended after %d revolutions",
                         self.stats.revolutions)
        self.stop.set()

    def _record_revolution(self, rev: Revolution, t: float) -> None:
        p, bb = self.pipeline, self.blackbox
        bb.revolution(t, rev.angle_cw_deg, rev.distance_m, rev.quality, p.ranges)
        if p.obs is not None:
            ran = self.policy is not None and self.policy.last_raw is not None
            bb.policy(t, p.obs, p.body_velocity, self.policy.last_raw if ran else None, p.action,
                      p.trim if p.trimmer is not None else None)

    def _bridge_revolution(self, rev: Revolution) -> None:
        """Bridge mode: the revolution's ranges for telemetry and the status line only."""
        self.stats.revolutions += 1
        self.pipeline.ranges = None
        try:
            ranges = scan_to_ranges(rev.angle_cw_deg, rev.distance_m, self.pipeline.pcfg)
        except PerceptionError:
            self.stats.lidar_faults += 1
            return
        self.pipeline.last_ranges = self.pipeline.ranges = ranges
        self.stats.nearest_m = float(np.min(ranges))

    async def _feed_obstacles(self, rev: Revolution) -> None:
        """One OBSTACLE_DISTANCE per revolution; none without revolutions, so PX4's own
        timeout decides what a stale LiDAR means."""
        cp = self.cfg.collision_prevention
        if not cp.enabled or len(rev.distance_m) == 0:
            return
        self.obstacles = od = revolution_to_obstacle_distance(
            rev.angle_cw_deg, rev.distance_m, self.pipeline.pcfg, cp,
            time_usec=int(time.monotonic() * 1e6))
        if self.opts.dry_run:
            return
        from flightd.vehicle import VehicleError

        try:
            await self.vehicle.send_obstacle_distance(od.as_fields())
        except VehicleError as e:
            self._obstacle_errors.log(log, logging.WARNING, "obstacle", "%s", e)
            return
        self.obstacle_messages += 1

    def _lidar_name(self) -> str:
        if self.opts.dry_run:
            return f"replay of {self.opts.replay or SAMPLE_RECORDING}"
        return self.cfg.lidar.port

    async def _check_abort(self, now: float) -> None:
        """Telemetry's abort flag (set only when abort is enabled there) → supervisor stop."""
        if getattr(self.telemetry, "abort_requested", False) and not self._aborted:
            assert self.sink is not None
            self._aborted = True
            reason = getattr(self.telemetry, "abort_reason", "") or "abort over telemetry"
            await self.sink.apply(self.pipeline.on_abort(now, f"abort: {reason}"))

    async def _advance_virtual(self, target: float) -> None:
        """Virtual time: run the vehicle and ticker steps (20 Hz) up to ``target``."""
        assert isinstance(self.clock, VirtualClock) and self.sink is not None
        clock = self.clock
        while clock.now + TICK_S <= target:
            clock.now += TICK_S
            await self._on_vehicle_state(self.vehicle._advance())
            await self.sink.apply(self.pipeline.on_tick(clock.now))
            await self._check_abort(clock.now)
        clock.now = max(clock.now, target)

    def _publish_scan(self, t: float) -> None:
        r = self.pipeline.last_ranges
        if r is None or isinstance(self.telemetry, _Null):
            return
        try:
            from flightd.telemetry import scan_payload
        except ImportError:
            return
        n = r.shape[0]
        payload = scan_payload(r.astype(np.float32), 0.0, 2 * math.pi / n,
                               range_min_m=self.pcfg_range_min,
                               range_max_m=self.pcfg_range_max, t=t, frame_id="base_link")
        od = self.obstacles
        if od is not None:  # what PX4's collision prevention is told (flightd-monitor shows it)
            payload["obstacle_distance"] = {
                k: od.as_fields()[k] for k in ("distances", "increment_f", "angle_offset",
                                              "min_distance", "max_distance")}
        self.publish("scan", payload)

    @property
    def pcfg_range_min(self) -> float:
        return self.cfg.perception.range_min_m

    @property
    def pcfg_range_max(self) -> float:
        return self.cfg.perception.range_max_m

    async def _revolutions(self) -> AsyncIterator[Revolution]:
        if self.opts.dry_run:
            path = self.opts.replay or SAMPLE_RECORDING
            async for rev in paced(open_replay(path, self.opts.topic), self.opts.speed,
                                   self.stop):
                yield rev
            return
        async for rev in self._live_lidar():
            yield rev

    async def _live_lidar(self) -> AsyncIterator[Revolution]:
        from rplidar_driver import AsyncLidar, RPLidarError

        lc = self.cfg.lidar
        from flightd.replay import from_scan

        while not self.stop.is_set():
            lidar = AsyncLidar(lc.port, baud=None if lc.baud == "auto" else int(lc.baud),
                               mode="typical" if lc.mode == "auto" else lc.mode)
            try:
                async for scan in lidar.scans(reconnect=True):
                    self._lidar_up(lc.port)
                    yield from_scan(scan)
                    if self.stop.is_set():
                        return
            except (RPLidarError, OSError) as e:
                self._lidar_down = True
                self._lidar_errors.log(
                    log, logging.ERROR, "lidar",
                    "LiDAR on %s is not delivering scans: %s; the policy will not fly until it "
                    "does (retrying every %g s)", lc.port, e, LIDAR_RETRY_S)
                if self.sink is not None:
                    await self.sink.apply(self.pipeline.on_lidar_fault(time.monotonic(),
                                                                       f"LiDAR driver: {e}"))
                await asyncio.sleep(LIDAR_RETRY_S)
            finally:
                with contextlib.suppress(Exception):
                    await lidar.close()

    def _lidar_up(self, port: str) -> None:
        """Report the end of a LiDAR outage."""
        if self._lidar_down:
            self._lidar_down = False
            self._lidar_errors.end("lidar")
            log.warning("LiDAR on %s is delivering scans again", port)

    async def _vehicle_task(self) -> None:
        async for state in self.vehicle.states():
            await self._on_vehicle_state(state)
            if self.stop.is_set():
                return

    async def _on_vehicle_state(self, state: VehicleState) -> None:
        self.blackbox.vehicle(state)
        if self.sink is not None:
            await self.sink.apply(self.pipeline.on_vehicle(state))
        if state.t - self._last_vehicle_pub >= VEHICLE_PUBLISH_S:
            self._last_vehicle_pub = state.t
            self.publish("vehicle", state)

    async def _ticker(self) -> None:
        last_watchdog = 0.0
        while not self.stop.is_set():
            now = self.clock()
            if self.sink is not None:
                await self.sink.apply(self.pipeline.on_tick(now))
                await self._check_abort(now)
            if now - last_watchdog >= 1.0:
                last_watchdog = now
                self.notifier.watchdog()
                self.publish("stats", self._stats_dict())
            if self.opts.status is not None and now - self._last_status >= (
                self.opts.status_interval_s
            ):
                self._last_status = now
                self._print_status()
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self.stop.wait(), TICK_S)

    # -------------------------------------------------------------- status
    def _stats_dict(self) -> dict[str, Any]:
        s = self.stats
        d = {"revolutions": s.revolutions, "commands": s.commands,
             "safety_events": s.safety_events, "transitions": s.transitions,
             "latency_ms_p50": s.latency(50),
             "latency_ms_p99": s.latency(99), "nearest_m": s.nearest_m,
             "obstacle_messages": self.obstacle_messages}
        if self.policy is not None:
            d.update(self.policy.timing())
        d["odometry"] = self.pipeline.odometry_record()
        d.update(self.pipeline.supervisor.snapshot())
        return d

    def status_line(self) -> str:
        s, snap = self.stats, self.pipeline.supervisor.snapshot()
        v = s.last_velocity
        cmd = f"{v.forward:+.2f} {v.left:+.2f} {v.up:+.2f}" if v else "—"
        rev = f"rev {s.revolutions:4d}" + ("" if self.total is None else f"/{self.total}")
        end = " | recording ended" if self.recording_ended else ""
        state = "bridge" if self.bridge else snap["state"]
        return (f"flightd{' dry-run' if self.opts.dry_run else ''} | {state:<12} | "
                f"mode {snap['flight_mode']:<8} | {rev} | cmd {cmd} m/s | "
                f"nearest {s.nearest_m:5.2f} m | dist {snap['distance_m']:5.1f} m | "
                f"safety events {s.safety_events} | lat p50 {s.latency(50):.2f} ms{end}")

    def _print_status(self) -> None:
        out = self.opts.status
        if out is None:
            return
        line = self.status_line()
        try:
            if out.isatty():
                out.write("\r\x1b[2K" + line)
            else:
                out.write(line + "\n")
            out.flush()
        except (OSError, ValueError):
            pass
        self.notifier.status(line)

    # -------------------------------------------------------------- run
    async def run(self) -> Summary:
        t0, cpu0 = time.monotonic(), time.process_time()
        self._open_side_channels()
        if self.opts.dry_run:
            self.vehicle = DryRunVehicle(self.cfg, clock=self.clock)
            self.total = count_revolutions(self.opts.replay or SAMPLE_RECORDING, self.opts.topic)
            if self.opts.max_revolutions is not None:
                self.total = min(self.total, self.opts.max_revolutions)
        else:
            try:
                from flightd.vehicle import Vehicle, VehicleConnectError, VehicleError
            except ImportError as e:
                raise AppError(f"the vehicle link is not available: {e}") from None
            self.vehicle = Vehicle(link_timeout_s=self.cfg.vehicle.link_timeout_s)
            try:
                await self.vehicle.connect(self.cfg.vehicle.url)
            except VehicleConnectError as e:
                raise AppError(f"cannot reach the vehicle at {self.cfg.vehicle.url}: {e}") from None
            try:
                await self.vehicle.wait_healthy(self.cfg.vehicle.health_timeout_s)
            except VehicleError as e:
                log.warning("vehicle not healthy yet (%s): engagement is refused until it is", e)
        self._open_recorder()
        if not self.bridge:
            self.sink = VehicleSink(self.vehicle, self.stats, self.publish, self.clock,
                                    blackbox=self.blackbox)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, self._on_signal, sig)
        try:
            async with task_group() as tg:
                tasks = [tg.create_task(self._lidar_task())]
                if not self.virtual:  # virtual time steps vehicle and ticker itself
                    tasks += [tg.create_task(self._vehicle_task()),
                              tg.create_task(self._ticker())]
                await self.stop.wait()
                for task in tasks:
                    task.cancel()
        except BaseException as e:  # unwrap the TaskGroup's ExceptionGroup for the CLI
            inner = first_error(e)
            if inner is e:
                raise
            raise inner from None
        finally:
            self.notifier.stopping()
            await self._shutdown()
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                    loop.remove_signal_handler(sig)
        if self.opts.status is not None:
            self._print_status()
            with contextlib.suppress(OSError, ValueError):
                if self.opts.status.isatty():
                    self.opts.status.write("\n")
        return self._summary(time.monotonic() - t0, time.process_time() - cpu0)

    def _on_signal(self, sig: signal.Signals) -> None:
        """SIGTERM is the service's normal stop; SIGINT (Ctrl-C) is an interruption."""
        if sig == signal.SIGINT:
            self.interrupted = True
            log.warning("interrupted (Ctrl-C): stopping")
        self.stop.set()

    async def _shutdown(self) -> None:
        sup = self.pipeline.supervisor
        if (not self.opts.dry_run and self.vehicle is not None
                and sup.state in (State.ENGAGED, State.STOPPING, State.HANDING_BACK)):
            log.warning("shutting down while in control: requesting hold")
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.vehicle.hold(), 3.0)
        if self.sink is not None:
            await self.sink.drain()
        if self.vehicle is not None:
            with contextlib.suppress(Exception):
                await self.vehicle.close()
        with contextlib.suppress(Exception):
            self.telemetry.close()
        try:
            self.recorder_stats = self.blackbox.close()
        except Exception as e:  # the flight is over; its log must not turn it into a failure
            log.warning("flight recorder did not close cleanly: %s", e)

    def _summary(self, wall: float, cpu: float) -> Summary:
        s = self.stats
        sup = self.pipeline.supervisor
        rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return Summary(
            revolutions=s.revolutions, commands=s.commands, safety_events=s.safety_events,
            transitions=s.transitions, interrupted=self.interrupted,
            latency_ms_p50=s.latency(50), latency_ms_p99=s.latency(99),
            policy_commands=s.policy_commands, requests=s.requests,
            policy_failures=s.policy_failures, lidar_faults=s.lidar_faults,
            final_state=sup.state.value,
            distance_m=sup.distance_along() if math.isfinite(sup.distance_along()) else 0.0,
            inference_ms_p50=self.policy.timing()["inference_ms_p50"] if self.policy else 0.0,
            cpu_s=cpu, wall_s=wall, max_rss_mb=rss_kb / 1024.0,
            obstacle_messages=self.obstacle_messages,
            flight_logs=flight_files(self.recorder_stats),
            recorder_dropped=int(self.recorder_stats.get("dropped", 0) or 0),
            odometry=self.pipeline.odometry_record(),
            events=[e.as_dict() for e in s.events])


def run(cfg: Config, opts: RunOptions) -> Summary:
    """Run the daemon (or a dry-run) to completion; see :class:`Daemon`."""
    return asyncio.run(Daemon(cfg, opts).run())


def default_status_stream() -> TextIO | None:
    """The live status line goes to stderr (a terminal or the journal)."""
    return sys.stderr if not os.environ.get("FLIGHTD_NO_STATUS") else None
