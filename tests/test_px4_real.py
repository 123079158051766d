"""The daemon against PX4's own flight stack: PX4 SITL (SIH quadrotor, headless), a child
process of each test, with the real flightd process, the virtual RPLIDAR cast at PX4's ground
truth, and a ground-station pilot with a virtual RC.

What is asserted is what the *vehicle* saw: PX4's modes (its heartbeats), the setpoints and
commands flightd sent (the relay's log), the true altitude. PX4 SITL is found through
``$PX4_SITL_DIR`` (a build's directory holding ``bin/px4`` and ``etc/``); without it the tests
skip. They run one PX4 at a time: SIH's physics runs on the wall clock.
"""

from __future__ import annotations

import os
import time

import pytest
import testlib

from forestsim.sim.config import WorldConfig
from forestsim.sitl.demo import Flight
from forestsim.sitl.pilot import PilotPlan
from forestsim.sitl.real_px4 import PX4_DIR_ENV, Px4SitlError, RealPX4, find_px4, instance_ports
from forestsim.sitl.world import SitlOptions, free_udp_port

needs_px4 = testlib.needs_px4()

SPARSE = WorldConfig().with_(forest={"trees_per_cell": (8, 12)})
SLACK_S = 0.7  # scheduling slack on a loaded 2-core machine, on top of a deadline
ARM, TAKEOFF = 400, 22  # MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_NAV_TAKEOFF


def _opts(**kw) -> SitlOptions:
    base = dict(seed=0, episode=1, world=SPARSE, goal_m=100.0, max_time_s=120.0, px4="real",
                engage_timeout_s=90.0)
    return SitlOptions(**{**base, **kw})


def _moving(sp, eps: float = 1e-3) -> bool:
    return abs(sp.vx) > eps or abs(sp.vy) > eps


def _offboard_entries(flight: Flight, after: float) -> list:
    return [m for m in flight.world.vehicle.mode_log() if m.t > after and m.mode == "OFFBOARD"]


