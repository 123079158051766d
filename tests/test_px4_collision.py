"""PX4's own collision prevention fed by flightd's OBSTACLE_DISTANCE, on the real PX4 (SITL,
SIH): a pilot in Position mode holds full stick towards a row of trunks. Judged on PX4's
ground truth by the world. Skips without ``$PX4_SITL_DIR``; one PX4 at a time."""

from __future__ import annotations

import time

import testlib

from forestsim.sitl.collision import (
    Approach,
    approach,
    fly_stick,
    nearest_trunk_bearing_deg,
)
from forestsim.sitl.pilot import PilotPlan
from forestsim.sitl.world import SitlOptions

pytestmark = testlib.needs_px4()
DISC_M = 0.2  # the drone's radius: a range to the bark at or below it is a collision


def test_straight_at_the_row_stops_short_with_the_feed(tmp_path):
    r = approach(Approach(), tmp_path)
    print(r)
    assert r["outcome"] != "collision", r  # "stopped", or held off with PX4's jitter
    assert r["approach_speed_m_s"] > 1.5, r  # full stick: PX4 flew towards it at speed
    assert r["min_range_m"] > 0.8, r  # CP_DIST 1.5: stopped well short of the bark
    assert r["north_m"] < 9.0 - 0.25 - 0.8, r  # and stayed there
    assert r["obstacle_messages"] > 100
    # what QGroundControl draws: PX4 streams its fused map to the ground station itself
    assert r["gcs_obstacle_rate_hz"] >= 1.0, r
    assert abs(r["gcs_min_cm"] / 100.0 - r["min_range_m"]) < 0.3, r


def test_straight_at_the_row_hits_without_it(tmp_path):
    r = approach(Approach(cp_dist_m=-1.0, feed=False), tmp_path)
    print(r)
    assert r["outcome"] == "collision" and r["min_range_m"] <= DISC_M, r


def test_at_45_degrees_turns_along_the_row(tmp_path):
    r = approach(Approach(bearing_deg=45.0), tmp_path)
    print(r)
    assert r["outcome"] != "collision" and r["min_range_m"] > 0.5, r
    assert r["east_m"] > 9.0, r  # past where the stick's line meets the row: it slid


def test_lidar_unplugged_mid_approach(tmp_path):
    """The messages stop; PX4's collision prevention then has no data at all: it zeroes the
    stick's acceleration (the drone coasts to a stop) and, some seconds later, switches to
    HOLD itself. It does not reach the row."""
    r = approach(Approach(unplug_at_range_m=5.0, max_s=16.0), tmp_path)
    print(r)
    assert r["last_message_after_unplug_s"] < 0.5, r
    assert r["outcome"] != "collision" and r["min_range_m"] > DISC_M, r
    hold = [t for t, mode in r["modes_after_unplug"] if mode == "HOLD"]
    assert hold and hold[0] < 12.0, r


def test_takeover_during_a_policy_flight(make_flight):
    """Stick override mid-flight → POSCTL; full stick towards the nearest trunk ahead: PX4,
    fed by the same daemon, keeps the drone off it."""
    opts = SitlOptions(seed=0, episode=1, goal_m=100.0, max_time_s=120.0, px4="real",
                       engage_timeout_s=90.0,
                       params={"CP_DIST": 1.5, "MPC_VEL_MANUAL": 3.0})
    flight = make_flight(opts, PilotPlan(sticks_after_s=4.0, sticks_for_s=1.0))
    flight.wait_engaged(90)
    flight.wait_for(lambda s: s["mode"] == "POSCTL", 15, "the stick override")
    time.sleep(1.5)
    bearing = nearest_trunk_bearing_deg(flight.world)
    assert bearing is not None
    r = fly_stick(Approach(bearing_deg=bearing, max_s=8.0), flight.world)
    print(r)
    assert flight.world.outcome != "collision" and r["min_range_m"] > DISC_M, r
