"""The SITL world without the daemon: forests, frames, the virtual LiDAR's ranges through the
real driver, the referee's verdicts, the pilot plans and the command line."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

from forestsim.learn.env import EVAL_DOMAIN
from forestsim.sim.config import WorldConfig
from forestsim.sim.world import BatchWorld
from forestsim.sitl.pilot import PilotPlan
from forestsim.sitl.world import SitlOptions, SitlWorld, WorldControl, forest_for


def test_forest_is_the_evaluation_forest():
    cfg = WorldConfig()
    for k in (0, 3):
        bw = BatchWorld(replace(cfg, task=replace(cfg.task, goal_x_m=48.0)), 1)
        bw.reset_env(0, np.random.SeedSequence([EVAL_DOMAIN, 7, k]))
        xy, r = bw.forest_of(0)
        sxy, sr = forest_for(replace(cfg, task=replace(cfg.task, goal_x_m=12.0)), 7, k)
        np.testing.assert_array_equal(sxy, xy)
        np.testing.assert_array_equal(sr, r)


def test_ranges_match_the_simulator_at_the_start():
    cfg = WorldConfig()
    w = SitlWorld(SitlOptions(seed=0, episode=2, goal_m=10.0, world=cfg))
    bw = BatchWorld(replace(cfg, task=replace(cfg.task, goal_x_m=48.0)), 1)
    bw.reset_env(0, np.random.SeedSequence([EVAL_DOMAIN, 0, 2]))
    rev = bw.last_rev
    mine = w._range_fn(rev.angle_cw_deg[0], 0.0)
    np.testing.assert_allclose(mine, rev.distance_m[0], atol=1e-9)


@pytest.mark.parametrize("yaw_deg, expect_cw", [(0.0, 90.0), (90.0, 0.0), (180.0, 270.0)])
def test_frames_a_tree_to_the_east(yaw_deg, expect_cw):
    # one tree 5 m east of the start = forest (0, -5): to the right when facing north
    w = SitlWorld(SitlOptions(goal_m=10.0), trees=(np.array([[0.0, -5.0]]), np.array([0.3])))
    w.vehicle.set_pose(0.0, 0.0, -2.0, yaw_deg)
    angles = np.arange(0.0, 360.0, 1.0)
    r = w._range_fn(angles, 0.0)
    assert angles[np.argmin(np.where(r > 0, r, np.inf))] == expect_cw
    assert r.min(initial=np.inf, where=r > 0) == pytest.approx(4.7, abs=1e-9)


def test_the_driver_reads_the_forest_from_the_pty():
    from rplidar_driver import Lidar

    w = SitlWorld(SitlOptions(goal_m=10.0, personality="A2M12"),
                  trees=(np.array([[3.0, 0.0]]), np.array([0.5])))
    with w:
        w.vehicle.set_pose(0.0, 0.0, -2.0, 0.0)
        with Lidar(w.lidar_path) as lidar:
            scans = [s for _, s in zip(range(3), lidar.iter_scans())]
    s = scans[-1]
    ahead = (np.minimum(s.angle_deg, 360.0 - s.angle_deg) < 2.0) & (s.distance_m > 0)
    assert ahead.any()
    np.testing.assert_allclose(s.distance_m[ahead], 2.5, atol=0.02)  # 3 m − 0.5 m radius
    assert np.all(s.distance_m[(s.angle_deg > 30) & (s.angle_deg < 330)] == 0.0)  # open


def _wait_outcome(w: SitlWorld, timeout_s: float = 5.0) -> str:
    t_end = time.monotonic() + timeout_s
    while w.status()["outcome"] == "running" and time.monotonic() < t_end:
        time.sleep(0.02)
    return w.status()["outcome"]


def test_referee_collision_crashes_the_vehicle():
    trees = (np.array([[4.0, 0.0]]), np.array([0.4]))
    with SitlWorld(SitlOptions(goal_m=10.0), trees=trees) as w:
        w.pilot("arm")
        w.vehicle.set_pose(3.0, 0.0, -2.0)
        time.sleep(0.1)
        w.vehicle.set_pose(4.5, 0.0, -2.0)  # jumped through the trunk: swept test catches it
        assert _wait_outcome(w) == "collision"
        assert "hit the tree at (4.0, 0.0)" in w.status()["reason"]
        assert not w.vehicle.armed


@pytest.mark.parametrize("north, east, outcome", [(10.5, 0.0, "success"),
                                                  (2.0, 16.5, "out_of_bounds"),
                                                  (-16.5, 0.0, "out_of_bounds")])
def test_referee_goal_and_bounds(north, east, outcome):
    with SitlWorld(SitlOptions(goal_m=10.0), trees=(np.zeros((0, 2)), np.zeros(0))) as w:
        w.pilot("arm")
        w.vehicle.set_pose(north, east, -2.0)
        assert _wait_outcome(w) == outcome
        assert w.result()["outcome"] == outcome


def test_flightd_config_is_valid_for_flightd(tmp_path):
    from flightd.config import load_config

    w = SitlWorld(SitlOptions(goal_m=12.0), trees=(np.zeros((0, 2)), np.zeros(0)))
    p = w.write_flightd_config(tmp_path / "f.yaml", "auto", geofence={"forward_max_m": 5.0})
    cfg = load_config(p)
    assert cfg.vehicle.engagement == "auto" and cfg.vehicle.url == w.url
    assert cfg.goal.distance_m == 13.0 and cfg.geofence.forward_max_m == 5.0


def test_pilot_plans():
    assert PilotPlan().script() == "arm@0.5,takeoff:2.5@armed+0.5,offboard@airborne+3"
    s = PilotPlan(engagement="auto", sticks_after_s=2, mode_switch_after_s=4).script()
    assert "offboard@" not in s and "sticks:1@offboard+2" in s and "mode:POSCTL@offboard+4" in s
    assert len(PilotPlan(sticks_after_s=1).steps()) == 4
    with pytest.raises(ValueError, match="engagement"):
        PilotPlan(engagement="manual")
    with pytest.raises(ValueError, match="unknown flight mode"):
        PilotPlan(mode_switch_to="WARP")
    with pytest.raises(ValueError, match="personality"):
        SitlOptions(personality="A3")


def test_cli_user_errors_are_one_line():
    for args, msg in ((["--goal", "-1"], "--goal"), (["--policy", "/nonexistent.onnx"],
                                                      "policy file not found")):
        p = subprocess.run([sys.executable, "-m", "forestsim.cli", "sitl", "demo", *args],
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 2
        assert msg in p.stderr and "Traceback" not in p.stderr


def test_world_process_with_control_port():
    p = subprocess.Popen([sys.executable, "-m", "forestsim.cli", "sitl", "world", "--seed", "1",
                          "--no-pilot"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    try:
        ready = json.loads(p.stdout.readline())
        assert ready["event"] == "ready" and ready["lidar_port"] and ready["udp_port"] > 0
        c = WorldControl(ready["control_port"])
        try:
            assert c.status()["outcome"] == "running"
            assert c.call("pilot", action="arm")["result"] == "armed"
            with pytest.raises(RuntimeError, match="unknown command"):
                c.call("warp")
            c.call("stop")
        finally:
            c.close()
        assert p.wait(10) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)
        p.stdout.close()
        p.stderr.close()
