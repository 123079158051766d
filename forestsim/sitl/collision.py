"""PX4's own collision prevention fed by flightd: a pilot in Position mode holds the stick
towards a row of trunks, and the world measures how close the drone gets (on PX4's ground
truth).

The obstacle is a row of trunks across the approach (gaps narrower than the drone) rather
than one trunk: PX4 flies its *estimated* position, which drifts by a metre over a 9 m
approach on SIH's GPS noise, enough to miss a single 0.6 m trunk with or without the feed.

One :func:`approach` is one flight: the real PX4 (SIH) boots with ``CP_DIST`` set, the
ground-station pilot arms, takes off and switches to POSCTL, then holds the stick towards the
row; ``flightd --bridge`` (or none: ``feed=False``) feeds PX4 with the virtual RPLIDAR's
``OBSTACLE_DISTANCE``. The verdict: ``stopped`` (moved less than 0.3 m in ``settle_s``),
``collision`` (the drone's disc touched the bark) or ``moving`` (still going after
``max_s``: sliding along the row); the smallest range from the
vehicle's centre to the bark (what the LiDAR measures, comparable to ``CP_DIST``) and the
approach speed (the largest horizontal speed before the stop).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from forestsim.sitl.demo import DaemonProcess
from forestsim.sitl.world import SitlOptions, SitlWorld

#: The pilot's part before the approach: arm, take off to 2.5 m (PX4 then holds).
TAKEOFF_SCRIPT = "arm@0.5,takeoff:2.5@armed+0.5"


@dataclass
class Approach:
    """One approach: the row of trunks runs east–west ``distance_m`` north of the start (its
    trunks' centres), the stick is held along ``bearing_deg`` (clockwise from the nose, which
    faces north): 0 = straight at the row, 45 = at 45° to it."""

    distance_m: float = 9.0
    bearing_deg: float = 0.0
    trunk_radius_m: float = 0.25
    trunk_spacing_m: float = 0.7  # centre to centre: 0.2 m gaps, narrower than the drone
    row_half_length_m: float = 15.0
    stick: float = 1.0  # deflection, 0…1
    cp_dist_m: float = 1.5  # PX4's CP_DIST; negative = collision prevention off
    vel_manual_m_s: float = 3.0  # PX4's MPC_VEL_MANUAL: the full-stick speed
    params: dict[str, float] = field(default_factory=dict)  # further PX4 parameters
    feed: bool = True  # flightd --bridge sends OBSTACLE_DISTANCE
    unplug_at_range_m: float | None = None  # unplug the LiDAR at this range to the bark
    max_s: float = 10.0  # after the stick is deflected
    settle_s: float = 1.5


def _wait(pred, timeout_s: float, what: str, poll_s: float = 0.05) -> None:
    t_end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > t_end:
            raise TimeoutError(f"{what} did not happen within {timeout_s:g} s")
        time.sleep(poll_s)


def approach(a: Approach, workdir: str | Path, px4_dir: str | None = None) -> dict[str, Any]:
    """Fly one approach on the real PX4; returns the verdict (see the module docstring)."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    # forest frame: x north, y west (left)
    ys = np.arange(-a.row_half_length_m, a.row_half_length_m + 1e-9, a.trunk_spacing_m)
    trees = (np.stack([np.full_like(ys, a.distance_m), ys], axis=1),
             np.full(ys.size, a.trunk_radius_m))
    params = {"CP_DIST": a.cp_dist_m, "MPC_VEL_MANUAL": a.vel_manual_m_s, **a.params}
    opts = SitlOptions(px4="real", px4_dir=px4_dir, params=params, goal_m=1000.0,
                       engage_timeout_s=1e6, world=_wide_world())
    world = SitlWorld(opts, trees=trees)
    daemon: DaemonProcess | None = None
    try:
        world.start()
        px4 = world.vehicle
        if a.feed:
            cfg = world.write_flightd_config(workdir / "flightd.yaml")
            daemon = DaemonProcess(cfg, workdir, extra_args=("--bridge",)).start()
            _wait(lambda: len(px4.obstacle_distances()) >= 5, 40,
                  "flightd's first OBSTACLE_DISTANCE")
        for attempt in range(3):  # a take-off command lost on UDP is sent once: send it again
            px4.run_script(TAKEOFF_SCRIPT)
            try:
                _wait(lambda: px4.mode == "HOLD" and -px4.pose()[2] > 2.0, 40,
                      "take-off and hold")
                break
            except TimeoutError:
                if attempt == 2:
                    raise
        px4.pilot("mode", "POSCTL")
        _wait(lambda: px4.mode == "POSCTL", 10, "POSCTL")
        time.sleep(1.0)
        return fly_stick(a, world)
    finally:
        if daemon is not None:
            daemon.stop()
        world.stop()


