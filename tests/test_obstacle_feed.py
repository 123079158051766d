"""The OBSTACLE_DISTANCE feed on the wire: the real flightd process, the emulated RPLIDAR on a
pty, the virtual PX4 decoding what arrives with pymavlink."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from testlib import wait_for

from flightd.obstacle import MAV_FRAME_BODY_FRD, UINT16_MAX
from forestsim.sitl.demo import DaemonProcess
from forestsim.sitl.world import SitlOptions, SitlWorld

# one trunk 3.0 m ahead (bark), one 2.0 m to the left, as seen from the start point
TREES = (np.array([[3.2, 0.0], [0.0, 2.2]]), np.array([0.2, 0.2]))
FREE = 1601


def _start(tmp_path: Path, *args: str, **sections: dict) -> tuple[SitlWorld, DaemonProcess]:
    world = SitlWorld(SitlOptions(), trees=TREES).start()
    cfg = world.write_flightd_config(tmp_path / "flightd.yaml", **sections)
    daemon = DaemonProcess(cfg, tmp_path, extra_args=args).start()
    return world, daemon


def _stop(world: SitlWorld, daemon: DaemonProcess) -> None:
    daemon.stop()
    world.stop()


def _check_message(m) -> None:
    assert m.frame == MAV_FRAME_BODY_FRD and m.increment_f == 5.0 and m.increment == 5
    assert (m.min_distance, m.max_distance, m.angle_offset) == (15, 1600, 0.0)
    d = list(m.distances)
    assert abs(d[0] - 300) <= 3, d[:3]  # the trunk ahead
    assert abs(d[54] - 200) <= 3, d[52:57]  # the trunk on the left (270° clockwise)
    assert d[18] == FREE and d[36] == FREE  # nothing right, nothing behind
    assert UINT16_MAX not in d  # nothing blanked


def test_bridge_feeds_px4_and_never_commands(tmp_path):
    world, daemon = _start(tmp_path, "--bridge")
    try:
        px4 = world.vehicle
        assert wait_for(lambda: len(px4.obstacle_distances()) >= 20, 30), daemon.stderr()[-2000:]
        t0 = time.monotonic()
        time.sleep(2.0)
        msgs = px4.obstacle_distances(since=t0)
        rate = len(msgs) / 2.0
        assert 7.0 <= rate <= 13.0, rate  # one per revolution: 600 rpm
        for _, m in msgs[-5:]:
            _check_message(m)
        # the LiDAR unplugged: the messages stop, so PX4's own timeout decides
        world.lidar_unplug()
        t_unplug = time.monotonic()
        time.sleep(1.5)
        late = [t for t, _ in px4.obstacle_distances(since=t_unplug + 0.3)]
        assert late == [], [t - t_unplug for t in late]
        # never a setpoint, never a mode request: only PX4's boot mode in its log
        assert px4.setpoints() == []
        assert [c.reason for c in px4.mode_log()] == ["boot"]
        assert "SET_POSITION_TARGET_LOCAL_NED" not in px4.received_counts()
    finally:
        _stop(world, daemon)
    summary = daemon.summary()
    assert summary is not None and summary["commands"] == 0 and summary["requests"] == 0
    assert summary["obstacle_messages"] >= 20


def test_daemon_feeds_px4_while_not_engaged(tmp_path):
    """The policy daemon (pilot engagement, streaming hover setpoints in standby) sends the
    same feed; with the section disabled it sends none."""
    world, daemon = _start(tmp_path)
    try:
        px4 = world.vehicle
        assert wait_for(lambda: len(px4.obstacle_distances()) >= 10, 40), daemon.stderr()[-2000:]
        _check_message(px4.obstacle_distances()[-1][1])
    finally:
        _stop(world, daemon)
    world, daemon = _start(tmp_path, collision_prevention={"enabled": False})
    try:
        px4 = world.vehicle
        assert wait_for(lambda: px4.received_counts().get("HEARTBEAT", 0) >= 3, 40)
        time.sleep(1.0)
        assert px4.obstacle_distances() == []
    finally:
        _stop(world, daemon)


@pytest.mark.parametrize("args,words", [
    (["--bridge", "--dry-run"], "--bridge flies no policy"),
    (["--bridge", "--set", "collision_prevention.enabled=false"],
     "collision_prevention.enabled is false"),
    (["--bridge", "--set", "collision_prevention.sector_deg=7"],
     "collision_prevention.sector_deg: must divide 360"),
])
def test_bridge_bad_input_is_one_line(args, words):
    r = subprocess.run([sys.executable, "-m", "flightd.cli", *args], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], lines