def _mode_change(flight: Flight, after: float, timeout_s: float, what: str,
                 pred=lambda m: m.mode != "OFFBOARD"):
    """The first mode change after ``after`` that matches ``pred``."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        for m in flight.world.vehicle.mode_log():
            if m.t > after and pred(m):
                return m
        time.sleep(0.05)
    modes = [(round(m.t - after, 2), m.mode) for m in flight.world.vehicle.mode_log()]
    raise AssertionError(f"{what}: no such mode change within {timeout_s:g} s; modes {modes}"
                         f"\n{flight.daemon.stderr()[-2500:]}")


def _flip_and_fly(flight: Flight, seconds: float = 1.5) -> float:
    """The pilot flips to OFFBOARD; returns when the policy has flown ``seconds``."""
    t0 = time.monotonic()
    flight.world.pilot("offboard")
    m = _mode_change(flight, t0, 8.0, "pilot's OFFBOARD flip", lambda m: m.mode == "OFFBOARD")
    time.sleep(seconds)
    assert flight.world.vehicle.mode == "OFFBOARD", flight.daemon.stderr()[-2000:]
    assert any(_moving(s) for s in flight.world.vehicle.setpoints(m.t)), \
        "the policy never commanded a velocity"
    return m.t


# ----------------------------------------------------------------------------- bad input
def test_missing_px4_names_the_variable_and_the_flag(monkeypatch, tmp_path):
    monkeypatch.delenv(PX4_DIR_ENV, raising=False)
    with pytest.raises(Px4SitlError, match=rf"{PX4_DIR_ENV}.*--px4-dir"):
        find_px4()
    with pytest.raises(Px4SitlError, match=r"--px4-dir=.*no executable bin/px4"):
        find_px4(tmp_path)


def test_sitl_cli_without_px4_is_one_line_and_status_2(monkeypatch, capsys):
    from forestsim.cli import main

    monkeypatch.delenv(PX4_DIR_ENV, raising=False)
    assert main(["sitl", "demo", "--px4", "real"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and PX4_DIR_ENV in err[0], err


def test_px4_that_fails_to_boot_reports_the_end_of_its_log(tmp_path):
    d = tmp_path / "px4"
    (d / "bin").mkdir(parents=True)
    (d / "etc" / "init.d-posix").mkdir(parents=True)
    (d / "etc" / "init.d-posix" / "rcS").write_text("")
    exe = d / "bin" / "px4"
    exe.write_text("#!/bin/sh\necho 'INFO  [init] starting'\necho 'ERROR [init] simulator_sih "
                   "failed to start'\nexit 1\n")
    exe.chmod(0o755)
    v = RealPX4(free_udp_port(), px4_dir=d, boot_timeout_s=5.0)
    with pytest.raises(Px4SitlError, match=r"(?s)exited with status 1.*simulator_sih failed"):
        v.start()


def test_a_taken_px4_port_is_an_error_not_a_share(tmp_path):
    import socket

    n = 7
    taken = instance_ports(n)["gcs"]
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("0.0.0.0", taken))
    except OSError:
        pytest.skip(f"UDP {taken} is already in use here")
    try:
        d = tmp_path / "px4"
        (d / "bin").mkdir(parents=True)
        (d / "etc" / "init.d-posix").mkdir(parents=True)
        (d / "etc" / "init.d-posix" / "rcS").write_text("")
        (d / "bin" / "px4").write_text("#!/bin/sh\nsleep 30\n")
        (d / "bin" / "px4").chmod(0o755)
        with pytest.raises(Px4SitlError, match=f"instance {n}: UDP port.*{taken}.*in use"):
            RealPX4(free_udp_port(), px4_dir=d, instance=n).start()
    finally:
        s.close()


# ----------------------------------------------------------------------------- engagement
@needs_px4
def test_auto_engages_after_the_takeoff_when_started_before_px4_boots(make_flight):
    # systemd starts flightd at power-on, before PX4 is up. PX4 says "in air" 0.2 m into
    # the climb; flightd must wait until the take-off has finished.
    f = make_flight(_opts(), PilotPlan(engagement="auto"), order="daemon_first",
                    config={"geofence": {"forward_max_m": 4.0}})
    entry = _mode_change(f, 0.0, 60.0, "auto engagement", lambda m: m.mode == "OFFBOARD")
    modes = [m.mode for m in f.world.vehicle.mode_log() if m.t <= entry.t]
    assert "TAKEOFF" in modes and modes[-2] == "HOLD", modes  # AUTO.TAKEOFF, then LOITER
    alt = -f.world.vehicle.pose()[2]
    print(f"engaged at {alt:.2f} m (true altitude), {entry.t - f.world.t_start:.1f} s after "
          f"the world started; modes before: {modes}")
    assert alt > 1.5, f"engaged at {alt:.2f} m"
    assert not [c for c in f.world.vehicle.daemon_commands() if c[1] in (ARM, TAKEOFF)]
    # then the geofence (4 m forward): flightd stops and asks for HOLD, and auto never
    # takes control again
    hold = _mode_change(f, entry.t, 30.0, "geofence hold", lambda m: m.mode == "HOLD")
    kinds = [e["kind"] for e in f.daemon.events()]
    assert "geofence_breach" in kinds, kinds
    time.sleep(3.0)
    assert not _offboard_entries(f, hold.t), "re-engaged after the breach"
    assert f.daemon.events()[-1]["to"] == "locked_out"
    # PX4's estimate against SIH's truth in OFFBOARD, per axis of the command frame: what
    # tools/fit_px4_estimate.py fits the simulator's estimate model to
    est = f.world.vehicle.estimate_errors()
    assert est is not None and est["samples"] >= 20, est
    for k in ("forward_std_m_s", "left_std_m_s"):
        assert 0.0 < est[k] < 0.5, est
    assert abs(est["forward_mean_m_s"]) < 0.5 and abs(est["left_mean_m_s"]) < 0.5, est
    assert 0.0 <= est["velocity_m_s_p50"] < 0.5 and abs(est["yaw_mean_deg"]) < 45.0, est


@needs_px4
def test_auto_engages_a_px4_already_flying_and_survives_an_offboard_refusal():
    # PX4 is hovering before flightd starts (a daemon restart in the air). First every
    # setpoint is lost on the way, so PX4 refuses OFFBOARD; flightd keeps hovering and
    # retrying and PX4 holds. Then the link heals and flightd engages; the pilot's mode
    # switch takes over, and auto never re-engages.
    f = Flight(_opts(), PilotPlan(engagement="auto"), workdir=None)
    try:
        f.world.start()
        f.world.vehicle.run_script("arm@0.5,takeoff@armed+0.5")
        f.wait_for(lambda s: s["mode"] == "HOLD" and s["altitude"] > 2.0, 60.0, "hover")
        f.world.vehicle.drop_setpoints = True
        f.world.write_flightd_config(f.config_path, "auto")
        f.start_daemon()
        f.wait_daemon_ready()
        t_req = time.monotonic()
        f.wait_for(lambda s: any(c[1] == 176 for c in f.world.vehicle.daemon_commands()),
                   20.0, "flightd's OFFBOARD request")
        time.sleep(3.0)
        assert f.world.vehicle.mode == "HOLD"
        refused = [a for a in f.world.vehicle.acks_to_daemon() if a[1] == 176 and a[2] != 0]
        assert refused, f.world.vehicle.acks_to_daemon()
        f.world.vehicle.drop_setpoints = False
        entry = _mode_change(f, t_req, 20.0, "engagement after the refusal",
                             lambda m: m.mode == "OFFBOARD")
        time.sleep(1.5)
        t_sw = time.monotonic()
        f.world.pilot("mode", "POSCTL")
        m = _mode_change(f, t_sw, 5.0, "pilot's mode switch")
        assert m.mode == "POSCTL"
        late = [s for s in f.world.vehicle.setpoints(m.t + 1.0 + SLACK_S) if _moving(s)]
        time.sleep(3.0)
        assert not _offboard_entries(f, m.t), "re-engaged after the pilot took over"
        assert not late, f"moving setpoints {late[0].t - m.t:.2f} s after the takeover"
        assert entry.t > t_req
    finally:
        f.stop()
        f.cleanup()


@needs_px4
def test_pilot_engagement_and_the_fault_suite_on_one_flight(make_flight):
    # pilot engagement: flightd never arms, never takes off, takes control only on the
    # pilot's switch. Then each fault in turn, from a fresh engagement; each must end in the
    # safe outcome with no engagement that the pilot did not make.
    f = make_flight(_opts(), PilotPlan(engagement="pilot"))
    v = f.world.vehicle
    f.wait_for(lambda s: s["mode"] == "OFFBOARD", 60.0, "the pilot's first OFFBOARD")
    assert not [c for c in v.daemon_commands() if c[1] in (ARM, TAKEOFF)]
    time.sleep(1.5)
    stale, hover = 0.3, 1.0  # flightd's lidar.stale_timeout_s and safety.fault_hover_s

    def safe_after(t0: float, deadline_s: float, what: str, modes=("HOLD",),
                   moving_s: float | None = None) -> float:
        """PX4 in a safe mode within ``deadline_s`` (+ slack); with ``moving_s``, flightd's
        last moving setpoint within that (+ slack)."""
        m = _mode_change(f, t0, deadline_s + 4.0, what)
        last = max((s.t for s in v.setpoints(t0) if _moving(s)), default=t0)
        print(f"{what}: {m.mode} {m.t - t0:.2f} s after the fault; last moving setpoint "
              f"{last - t0:.2f} s after it")
        assert m.mode in modes, (what, m)
        assert m.t - t0 <= deadline_s + SLACK_S, (what, m.t - t0)
        if moving_s is not None:
            assert last - t0 <= moving_s + SLACK_S, (what, "moving setpoint", last - t0)
        return m.t

    # 1. RC override by the sticks (COM_RC_OVERRIDE bit 1)
    t0 = time.monotonic()
    v.pilot("sticks", "2")
    # PX4's own reaction (RC processing, its 1 Hz heartbeat) is not flightd's: 3 s
    t_m = safe_after(t0, 3.0, "stick override", ("POSCTL",))
    time.sleep(2.5)
    assert not _offboard_entries(f, t_m)
    assert not [s for s in v.setpoints(t_m + 1.0 + SLACK_S) if _moving(s)]
    # 2-4. LiDAR stall, garbage, unplug: hover, then HOLD
    for fault, clear in (
        (lambda: f.world.lidar_stall(3.0), lambda: None),
        (lambda: f.world.lidar_garbage(0.3), lambda: f.world.lidar_garbage(0.0)),
        (lambda: f.world.lidar_unplug(3.0), lambda: None),
    ):
        _flip_and_fly(f)
        t0 = time.monotonic()
        fault()
        # flightd: hover within stale + one revolution; PX4: HOLD after flightd's hover
        # time and request, seen at PX4's next 1 Hz heartbeat
        t_m = safe_after(t0, stale + hover + 1.0 + 0.5, "LiDAR fault", moving_s=stale + 0.3)
        time.sleep(1.0)
        clear()
        time.sleep(2.5)
        assert not _offboard_entries(f, t_m)
    # 5. the MAVLink link lost for 3 s: PX4's offboard-loss failsafe (COM_OF_LOSS_T 1 s,
    #    COM_OBL_RC_ACT 0 = Position). Restored: flightd reconnects and streams hover, which
    #    makes PX4 itself return to the pilot's intended OFFBOARD (its failsafe clears).
    #    flightd did not see that switch being made, so it flies nothing and asks for HOLD.
    _flip_and_fly(f)
    engaged_before = [e["kind"] for e in f.daemon.events()].count("engaged")
    t0 = time.monotonic()
    f.world.set_link(False)
    # COM_OF_LOSS_T, then the mode seen at PX4's next 1 Hz heartbeat
    t_m = safe_after(t0, 1.0 + 1.0, "offboard-loss failsafe", ("POSCTL",))
    time.sleep(3.0 - (time.monotonic() - t0))
    t_up = time.monotonic()
    f.world.set_link(True)
    time.sleep(5.0)
    kinds = [e["kind"] for e in f.daemon.events()]
    assert kinds.count("engaged") == engaged_before, kinds  # no engagement of the policy
    assert not [s for s in v.setpoints(t_up) if _moving(s)], "policy velocity after restore"
    assert v.mode in ("HOLD", "POSCTL"), v.mode
    if _offboard_entries(f, t_m):  # PX4 restored OFFBOARD: flightd handed it back
        assert "unexpected_offboard" in kinds, kinds
    # 6. the daemon killed mid-flight: PX4's failsafe. The restarted daemon's hover stream
    #    again lets PX4 return to OFFBOARD by itself; the new daemon never flies the policy.
    _flip_and_fly(f)
    t0 = time.monotonic()
    f.daemon.kill()
    safe_after(t0, 1.0 + 1.0, "failsafe after the daemon died", ("POSCTL",))
    f.start_daemon()
    f.wait_daemon_ready()
    t_new = time.monotonic()
    time.sleep(5.0)
    kinds = [e["kind"] for e in f.daemon.events()]
    assert "engaged" not in kinds, kinds
    assert not [s for s in v.setpoints(t_new) if _moving(s)], "policy velocity after restart"
    assert v.mode in ("HOLD", "POSCTL"), v.mode
    assert not [c for c in v.daemon_commands() if c[1] in (ARM, TAKEOFF)]


@needs_px4
def test_demo_json_on_the_real_px4(tmp_path):
    # `forestsim sitl demo --px4 real --json` prints the same verdict keys as the virtual one
    import json
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-m", "forestsim.cli", "sitl", "demo", "--px4", "real", "--seed", "0",
         "--episode", "1", "--goal", "4", "--json", "--engagement", "auto"],
        capture_output=True, text=True, timeout=150, env={**os.environ})
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(r) == {"outcome", "distance_m", "time_s", "min_clearance_m", "engaged_s"}
    assert r["engaged_s"] > 0, r
