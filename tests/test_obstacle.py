"""flightd.obstacle: a revolution → OBSTACLE_DISTANCE, checked by hand and against perception."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightd.config import ConfigError, parse_config
from flightd.obstacle import (
    MAV_FRAME_BODY_FRD,
    N_SECTORS,
    UINT16_MAX,
    CollisionPreventionConfig,
    revolution_to_obstacle_distance,
    sector_angles_cw_deg,
)
from flightd.perception import PerceptionConfig, scan_to_ranges

CP = CollisionPreventionConfig()
PCFG = PerceptionConfig()
FREE = 1601  # max_distance (16 m) + 1


def od(angles_cw, dists, pcfg=PCFG, cp=CP):
    return revolution_to_obstacle_distance(np.asarray(angles_cw, float),
                                           np.asarray(dists, float), pcfg, cp, time_usec=7)


def px4_element_for_bin(i: int, increment: float, angle_offset: float = 0.0) -> int:
    """PX4 CollisionPrevention::_addObstacleSensorData, MAV_FRAME_BODY_FRD branch: its map
    bin i (5 degrees, clockwise from the nose) reads this element of the message."""
    return math.ceil(((i * 5.0 - angle_offset) % 360.0) / increment)


def test_header_fields():
    m = od([0.0], [3.0])
    assert (m.frame, m.increment, m.increment_f, m.angle_offset) == (MAV_FRAME_BODY_FRD, 5, 5.0, 0)
    assert (m.min_distance, m.max_distance, m.time_usec) == (15, 1600, 7)
    assert len(m.distances) == N_SECTORS
    f = m.as_fields()
    assert f["distances"][0] == 300 and f["frame"] == 12 and f["sensor_type"] == 0


def test_no_returns_is_free_everywhere():
    m = od([0.0, 90.0, 180.0], [0.0, 0.0, 0.0])
    assert m.distances == (FREE,) * N_SECTORS


def test_sector_order_is_clockwise_from_the_nose():
    # upright sensor, 0° mark forward: RPLIDAR clockwise = FRD clockwise
    m = od([0.0, 90.0, 180.0, 270.0], [3.0, 4.0, 5.0, 6.0])
    d = m.distances
    assert (d[0], d[18], d[36], d[54]) == (300, 400, 500, 600)
    assert sum(v != FREE for v in d) == 4
    # PX4 reads its bin 18 (90° clockwise = right in FRD) from element 18
    assert px4_element_for_bin(18, m.increment_f) == 18


def test_sector_edges_and_wrap():
    d = od([2.4, 2.6, 357.6, 357.4], [1.0, 2.0, 3.0, 4.0]).distances
    assert d[0] == 100  # 2.4° and 357.6° both lie in element 0 (−2.5°…+2.5°): min wins
    assert d[1] == 200 and d[71] == 400


def test_range_limits():
    d = od([0.0, 90.0, 180.0, 270.0], [0.05, 16.0, 20.0, 15.994]).distances
    assert d[0] == 15  # below the sensor's minimum: clipped to min_distance, still an obstacle
    assert d[18] == 1600
    assert d[36] == FREE  # beyond the sensor's range: nothing within range
    assert d[54] == 1599


def test_mounting_yaw_through_perception():
    # 0° mark pointing left (body CCW 90°): a return at sensor 0° is on the left = FRD 270°
    pcfg = PerceptionConfig(mount_yaw_deg=90.0)
    d = od([0.0, 90.0], [2.0, 3.0], pcfg).distances
    assert d[54] == 200  # left
    assert d[0] == 300  # sensor 90° clockwise from its mark, which points left: the nose


def test_upside_down_mirrors():
    pcfg = PerceptionConfig(upside_down=True)
    d = od([90.0], [2.0], pcfg).distances
    assert d[54] == 200 and d[18] == FREE  # seen from above the sensor turns CCW: left


def test_blanked_sector_is_unknown_never_free():
    # body CCW 170…190 (the rear, symmetric): FRD 170…190 → elements 34…38 touch it
    pcfg = PerceptionConfig(blanked_sectors_deg=((170.0, 190.0),))
    d = od([180.0, 0.0], [0.5, 3.0], pcfg).distances  # the arm at the rear is ignored
    assert [d[i] for i in range(33, 40)] == [FREE] + [UINT16_MAX] * 5 + [FREE]
    assert d[0] == 300
    # a return in the unblanked part of a partly blanked element still counts
    d = od([168.0], [2.5], pcfg).distances
    assert d[34] == 250 and d[35] == UINT16_MAX


def test_wider_sectors_leave_the_rest_unknown():
    cp = CollisionPreventionConfig(sector_deg=10.0)
    m = od([90.0, 94.0, 96.0], [3.0, 2.0, 4.0], cp=cp)
    assert m.increment == 10 and m.increment_f == 10.0
    assert m.distances[9] == 200 and m.distances[10] == 400
    assert m.distances[36:] == (UINT16_MAX,) * 36
    assert list(sector_angles_cw_deg(cp)[:3]) == [0.0, 10.0, 20.0]


@pytest.mark.parametrize("mount,upside", [(0.0, False), (37.0, False), (200.0, True)])
def test_agrees_with_the_policys_perception(mount, upside):
    """Where every 5° bin has a return, element i = perception's beam (72 − i) % 72 (CCW)."""
    rng = np.random.default_rng(3)
    angles = np.sort(rng.uniform(0, 360, 4000))
    dists = rng.uniform(0.1, 17.0, angles.size)
    pcfg = PerceptionConfig(n_beams=72, mount_yaw_deg=mount, upside_down=upside)
    ranges = scan_to_ranges(angles, dists, pcfg)  # metres, clipped to the sensor's limits
    body = PerceptionConfig(mount_yaw_deg=mount, upside_down=upside)
    d = np.array(od(angles, dists, body).distances[:72])
    expect = np.round(ranges[(72 - np.arange(72)) % 72] * 100).astype(int)
    assert np.array_equal(d, expect), (d, expect)


def test_config_section_and_errors():
    cfg = parse_config("collision_prevention:\n  enabled: false\n  sector_deg: 10\n")
    assert cfg.collision_prevention == CollisionPreventionConfig(enabled=False, sector_deg=10.0)
    assert parse_config("").collision_prevention == CP
    for bad in ("7", "4", "0", "120"):
        with pytest.raises(ConfigError, match=r"collision_prevention\.sector_deg"):
            parse_config(f"collision_prevention:\n  sector_deg: {bad}\n")


def test_a_revolution_rate_px4_would_drop_is_refused():
    with pytest.raises(ConfigError, match=r"lidar\.scan_rate_hz: 2\.0 Hz is too slow"):
        parse_config("lidar:\n  scan_rate_hz: 2.0\n")
    cfg = parse_config("lidar:\n  scan_rate_hz: 2.0\ncollision_prevention:\n  enabled: false\n")
    assert cfg.lidar.scan_rate_hz == 2.0
