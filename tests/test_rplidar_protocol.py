"""Request bytes and checksums against the examples of Slamtec's protocol document (LR001);
descriptors and reply bodies; the sans-IO core's state machine."""

from __future__ import annotations

import pytest

from rplidar_driver import protocol as P
from rplidar_driver.core import Banner, LidarProtocol, ScanStarted, UnexpectedReply
from rplidar_driver.errors import ProtocolError

H = bytes.fromhex


@pytest.mark.parametrize(("req", "wire"), [
    (P.stop(), "A5 25"),
    (P.reset(), "A5 40"),
    (P.scan(), "A5 20"),
    (P.force_scan(), "A5 21"),
    (P.get_info(), "A5 50"),
    (P.get_health(), "A5 52"),
    (P.get_samplerate(), "A5 59"),
    (P.express_scan(0), "A5 82 05 00 00 00 00 00 22"),
    (P.express_scan(2), "A5 82 05 02 00 00 00 00 20"),
    (P.express_scan(3), "A5 82 05 03 00 00 00 00 21"),
    (P.express_scan(4), "A5 82 05 04 00 00 00 00 26"),
    (P.set_motor_pwm(660), "A5 F0 02 94 02 C1"),
    (P.set_motor_pwm(0), "A5 F0 02 00 00 57"),
    (P.get_acc_board_flag(), "A5 FF 04 00 00 00 00 5E"),
    (P.get_lidar_conf(P.CONF_SCAN_MODE_COUNT), "A5 84 04 70 00 00 00 55"),
    (P.get_lidar_conf(P.CONF_SCAN_MODE_US_PER_SAMPLE, 0), "A5 84 06 71 00 00 00 00 00 56"),
    (P.get_lidar_conf(P.CONF_SCAN_MODE_TYPICAL), "A5 84 04 7C 00 00 00 59"),
    (P.get_lidar_conf(P.CONF_SCAN_MODE_NAME, 2), "A5 84 06 7F 00 00 00 02 00 5A"),
    (P.get_lidar_conf(P.CONF_DESIRED_ROT_FREQ), "A5 84 04 01 00 00 00 24"),
])
def test_request_bytes_match_reference(req: P.Request, wire: str) -> None:
    assert req.encode() == H(wire)


def test_checksum_covers_sync_cmd_and_size() -> None:
    raw = P.express_scan(3, flags=0x0102, param=0x0304).encode()
    x = 0
    for b in raw[:-1]:
        x ^= b
    assert raw[-1] == x and raw[2] == 5


@pytest.mark.parametrize("bad", [
    lambda: P.set_motor_pwm(1024), lambda: P.set_motor_pwm(-1),
    lambda: P.express_scan(256), lambda: P.get_lidar_conf(P.CONF_SCAN_MODE_NAME),
    lambda: P.get_lidar_conf(-1),
])
def test_bad_request_arguments_raise_protocol_error(bad) -> None:
    with pytest.raises(ProtocolError):
        bad()


def test_parse_requests_roundtrip_and_garbage() -> None:
    reqs = [P.stop(), P.express_scan(2), P.get_lidar_conf(0x7F, 1), P.set_motor_pwm(5)]
    wire = b"\x00\x13" + b"".join(r.encode() for r in reqs) + b"\xa5\x84\x06\x7f"
    got, tail = P.parse_requests(wire)
    assert got == reqs and tail == b"\xa5\x84\x06\x7f"
    bad = bytearray(P.set_motor_pwm(660).encode())
    bad[-1] ^= 1
    assert P.parse_requests(bytes(bad))[0] == []


@pytest.mark.parametrize(("wire", "length", "mode", "dtype"), [
    ("A5 5A 05 00 00 40 81", 5, 1, 0x81), ("A5 5A 54 00 00 40 82", 84, 1, 0x82),
    ("A5 5A 84 00 00 40 84", 132, 1, 0x84), ("A5 5A 14 00 00 00 04", 20, 0, 0x04),
    ("A5 5A 03 00 00 00 06", 3, 0, 0x06), ("A5 5A 04 00 00 00 15", 4, 0, 0x15),
    ("A5 5A 04 00 00 00 FF", 4, 0, 0xFF),
])
def test_descriptor_examples(wire: str, length: int, mode: int, dtype: int) -> None:
    d = P.parse_descriptor(H(wire))
    assert d == P.Descriptor(length, mode, dtype)
    assert d.encode() == H(wire)


