"""The virtual PX4: mode rules and kinematics (fake clock), and its MAVLink/UDP wire (pymavlink).

These tests pin the PX4 behaviours flightd's safety logic depends on (offboard stream rule,
setpoint-loss failsafe, RC override → POSCTL, body-frame velocity rotation), so a change to the
virtual vehicle that would make the SITL lie shows up here first.
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from forestsim.sitl.px4 import (
    MODES,
    Px4Model,
    Px4Process,
    VirtualPX4,
    custom_mode,
    mode_from_custom,
    parse_script,
)

MAV = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
VEL_ONLY = 0b0000_0101_1100_0111  # ignore position, acceleration, yaw; use velocity + yaw rate


def sp_msg(frame: int, vx: float, vy: float, vz: float, yaw_rate: float = 0.0, mask=VEL_ONLY):
    return mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, frame, mask, 0, 0, 0, vx, vy, vz, 0, 0, 0, 0, yaw_rate
    )


def cmd(command: int, *params: float):
    p = [*params, *[0.0] * (7 - len(params))]
    return mavlink.MAVLink_command_long_message(1, 1, command, 0, *p)


def ack_result(replies) -> int:
    acks = [r for r in replies if r.get_type() == "COMMAND_ACK"]
    assert acks, f"no COMMAND_ACK in {replies}"
    return acks[0].result


def run(model: Px4Model, t0: float, t1: float, dt: float = 0.02, stream=None) -> float:
    """Step the model from t0 to t1; ``stream`` (a message) is fed at 20 Hz like MAVSDK does."""
    t = t0
    next_sp = t0
    while t < t1 - 1e-9:
        t += dt
        if stream is not None and t >= next_sp:
            model.handle(stream, t)
            next_sp += 0.05
        model.step(t)
    return t


def airborne_model(yaw_deg: float = 0.0, **kw) -> tuple[Px4Model, float]:
    m = Px4Model(now=0.0, yaw_deg=yaw_deg, **kw)
    assert ack_result(m.handle(cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1), 0.0)) == 0
    assert ack_result(m.handle(cmd(mavlink.MAV_CMD_NAV_TAKEOFF), 0.0)) == 0
    t = run(m, 0.0, 4.0)
    assert m.mode == "HOLD" and m.in_air and -m.d == pytest.approx(2.5, abs=0.15)
    return m, t


def offboard_model(yaw_deg: float = 0.0, **kw) -> tuple[Px4Model, float]:
    m, t = airborne_model(yaw_deg, **kw)
    hover = sp_msg(mavlink.MAV_FRAME_BODY_NED, 0, 0, 0)
    t = run(m, t, t + 1.2, stream=hover)
    assert ack_result(m.handle(cmd(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0), t)) == 0
    assert m.mode == "OFFBOARD"
    return m, t


def test_custom_mode_roundtrip_matches_px4_encoding():
    assert custom_mode("OFFBOARD") == 6 << 16
    assert custom_mode("HOLD") == (4 << 16) | (3 << 24)
    for name in MODES:
        assert mode_from_custom(custom_mode(name)) == name


def test_offboard_refused_without_a_long_enough_setpoint_stream():
    m, t = airborne_model()
    assert ack_result(m.handle(cmd(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0), t)) == (
        mavlink.MAV_RESULT_DENIED
    )
    # 0.5 s of stream is not enough (PX4 wants ~1 s) ...
    t = run(m, t, t + 0.5, stream=sp_msg(mavlink.MAV_FRAME_BODY_NED, 0, 0, 0))
    assert ack_result(m.handle(cmd(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0), t)) == (
        mavlink.MAV_RESULT_DENIED
    )
    assert m.mode == "HOLD"
    # ... 1.2 s is
    t = run(m, t, t + 0.7, stream=sp_msg(mavlink.MAV_FRAME_BODY_NED, 0, 0, 0))
    assert ack_result(m.handle(cmd(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0), t)) == 0


@pytest.mark.parametrize(
    ("yaw_deg", "body", "expect_ne"),
    [
        (0.0, (1.0, 0.0), (1.0, 0.0)),  # forward at yaw 0 = north
        (0.0, (0.0, 1.0), (0.0, 1.0)),  # FRD right at yaw 0 = east
        (90.0, (1.0, 0.0), (0.0, 1.0)),  # forward at yaw 90 (east) = east
        (90.0, (0.0, 1.0), (-1.0, 0.0)),  # right at yaw 90 = south
    ],
)
def test_body_frame_velocity_is_rotated_by_yaw(yaw_deg, body, expect_ne):
    m, t = offboard_model(yaw_deg)
    n0, e0 = m.n, m.e
    t = run(m, t, t + 3.0, stream=sp_msg(mavlink.MAV_FRAME_BODY_NED, body[0], body[1], 0))
    assert m.mode == "OFFBOARD"
    dn, de = m.n - n0, m.e - e0
    # 3 s at 1 m/s with a 0.3 s lag: ~2.7 m along the expected direction, ~0 across
    assert dn * expect_ne[0] + de * expect_ne[1] == pytest.approx(2.7, abs=0.15)
    assert abs(dn * expect_ne[1] - de * expect_ne[0]) < 0.05


def test_local_ned_frame_velocity_ignores_yaw_and_yaw_rate_turns_clockwise():
    m, t = offboard_model(yaw_deg=90.0)
    d0 = m.d
    stream = sp_msg(mavlink.MAV_FRAME_LOCAL_NED, 0.0, -1.0, -0.5, yaw_rate=math.radians(30))
    n0, e0 = m.n, m.e
    t = run(m, t, t + 2.0, stream=stream)
    assert m.e - e0 < -1.5 and abs(m.n - n0) < 0.05  # west, whatever the heading
    assert m.d - d0 < -0.7  # climbed (negative down)
    assert math.degrees(m.yaw) == pytest.approx(90 + 30 * 2.0 - 30 * 0.15, abs=3.0)


def test_first_order_velocity_lag():
    m, t = offboard_model()
    stream = sp_msg(mavlink.MAV_FRAME_BODY_NED, 2.0, 0, 0)
    t = run(m, t, t + 0.3, stream=stream)
    assert m.vn == pytest.approx(2.0 * (1 - math.exp(-1)), abs=0.1)  # one tau: 63 %
    t = run(m, t, t + 1.5, stream=stream)
    assert m.vn == pytest.approx(2.0, abs=0.02)


def test_setpoint_loss_longer_than_com_of_loss_t_triggers_failsafe():
    m, t = offboard_model()
    t = run(m, t, t + 0.9)  # no stream: still within COM_OF_LOSS_T = 1 s
    assert m.mode == "OFFBOARD"
    t = run(m, t, t + 0.3)
    assert m.mode == "POSCTL"
    assert m.mode_log[-1].reason.startswith("offboard setpoint loss")


def test_setpoint_loss_action_follows_com_obl_rc_act():
    m, t = offboard_model(params={"COM_OBL_RC_ACT": 4})
    run(m, t, t + 1.5)
    assert m.mode == "LAND"


def test_rc_stick_override_needs_com_rc_override_bit_1():
    m, _ = offboard_model(params={"COM_RC_OVERRIDE": 1})  # PX4 default: auto modes only
    assert m.pilot("sticks") == "sticks moved, mode stays OFFBOARD"
    m, _ = offboard_model()  # virtual PX4 default 3
    assert m.pilot("sticks") == "POSCTL"
    assert m.rc_override


def test_pilot_script_anchored_on_offboard_flips_mode_switch():
    m = Px4Model(now=0.0, script=parse_script("arm@0.1,takeoff@0.2,mode:POSCTL@offboard+1.0"))
    t = run(m, 0.0, 4.0)
    assert m.mode == "HOLD"
    t = run(m, t, t + 1.2, stream=sp_msg(mavlink.MAV_FRAME_BODY_NED, 0, 0, 0))
    assert ack_result(m.handle(cmd(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0), t)) == 0
    t_off = t
    stream = sp_msg(mavlink.MAV_FRAME_BODY_NED, 0, 0, 0)
    t = run(m, t, t + 0.9, stream=stream)
    assert m.mode == "OFFBOARD"
    run(m, t, t + 0.2, stream=stream)
    assert m.mode == "POSCTL"
    assert m.mode_log[-1].t == pytest.approx(t_off + 1.0, abs=0.03)


def test_a_refused_pilot_flip_to_offboard_is_tried_again_each_second():
    # the pilot flips before the daemon streams (a slow daemon start): refused, then again
    m = Px4Model(now=0.0, script=parse_script("arm@0.1,takeoff@0.2,offboard@airborne+0.5"))
    t = run(m, 0.0, 6.0)
    assert m.mode == "HOLD"
    refusals = [s for _, s in m.statustexts if s.startswith("pilot offboard: refused")]
    assert len(refusals) >= 3
    t = run(m, t, t + 2.5, stream=sp_msg(mavlink.MAV_FRAME_BODY_NED, 0, 0, 0))
    assert m.mode == "OFFBOARD"
    n = len(m.statustexts)
    m.pilot("mode", "POSCTL")  # a takeover: the pilot does not flip back
    run(m, t, t + 3.0, stream=sp_msg(mavlink.MAV_FRAME_BODY_NED, 0, 0, 0))
    assert m.mode == "POSCTL"
    assert not [s for _, s in m.statustexts[n:] if s.startswith("pilot offboard")]


def test_geofence_breach_holds():
    m, t = offboard_model(params={"GF_MAX_HOR_DIST": 3.0})
    run(m, t, t + 6.0, stream=sp_msg(mavlink.MAV_FRAME_BODY_NED, 2.0, 0, 0))
    assert m.mode == "HOLD"
    assert m.mode_log[-1].reason.startswith("geofence")


def test_land_then_auto_disarm_and_disarm_refused_in_air():
    m, t = airborne_model()
    assert ack_result(m.handle(cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0), t)) == (
        mavlink.MAV_RESULT_DENIED
    )
    assert ack_result(m.handle(cmd(mavlink.MAV_CMD_NAV_LAND), t)) == 0
    t = run(m, t, t + 4.5)
    assert not m.in_air and m.armed  # landed, waiting COM_DISARM_LAND
    run(m, t, t + 2.2)
    assert not m.armed


def test_rtl_returns_home_and_lands():
    m, t = offboard_model()
    t = run(m, t, t + 4.0, stream=sp_msg(mavlink.MAV_FRAME_BODY_NED, 2.0, 1.0, 0))
    assert math.hypot(m.n, m.e) > 5
    assert ack_result(m.handle(cmd(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH), t)) == 0
    run(m, t, t + 30.0)
    assert math.hypot(m.n, m.e) < 0.6 and not m.in_air and not m.armed


def test_non_finite_setpoint_is_ignored():
    m, t = offboard_model()
    before = m.setpoint_count
    m.handle(sp_msg(mavlink.MAV_FRAME_BODY_NED, math.nan, 0, 0), t)
    assert m.setpoint_count == before


@pytest.mark.parametrize(
    ("script", "needle"),
    [
        ("arm", "missing '@WHEN'"),
        ("jump@1", "unknown action 'jump'"),
        ("arm@soon", "'soon' is not seconds"),
        ("arm@landed+1", "unknown event 'landed'"),
        ("mode:WARP@1", "unknown flight mode 'WARP'"),
        ("arm@-1", ">= 0"),
    ],
)
def test_bad_pilot_script_names_the_item(script, needle):
    with pytest.raises(ValueError, match="pilot script item") as err:
        parse_script(script)
    assert needle in str(err.value)


# --- the UDP wire ---------------------------------------------------------------------------
@pytest.fixture
def gcs_socket():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.5)
    yield s
    s.close()


def recv_until(sock, pred, timeout=3.0):
    parser = mavlink.MAVLink(None)
    deadline = time.monotonic() + timeout
    seen: list = []
    while time.monotonic() < deadline:
        try:
            data, addr = sock.recvfrom(4096)
        except TimeoutError:
            continue
        for m in parser.parse_buffer(data) or []:
            seen.append(m)
            if pred(m):
                return m, addr, seen
    raise AssertionError(f"condition not met; got {sorted({m.get_type() for m in seen})}")


def test_udp_streams_commands_and_setpoint_log(gcs_socket):
    port = gcs_socket.getsockname()[1]
    with VirtualPX4(port) as px4:
        hb, addr, _ = recv_until(gcs_socket, lambda m: m.get_type() == "HEARTBEAT")
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
        assert mode_from_custom(hb.custom_mode) == "HOLD"
        need = {
            "SYS_STATUS",
            "HOME_POSITION",
            "LOCAL_POSITION_NED",
            "ATTITUDE",
            "EXTENDED_SYS_STATE",
            "GLOBAL_POSITION_INT",
            "RC_CHANNELS",
        }
        kinds: set[str] = set()
        _, _, seen = recv_until(
            gcs_socket, lambda m: kinds.add(m.get_type()) or need <= kinds, timeout=3.0
        )
        sys_status = next(m for m in seen if m.get_type() == "SYS_STATUS")
        for bit in (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO, mavlink.MAV_SYS_STATUS_PREARM_CHECK):
            assert sys_status.onboard_control_sensors_health & bit
        gcs_socket.sendto(cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).pack(MAV), addr)
        ack, _, _ = recv_until(gcs_socket, lambda m: m.get_type() == "COMMAND_ACK")
        assert ack.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and ack.result == 0
        hb, _, _ = recv_until(
            gcs_socket,
            lambda m: (
                m.get_type() == "HEARTBEAT" and m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            ),
            timeout=0.5,  # sent at once on the change, not at the next 1 Hz slot
        )
        t_send = time.monotonic()
        gcs_socket.sendto(sp_msg(mavlink.MAV_FRAME_BODY_NED, 1.5, 0, 0).pack(MAV), addr)
        deadline = time.monotonic() + 2.0
        while not px4.setpoints() and time.monotonic() < deadline:
            time.sleep(0.01)
        (sp,) = px4.setpoints()
        assert sp.vx == pytest.approx(1.5) and sp.frame == mavlink.MAV_FRAME_BODY_NED
        assert t_send <= sp.t <= time.monotonic()
        assert px4.armed and px4.mode == "HOLD"


def test_link_down_silences_both_directions(gcs_socket):
    port = gcs_socket.getsockname()[1]
    with VirtualPX4(port) as px4:
        _, addr, _ = recv_until(gcs_socket, lambda m: m.get_type() == "HEARTBEAT")
        px4.set_link(False)
        time.sleep(0.1)
        while True:  # drain what was already in flight
            try:
                gcs_socket.recvfrom(4096)
            except TimeoutError:
                break
        gcs_socket.sendto(sp_msg(mavlink.MAV_FRAME_BODY_NED, 1, 0, 0).pack(MAV), addr)
        with pytest.raises(TimeoutError):
            gcs_socket.recvfrom(4096)
        assert px4.setpoints() == []
        px4.set_link(True)
        recv_until(gcs_socket, lambda m: m.get_type() == "LOCAL_POSITION_NED")


def test_process_mode_control_port_and_clean_exit(gcs_socket):
    port = gcs_socket.getsockname()[1]
    proc = Px4Process(port, script="arm@0.1", params={"MIS_TAKEOFF_ALT": 4.0})
    try:
        recv_until(gcs_socket, lambda m: m.get_type() == "HEARTBEAT")
        deadline = time.monotonic() + 3
        while not proc.control.snapshot()["armed"] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert proc.control.snapshot()["armed"]
        assert proc.control.pilot("takeoff") == "takeoff"
        time.sleep(0.5)
        snap = proc.control.snapshot()
        assert snap["mode"] == "TAKEOFF" and snap["down"] < -0.2
        with pytest.raises(RuntimeError, match="unknown parameter"):
            proc.control.set_param("NOPE", 1)
    finally:
        rc = proc.stop()
    assert rc == 0


def test_process_rejects_bad_arguments_with_status_2():
    r = subprocess.run(
        [sys.executable, "-m", "forestsim.sitl.px4", "--port", "14999", "--script", "fly@1"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2
    assert "unknown action 'fly'" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "forestsim.sitl.px4", "--param", "COM_OF_LOSS_T"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2 and "NAME=NUMBER" in r.stderr


def test_run_script_restarts_the_pilot_clock(gcs_socket):
    with VirtualPX4(gcs_socket.getsockname()[1]) as px4:
        time.sleep(0.3)
        assert not px4.armed
        t_run = time.monotonic()
        px4.run_script("arm@0.2")
        deadline = time.monotonic() + 3
        while not px4.armed and time.monotonic() < deadline:
            time.sleep(0.02)
        assert px4.armed
        armed_at = next(m.t for m in px4.mode_log() if m.armed)
        assert armed_at >= t_run + 0.19  # 0.2 s after run_script, not after start
        with pytest.raises(ValueError, match="unknown action"):
            px4.run_script("fly@1")
