"""The daemon's parts in-process: pipeline, sink, simulated vehicle, abort, TaskGroup shim."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest
from testlib import write_model

from flightd.app import (
    Daemon,
    Pipeline,
    RunOptions,
    _GatherGroup,
)
from flightd.config import SHIPPED_POLICY, defaults
from flightd.contract import PolicyContract
from flightd.control import Velocity
from flightd.dryrun import DryRunVehicle
from flightd.policy import Policy
from flightd.replay import Revolution
from flightd.safety import Command, Decision, Request, State
from flightd.sink import Stats, VehicleSink


def rev(t: float = 0.0, d: float = 5.0) -> Revolution:
    a = np.arange(0, 360, 0.5)
    return Revolution(t, a, np.full(a.shape, d))


def test_a_velocity_policy_waits_for_the_first_vehicle_state_without_a_failure() -> None:
    from flightd.config import SHIPPED_POLICY

    cfg = defaults()
    pol = Policy(SHIPPED_POLICY, cfg.perception_config())
    assert pol.needs_velocity
    p = Pipeline(cfg, pol)
    ds = p.on_revolution(rev(), 0.0)
    assert p.stats.policy_failures == 0 and len(ds) == 1
    assert all(d.command != Command.POLICY for d in ds)
    assert not pol.inference_ms  # not run at all


def test_pipeline_feeds_the_supervisor_and_flags_nan(tmp_path: Path) -> None:
    cfg = defaults()
    nan = Policy(write_model(tmp_path / "n.onnx", PolicyContract(), add_nan=True),
                 cfg.perception_config())
    p = Pipeline(cfg, nan)
    ds = p.on_revolution(rev(), 0.0)
    assert p.stats.policy_failures == 1 and len(ds) == 2
    assert p.stats.nearest_m == pytest.approx(5.0)
    empty = Revolution(0.1, np.zeros(0), np.zeros(0))
    p.on_revolution(empty, 0.1)
    assert p.stats.lidar_faults == 1


def test_sink_sends_setpoints_and_requests_but_nothing_for_none() -> None:
    async def go() -> DryRunVehicle:
        veh = DryRunVehicle(defaults())
        published: list[tuple[str, dict]] = []
        sink = VehicleSink(veh, Stats(), lambda k, p: published.append((k, p)))
        await sink.apply(Decision(State.IDLE, Command.NONE, None))
        assert veh.setpoints == 0
        await sink.apply(Decision(State.ENGAGED, Command.POLICY, Velocity(0.5, 0.1, 0.0, 0.0)),
                         t_rev=0.0)
        await sink.apply(Decision(State.STOPPING, Command.HOVER, Velocity(), Request.HOLD))
        await sink.drain()
        assert veh.cmd == (0.0, 0.0, 0.0, 0.0) and veh.setpoints == 2
        assert veh.requests == ["hold"] and veh.s.flight_mode == "HOLD"
        assert [k for k, _ in published] == ["command", "command"]
        assert sink.stats.policy_commands == 1 and len(sink.stats.latency_ms) == 1
        return veh

    asyncio.run(go())


def test_dry_run_vehicle_pilot_engages_after_stream_and_integrates() -> None:
    clock = [0.0]
    assert DryRunVehicle(defaults()).engage_after == defaults().safety.pilot_switch_after_s + 0.5
    veh = DryRunVehicle(defaults(), pilot_engage_after_s=1.0, clock=lambda: clock[0])
    assert veh._advance().flight_mode == "POSCTL"
    asyncio.run(veh.set_velocity_body_flu(1.0, 0.0, 0.0, 0.0))
    clock[0] = 0.5
    assert veh._advance().flight_mode == "POSCTL"
    clock[0] = 1.0
    assert veh._advance().flight_mode == "OFFBOARD"
    for i in range(1, 31):
        clock[0] = 1.0 + 0.1 * i
        s = veh._advance()
    assert s.north_m > 2.0 and abs(s.east_m) < 1e-9  # yaw 0: forward is north
    with pytest.raises(ValueError):
        asyncio.run(veh.set_velocity_body_flu(math.nan, 0.0, 0.0, 0.0))


class AbortingTelemetry:
    """Stands in for flightd.telemetry.Telemetry: its abort flag goes up after 40 published
    commands (real Telemetry sets it from a zenoh sample on flightd/<id>/abort)."""

    def __init__(self) -> None:
        self.abort_requested = False
        self.abort_reason = ""
        self.kinds: list[str] = []

    def publish(self, kind: str, payload: dict) -> None:
        self.kinds.append(kind)
        if kind == "command" and self.kinds.count("command") == 40:
            self.abort_requested, self.abort_reason = True, "operator"

    def close(self) -> None:
        pass


def test_abort_flag_stops_and_locks_out() -> None:
    d = Daemon(defaults(), RunOptions(dry_run=True, speed=0.0, telemetry=False))
    tel = AbortingTelemetry()
    d._open_side_channels = lambda: setattr(d, "telemetry", tel)  # type: ignore[method-assign]
    s = asyncio.run(d.run())
    kinds = [e["kind"] for e in s.events]
    assert "engaged" in kinds and "abort" in kinds
    assert s.final_state == "locked_out"
    assert "event" in tel.kinds and "command" in tel.kinds and "vehicle" in tel.kinds


def test_gather_group_shim_cancels_siblings_on_error() -> None:
    async def go() -> None:
        async def boom() -> None:
            await asyncio.sleep(0.01)
            raise RuntimeError("boom")

        async def forever() -> None:
            await asyncio.sleep(100)

        g = _GatherGroup()
        with pytest.raises(RuntimeError, match="boom"):
            async with g:
                g.create_task(boom())
                slow = g.create_task(forever())
        assert slow.cancelled()

    asyncio.run(go())


def test_shipped_policy_path_is_the_default() -> None:
    assert defaults().policy.resolved_path == SHIPPED_POLICY and SHIPPED_POLICY.is_file()


# ----------------------------------------------------------------------------- first hour
class RecordingNotifier:
    def __init__(self) -> None:
        self.calls: list[str] = []

    def __getattr__(self, name: str):
        return lambda *a, **k: self.calls.append(name)


def test_repeated_errors_are_one_line_then_a_count_every_10_s() -> None:
    import logging

    from flightd.lograte import RepeatLimiter

    now = [0.0]
    lim = RepeatLimiter(10.0, clock=lambda: now[0])
    logger = logging.getLogger("test.lograte")
    logger.propagate = False
    got: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda r: got.append(r.getMessage())  # type: ignore[method-assign]
    logger.addHandler(handler)
    logger.addFilter(lim)
    for k in range(500):  # 20 per second for 25 s
        now[0] = k / 20
        logger.warning("Sending message failed")
    assert got == ["Sending message failed",
                   "Sending message failed (and 199 more like it since the last)",
                   "Sending message failed (and 199 more like it since the last)"]
    assert lim.log(logger, logging.ERROR, "k", "once %s", 1) and not lim.log(logger, 40, "k", "x")
    assert lim.end("k") == 1


def test_mavsdk_lines_at_full_rate_are_logged_once(caplog) -> None:
    from flightd.vehicle import _mavsdk_log

    with caplog.at_level("INFO", logger="flightd.mavsdk"):
        for _ in range(40):
            _mavsdk_log.warning("Sending message failed")
    assert [r.getMessage() for r in caplog.records] == ["Sending message failed"]


def test_a_missing_lidar_port_is_said_at_once_and_ready_waits_for_the_lidar(caplog) -> None:
    from flightd.config import with_overrides

    port = "/dev/ttyNO_SUCH_LIDAR"
    cfg = with_overrides(defaults(), lidar={"port": port})
    d = Daemon(cfg, RunOptions(dry_run=False, telemetry=False))
    d.notifier = RecordingNotifier()
    d.sink = VehicleSink(DryRunVehicle(cfg), d.stats, d.publish)

    async def go() -> None:
        task = asyncio.get_running_loop().create_task(d._lidar_task())
        await asyncio.sleep(2.5)
        d.stop.set()
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    with caplog.at_level("WARNING", logger="flightd"):
        asyncio.run(go())
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert d.stats.lidar_faults >= 2 and len(errors) == 1  # at once, then every 10 s
    assert port in errors[0] and "No such file" in errors[0] and "will not fly" in errors[0]
    assert "ready" not in d.notifier.calls  # READY=1 means the LiDAR is up


def test_dry_run_status_shows_progress_the_end_and_only_real_safety_events() -> None:
    import io

    out = io.StringIO()
    d = Daemon(defaults(), RunOptions(dry_run=True, speed=0.0, telemetry=False, status=out))
    d._open_side_channels = lambda: setattr(d, "notifier", RecordingNotifier())  # type: ignore
    s = asyncio.run(d.run())
    last = out.getvalue().strip().splitlines()[-1]
    assert f"rev {s.revolutions:4d}/{s.revolutions} |" in last and "recording ended" in last
    assert s.transitions >= 2 and s.safety_events == 0  # standby, engaged: a normal flight
    assert "safety events 0" in last and not s.interrupted
    assert d.notifier.calls.count("ready") == 1