def test_device_info_real_a2m8_example() -> None:
    info = P.parse_device_info(H("28 19 01 05 F1 95 9A 87 C5 E3 92 D3 A5 E4 9E F0 61 40 3D 65"))
    assert info.model_name == "A2M8" and info.firmware == (1, 25) and info.hardware == 5
    assert info.serial_hex == "F1959A87C5E392D3A5E49EF061403D65"
    assert info.supports_conf and info.native_baud == 115200
    assert P.parse_device_info(H("2C 20 01 06") + bytes(16)).model_name == "A2M12"


def test_health_error_code_is_little_endian() -> None:
    h = P.parse_health(H("02 34 12"))
    assert h.status_name == "Error" and h.error_code == 0x1234


def _feed(proto: LidarProtocol, data: bytes) -> list:
    proto.receive_data(data, t=100.0)
    return proto.events()


def test_core_skips_junk_before_descriptor() -> None:
    proto = LidarProtocol()
    assert proto.send(P.get_info()) == H("A5 50")
    junk = H("3E 9B 64 00 00 A5 5A A5") + b"leftover scan bytes"
    body = H("2C 20 01 06") + bytes(16)
    evs = _feed(proto, junk + H("A5 5A 14 00 00 00 04") + body[:5])
    assert evs == []
    evs = _feed(proto, body[5:])
    assert len(evs) == 1 and evs[0].model_name == "A2M12"
    assert proto.stats.bytes_skipped == len(junk)


def test_core_rejects_descriptor_of_wrong_type_and_conf_mismatch() -> None:
    proto = LidarProtocol()
    proto.send(P.get_health())
    # an info descriptor is not the answer to GET_HEALTH: skipped, then the real one
    evs = _feed(proto, H("A5 5A 14 00 00 00 04") + H("A5 5A 03 00 00 00 06 00 00 00"))
    assert len(evs) == 1 and evs[0] == P.Health(0, 0)
    proto.send(P.get_lidar_conf(P.CONF_SCAN_MODE_COUNT))
    evs = _feed(proto, H("A5 5A 06 00 00 00 20 7C 00 00 00 03 00"))
    assert isinstance(evs[0], UnexpectedReply)


def test_core_banner_after_reset_then_scan_stream() -> None:
    proto = LidarProtocol()
    proto.send(P.reset())
    evs = _feed(proto, b"RP LIDAR System.\r\nFirmware Ver 1.32 - rtm, HW Ver 6\r\nModel: 2c\r\n")
    assert [e.text for e in evs if isinstance(e, Banner)] == [
        "RP LIDAR System.", "Firmware Ver 1.32 - rtm, HW Ver 6", "Model: 2c"]
    proto.send(P.scan())
    evs = _feed(proto, H("A5 5A 05 00 00 40 81") + H("3D 01 2D A1 0F"))
    assert isinstance(evs[0], ScanStarted) and proto.streaming
    proto.send(P.stop())
    assert not proto.streaming


def test_standard_node_worked_example() -> None:
    from rplidar_driver.decode import StandardDecoder

    b = StandardDecoder().feed(H("3D 01 2D A1 0F 3E 9B 64 00 00 02 8F 63 00 00"))
    assert len(b) == 3
    assert b.start.tolist() == [True, False, False]
    assert b.quality.tolist() == [15 << 2, 15 << 2, 0]
    assert b.angle_q14[0] == (5760 << 8) // 90  # 90.000°
    assert abs(b.angle_deg[0] - 90.0) < 0.01 and b.distance_mm[0] == 1000.25
    assert abs(b.angle_deg[1] - 201.203) < 0.01 and b.dist_q2[1] == 0
    assert abs(b.angle_deg[2] - 199.109) < 0.01 and b.dist_q2[2] == 0
    # a byte 0 with S == !S is never a node start: "00 8F 63 00 00" alone decodes nothing
    assert len(StandardDecoder().feed(H("00 8F 63 00 00"))) == 0