def _wide_world():
    from forestsim.sim.config import WorldConfig

    # no corridor bound in the way of a sideways slide
    return WorldConfig().with_(task={"corridor_half_width_m": 50.0, "x_min_m": -50.0})


def fly_stick(a: Approach, world: SitlWorld) -> dict[str, Any]:
    """Hold the stick along ``a.bearing_deg`` (from the nose) in the world's PX4, which must be
    in POSCTL; measure against every trunk of the world (see the module docstring)."""
    px4 = world.vehicle
    c, r = world.trees_xy, world.trees_r
    b = math.radians(a.bearing_deg)
    t0 = time.monotonic()
    px4.hold_stick(a.stick * math.cos(b), a.stick * math.sin(b))
    v_max, min_range = 0.0, math.inf
    track: list[tuple[float, float, float]] = []  # (t, north, east)
    t_unplug: float | None = None
    outcome = "moving"
    mode_after_unplug: list[tuple[float, str]] = []
    while time.monotonic() - t0 < a.max_s:
        n, e, _d, _yaw = px4.pose()
        vn, ve, _vd = px4.velocity()
        rng = float(np.min(np.hypot(n - c[:, 0], -e - c[:, 1]) - r))
        min_range = min(min_range, rng)
        speed = math.hypot(vn, ve)
        now = time.monotonic()
        if a.unplug_at_range_m is not None and t_unplug is None and rng <= a.unplug_at_range_m:
            world.lidar_unplug()
            t_unplug = now
        if t_unplug is not None and (not mode_after_unplug or mode_after_unplug[-1][1] != px4.mode):
            mode_after_unplug.append((round(now - t_unplug, 2), px4.mode))
        if world.outcome == "collision":
            outcome = "collision"
            break
        v_max = max(v_max, speed)
        track.append((now, n, e))
        while track[0][0] < now - a.settle_s:
            track.pop(0)
        if outcome == "moving" and v_max > 0.5 and now - t0 > a.settle_s and math.hypot(
                n - track[0][1], e - track[0][2]) < 0.3:
            outcome = "stopped"
        # after an unplug, watch on until PX4 has switched to Hold by itself
        if outcome == "stopped" and (t_unplug is None or px4.mode == "HOLD"):
            break
        time.sleep(0.02)
    px4.hold_stick(0.0, 0.0)
    n, e, _d, _yaw = px4.pose()
    out: dict[str, Any] = {
        "outcome": outcome, "min_range_m": round(min_range, 3),
        "approach_speed_m_s": round(v_max, 2), "cp_dist_m": a.cp_dist_m,
        "bearing_deg": a.bearing_deg, "feed": a.feed,
        "lateral_m": round(_lateral(n, -e, b), 2), "north_m": round(n, 2),
        "east_m": round(e, 2),
        "time_s": round(time.monotonic() - t0, 2),
        "obstacle_messages": len(px4.obstacle_distances()),
    }
    gcs = [m for t, m in getattr(px4, "gcs_obstacle_distances", list)() if t > t0]
    if gcs:  # what QGroundControl draws: PX4's fused map, on the ground-station link
        out["gcs_obstacle_rate_hz"] = round(len(gcs) / (time.monotonic() - t0), 2)
        out["gcs_min_cm"] = int(min(min(m.distances) for m in gcs))
    if t_unplug is not None:
        out["modes_after_unplug"] = mode_after_unplug
        out["last_message_after_unplug_s"] = round(max(
            (t for t, _ in px4.obstacle_distances()), default=t_unplug) - t_unplug, 3)
    return out


def nearest_trunk_bearing_deg(world: SitlWorld, within_deg: float = 60.0) -> float | None:
    """Bearing (clockwise from the nose) of the nearest trunk within ±``within_deg`` of it."""
    n, e, _d, yaw = world.vehicle.pose()
    dx, dy = world.trees_xy[:, 0] - n, world.trees_xy[:, 1] + e  # north, west
    bearing = (np.degrees(np.arctan2(-dy, dx)) - yaw + 180.0) % 360.0 - 180.0
    ahead = np.abs(bearing) <= within_deg
    if not ahead.any():
        return None
    k = np.flatnonzero(ahead)[np.argmin(np.hypot(dx, dy)[ahead])]
    return float(bearing[k])


def _lateral(x: float, y: float, bearing_rad: float) -> float:
    """Signed distance (m, right positive) of the vehicle from the line of the stick."""
    return float(-(y * math.cos(bearing_rad) + x * math.sin(bearing_rad)))
