"""The two convention edges: RPLIDAR clockwise angles and MAVSDK FRD velocities."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flightd.frames import (
    body_ccw_to_lidar_cw_deg,
    flu_to_frd,
    frd_to_flu,
    lidar_cw_to_body_ccw_deg,
    wrap_deg,
)


@pytest.mark.parametrize(
    ("cw", "ccw"),
    [(0.0, 0.0), (90.0, 270.0), (180.0, 180.0), (270.0, 90.0), (359.0, 1.0), (1.0, 359.0)],
)
def test_upright_sensor_clockwise_becomes_counter_clockwise(cw, ccw):
    # a return at 90° clockwise (the drone's right) is at 270° CCW (= -90°, right in FLU)
    assert lidar_cw_to_body_ccw_deg(cw) == pytest.approx(ccw)


def test_mount_yaw_rotates_the_sensor_zero():
    # sensor 0° mark pointing left (body +90° CCW): its 0° return is at body 90°
    assert lidar_cw_to_body_ccw_deg(0.0, mount_yaw_deg=90.0) == pytest.approx(90.0)
    # and its 90° clockwise return points forward
    assert lidar_cw_to_body_ccw_deg(90.0, mount_yaw_deg=90.0) == pytest.approx(0.0)


def test_upside_down_sensor_turns_the_other_way():
    assert lidar_cw_to_body_ccw_deg(90.0, upside_down=True) == pytest.approx(90.0)
    assert lidar_cw_to_body_ccw_deg(90.0, mount_yaw_deg=180.0, upside_down=True) == pytest.approx(
        270.0
    )


@given(
    st.floats(0, 360, exclude_max=True),
    st.floats(-720, 720),
    st.booleans(),
)
def test_angle_conversion_round_trips(cw, mount, flip):
    ccw = lidar_cw_to_body_ccw_deg(cw, mount, flip)
    assert 0.0 <= ccw < 360.0
    back = body_ccw_to_lidar_cw_deg(ccw, mount, flip)
    assert np.isclose(np.mod(back - cw + 180.0, 360.0) - 180.0, 0.0, atol=1e-9)


def test_flu_to_frd_left_is_negative_right_up_is_negative_down():
    assert flu_to_frd(1.0, 0.5, 0.2, 10.0) == (1.0, -0.5, -0.2, -10.0)
    assert frd_to_flu(*flu_to_frd(0.3, -0.7, 0.1, -5.0)) == pytest.approx((0.3, -0.7, 0.1, -5.0))


@pytest.mark.parametrize("size", [1, 5000])  # np.mod itself, and the fast floor-based path
def test_wrap_deg_edge_cases_land_in_0_360(size):
    edge = np.array([-1e-60, 360.0, -360.0, 720.0, -0.0, np.nextafter(360.0, 0.0), -1e-320])
    got = wrap_deg(np.tile(edge, size))[: edge.size]
    assert got.tolist() == [0.0, 0.0, 0.0, 0.0, 0.0, np.nextafter(360.0, 0.0), 0.0]
    assert not np.signbit(got).any()


def test_wrap_deg_keeps_scalars_scalar_and_float32_float32():
    assert wrap_deg(-1e-60) == 0.0 and np.ndim(wrap_deg(370.0)) == 0
    assert wrap_deg(np.float32([-90.0, 450.0])).dtype == np.float32
    assert wrap_deg(np.arange(-720, 720, dtype=np.int64)).dtype == np.float64


@given(st.floats(-5, 5), st.floats(-5, 5), st.floats(-360, 360))
def test_body_flu_and_ned_velocity_round_trip(forward, left, yaw):
    from flightd.frames import body_flu_to_ned_velocity, ned_velocity_to_body_flu

    vn, ve = body_flu_to_ned_velocity(forward, left, yaw)
    assert ned_velocity_to_body_flu(vn, ve, yaw) == pytest.approx((forward, left), abs=1e-9)


def test_heading_east_forward_is_east_and_left_is_north():
    from flightd.frames import body_flu_to_ned_velocity

    assert body_flu_to_ned_velocity(1.0, 0.0, 90.0) == pytest.approx((0.0, 1.0), abs=1e-12)
    assert body_flu_to_ned_velocity(0.0, 1.0, 90.0) == pytest.approx((1.0, 0.0), abs=1e-12)
