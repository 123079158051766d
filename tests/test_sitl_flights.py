"""Closed-loop SITL flights: the real flightd process against the virtual PX4 (MAVLink/UDP,
real mavsdk) and the virtual RPLIDAR (real pyserial on a pty), in a forest.

The forest: ``SPARSE`` (8–12 trees per 16 m cell instead of the paper's 30–60) and
evaluation forest 0/1, where the placeholder reflex policy and a trained policy both fly
10 m forward cleanly (pure-sim probe: 12 s, 3.2 m clearance). The fault tests use the same
forest with a far goal, so the policy is still flying when the fault comes.

What is asserted are the safety properties as the *vehicle* sees them (its receive-time
stamped setpoint log and mode log). Deadlines from the spec (one telemetry period, 300 ms)
are asserted with slack for a loaded 2-core CI machine; the measured values are printed
(``pytest -s``) and the benchmark reports them properly.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from forestsim.sim.config import WorldConfig
from forestsim.sitl.demo import Flight
from forestsim.sitl.pilot import PilotPlan
from forestsim.sitl.world import SitlOptions

pytestmark = pytest.mark.slow

SPARSE = WorldConfig().with_(forest={"trees_per_cell": (8, 12)})
EASY = dict(seed=0, episode=1, world=SPARSE)
SLACK_S = 0.5  # scheduling slack on a loaded machine, on top of a spec deadline


def _opts(goal: float = 30.0, **kw) -> SitlOptions:
    return SitlOptions(goal_m=goal, max_time_s=60.0, **{**EASY, **kw})


def _moving(sp, eps: float = 1e-3) -> bool:
    return abs(sp.vx) > eps or abs(sp.vy) > eps


def _mode_changes(flight: Flight, after: float) -> list:
    return [m for m in flight.world.vehicle.mode_log() if m.t > after]


def _engage_and_fly(flight: Flight, seconds: float = 2.0) -> float:
    flight.wait_engaged(40.0)
    t_engaged = time.monotonic()
    flight.wait_for(lambda s: time.monotonic() - t_engaged > seconds, seconds + 5, "flying")
    assert flight.world.status()["mode"] == "OFFBOARD", flight.daemon.stderr()[-2000:]
    assert any(_moving(s) for s in flight.world.vehicle.setpoints(t_engaged)), \
        "the policy never commanded a velocity"
    return t_engaged


def test_forest_flight_reaches_the_goal(make_flight):
    # telemetry on, Zenoh in peer mode with nobody to talk to (the field without a laptop)
    f = make_flight(_opts(goal=10.0), PilotPlan(engagement="pilot"), telemetry=True)
    f.wait_engaged(40.0)
    reason = f.run_to_outcome(60.0)
    r = f.world.result()
    assert r["outcome"] == "success", (reason, f.daemon.stderr()[-3000:])
    assert r["distance_m"] >= 10.0
    assert r["min_clearance_m"] > 0.0
    assert 0 < r["engaged_s"] <= r["time_s"] + 0.1
    kinds = [e["kind"] for e in f.daemon.events()]
    assert "engaged" in kinds
    print("success flight:", r)


def test_zenoh_absent_flight_unaffected(make_flight, tmp_path: Path):
    # telemetry enabled in the config, but the zenoh module cannot be imported at all
    shim = tmp_path / "nozenoh"
    shim.mkdir()
    (shim / "zenoh.py").write_text("raise ImportError('zenoh is not installed (test shim)')\n")
    env = {"PYTHONPATH": os.pathsep.join([str(shim), os.environ.get("PYTHONPATH", "")])}
    f = make_flight(_opts(goal=6.0), PilotPlan(engagement="auto"), telemetry=True, env=env)
    f.wait_engaged(40.0)
    f.run_to_outcome(50.0)
    assert f.world.result()["outcome"] == "success", f.daemon.stderr()[-3000:]
    assert "zenoh is not importable" in f.daemon.stderr()


@pytest.mark.parametrize("how", ["sticks", "mode_switch"])
def test_rc_override_stops_commanding_and_never_retakes(make_flight, how):
    plan = (PilotPlan(engagement="pilot", sticks_after_s=2.5) if how == "sticks"
            else PilotPlan(engagement="auto", mode_switch_after_s=2.5))
    f = make_flight(_opts(), plan)
    f.wait_engaged(40.0)
    st = f.wait_for(lambda s: s["mode"] == "POSCTL", 15.0, "the pilot's override")
    t_override = next(m.t for m in f.world.vehicle.mode_log() if m.mode == "POSCTL")
    assert st["engaged"]
    time.sleep(3.0)  # watch: nobody takes control back
    sps = f.world.vehicle.setpoints()
    last_policy = max((s.t for s in sps if _moving(s)), default=0.0)
    stop_delay = last_policy - t_override
    print(f"{how}: last moving setpoint {stop_delay * 1e3:.0f} ms after the override")
    # one telemetry period: the flight mode travels in HEARTBEAT (1 Hz). In ``pilot`` the
    # daemon replaces the policy velocity with a hover stream at once (measured ~1 ms); in
    # ``auto`` it stops calling MAVSDK, whose 20 Hz repeater resends the last setpoint
    # until its own watchdog notices the mode (measured ~0.5 s; PX4 ignores them in POSCTL)
    assert stop_delay < 1.0
    assert all(m.mode != "OFFBOARD" for m in _mode_changes(f, t_override))
    assert f.world.status()["mode"] == "POSCTL"
    kinds = [e["kind"] for e in f.daemon.events()]
    assert "rc_override" in kinds and kinds.count("engaged") == 1


def test_geofence_breach_stops_and_holds(make_flight):
    f = make_flight(_opts(), PilotPlan(engagement="auto"),
                    config={"geofence": {"forward_max_m": 4.0, "margin_m": 0.5}})
    f.wait_engaged(40.0)
    f.wait_for(lambda s: s["mode"] == "HOLD", 30.0, "hold after the geofence breach")
    time.sleep(1.0)
    st = f.world.status()
    assert st["mode"] == "HOLD"
    assert st["x"] < 4.0  # stopped inside the fence (breach declared at 3.5 m)
    holds = [m for m in f.world.vehicle.mode_log() if m.mode == "HOLD" and m.t > 0]
    assert holds and "DO_SET_MODE" in holds[-1].reason  # the daemon asked for it
    kinds = [e["kind"] for e in f.daemon.events()]
    assert "geofence_breach" in kinds


@pytest.mark.parametrize("fault", ["unplug", "garbage", "stall"])
def test_lidar_fault_hover_then_hold(make_flight, fault):
    f = make_flight(_opts(), PilotPlan(engagement="auto"))
    _engage_and_fly(f, 2.0)
    t_fault = time.monotonic()
    if fault == "unplug":
        f.world.lidar_unplug()
    elif fault == "garbage":
        f.world.lidar_garbage(0.3)
    else:
        f.world.lidar_stall(30.0)
    f.wait_for(lambda s: s["mode"] == "HOLD", 15.0, f"hold after LiDAR {fault}")
    t_hold = next(m.t for m in _mode_changes(f, t_fault) if m.mode == "HOLD")
    after = f.world.vehicle.setpoints(t_fault)
    hover = [s for s in after if not _moving(s) and s.t < t_hold]
    assert hover, "no hover setpoint between the fault and the hold"
    t_hover = hover[0].t
    last_moving = max((s.t for s in after if _moving(s)), default=t_fault)
    print(f"LiDAR {fault}: hover {1e3 * (t_hover - t_fault):.0f} ms, last moving "
          f"{1e3 * (last_moving - t_fault):.0f} ms, hold {1e3 * (t_hold - t_fault):.0f} ms "
          "after the fault")
    # detection within the stale timeout (0.3 s), the hover within 300 ms of it
    assert last_moving - t_fault < 0.3 + 0.3 + SLACK_S
    assert t_hold > t_hover
    assert all(m.mode != "OFFBOARD" for m in _mode_changes(f, t_hold))
    kinds = {e["kind"] for e in f.daemon.events()}
    assert kinds & {"lidar_stale", "lidar_fault"}, f.daemon.events()


def test_mavlink_link_lost_and_restored(make_flight):
    f = make_flight(_opts(), PilotPlan(engagement="auto"))
    _engage_and_fly(f, 2.0)
    t_down = time.monotonic()
    f.world.set_link(False)
    time.sleep(3.0)  # > COM_OF_LOSS_T (1 s) and > flightd's link timeout (1 s)
    assert f.world.status()["mode"] == "POSCTL"  # PX4's offboard-loss failsafe
    hb_before = f.world.vehicle.received_counts().get("HEARTBEAT", 0)
    t_up = time.monotonic()
    f.world.set_link(True)
    f.wait_for(lambda s: f.world.vehicle.received_counts().get("HEARTBEAT", 0) > hb_before + 1,
               10.0, "the daemon talking MAVLink again")
    time.sleep(2.0)
    assert all(m.mode != "OFFBOARD" for m in _mode_changes(f, t_down))
    stale = [s.t - t_up for s in f.world.vehicle.setpoints(t_up) if _moving(s)]
    print(f"link restored: stale moving setpoints for {1e3 * max(stale, default=0):.0f} ms")
    # The daemon stopped commanding when it lost the link, but MAVSDK's 20 Hz repeater kept
    # the last policy velocity and delivers it when the link returns, until the first
    # HEARTBEAT (POSCTL) reaches it. PX4 (here in POSCTL) ignores them; see docs/sitl.md.
    assert max(stale, default=0.0) < 1.0
    assert f.daemon.poll() is None  # still running, reconnected
    kinds = [e["kind"] for e in f.daemon.events()]
    assert "link_lost" in kinds and kinds.count("engaged") == 1


def test_daemon_killed_and_restarted_does_not_retake_control(make_flight):
    f = make_flight(_opts(), PilotPlan(engagement="pilot"))
    _engage_and_fly(f, 2.0)
    t_kill = time.monotonic()
    f.daemon.kill()
    f.wait_for(lambda s: s["mode"] == "POSCTL", 5.0, "PX4 offboard-loss failsafe")
    first = f.daemon
    f.start_daemon()
    f.wait_daemon_ready()
    time.sleep(3.0)
    assert all(m.mode != "OFFBOARD" for m in _mode_changes(f, t_kill))
    assert f.world.status()["mode"] == "POSCTL"
    t_restart = f.daemon.t_start
    assert not any(_moving(s) for s in f.world.vehicle.setpoints(t_restart))
    kinds = [e["kind"] for e in f.daemon.events()]
    assert "standby" in kinds and "engaged" not in kinds, f.daemon.events()
    assert first.poll() is not None
