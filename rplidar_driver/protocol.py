"""RPLIDAR wire protocol: requests, response descriptors and single-response bodies.

Pure functions and small dataclasses, no I/O. Facts follow Slamtec's SDK
(``sl_lidar_cmd.h``, ``sl_lidarprotocol_codec.cpp``) and protocol document LR001:

* A request is ``A5 cmd`` or, when ``cmd & 0x80``, ``A5 cmd size payload checksum``
  where the checksum is the XOR of **every** preceding byte (``A5``, cmd and size too).
* A response starts with the 7-byte descriptor ``A5 5A len(u32, low 30 bits) | mode << 30,
  type``; multi-byte fields are little-endian.
* GET_HEALTH's error code is a little-endian u16 (every other Python driver reads it
  big-endian, which is why their error codes look nonsensical).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

from .errors import ProtocolError

SYNC_BYTE = 0xA5
SYNC_BYTE2 = 0x5A
DESCRIPTOR_LEN = 7

# --- commands ---------------------------------------------------------------------------
CMD_STOP = 0x25
CMD_RESET = 0x40
CMD_SCAN = 0x20
CMD_FORCE_SCAN = 0x21
CMD_EXPRESS_SCAN = 0x82
CMD_GET_INFO = 0x50
CMD_GET_HEALTH = 0x52
CMD_GET_SAMPLERATE = 0x59
CMD_GET_LIDAR_CONF = 0x84
CMD_SET_MOTOR_PWM = 0xF0
CMD_GET_ACC_BOARD_FLAG = 0xFF

# --- answer (descriptor data) types -----------------------------------------------------
ANS_DEVINFO = 0x04
ANS_HEALTH = 0x06
ANS_SAMPLERATE = 0x15
ANS_GET_LIDAR_CONF = 0x20
ANS_SET_LIDAR_CONF = 0x21
ANS_MEASUREMENT = 0x81
ANS_CAPSULED = 0x82
ANS_HQ = 0x83
ANS_ULTRA_CAPSULED = 0x84
ANS_DENSE_CAPSULED = 0x85
ANS_ACC_BOARD_FLAG = 0xFF

MEASUREMENT_TYPES = (ANS_MEASUREMENT, ANS_CAPSULED, ANS_HQ, ANS_ULTRA_CAPSULED,
                     ANS_DENSE_CAPSULED)
#: Bytes of one data packet for each measurement answer type.
PACKET_LEN = {ANS_MEASUREMENT: 5, ANS_CAPSULED: 84, ANS_HQ: 781, ANS_ULTRA_CAPSULED: 132,
              ANS_DENSE_CAPSULED: 84}
#: Samples carried by one packet.
SAMPLES_PER_PACKET = {ANS_MEASUREMENT: 1, ANS_CAPSULED: 32, ANS_HQ: 96,
                      ANS_ULTRA_CAPSULED: 96, ANS_DENSE_CAPSULED: 40}

# --- GET_LIDAR_CONF types ---------------------------------------------------------------
CONF_DESIRED_ROT_FREQ = 0x01
CONF_MIN_ROT_FREQ = 0x04
CONF_MAX_ROT_FREQ = 0x05
CONF_MAX_DISTANCE = 0x60
CONF_SCAN_MODE_COUNT = 0x70
CONF_SCAN_MODE_US_PER_SAMPLE = 0x71
CONF_SCAN_MODE_MAX_DISTANCE = 0x74
CONF_SCAN_MODE_ANS_TYPE = 0x75
CONF_SCAN_MODE_TYPICAL = 0x7C
CONF_SCAN_MODE_NAME = 0x7F
CONF_MODEL_REVISION_ID = 0x80
CONF_MODEL_NAME_ALIAS = 0x81
#: Conf types that take a u16 scan-mode id after the type.
CONF_PER_MODE = (CONF_SCAN_MODE_US_PER_SAMPLE, CONF_SCAN_MODE_MAX_DISTANCE,
                 CONF_SCAN_MODE_ANS_TYPE, CONF_SCAN_MODE_NAME)

DEFAULT_MOTOR_PWM = 660
MAX_MOTOR_PWM = 1023
#: Legacy sample period (µs) when GET_SAMPLERATE is unavailable (SDK fallback).
LEGACY_US_PER_SAMPLE = 476.0

COMMAND_NAMES = {CMD_STOP: "STOP", CMD_RESET: "RESET", CMD_SCAN: "SCAN",
                 CMD_FORCE_SCAN: "FORCE_SCAN", CMD_EXPRESS_SCAN: "EXPRESS_SCAN",
                 CMD_GET_INFO: "GET_INFO", CMD_GET_HEALTH: "GET_HEALTH",
                 CMD_GET_SAMPLERATE: "GET_SAMPLERATE", CMD_GET_LIDAR_CONF: "GET_LIDAR_CONF",
                 CMD_SET_MOTOR_PWM: "SET_MOTOR_PWM",
                 CMD_GET_ACC_BOARD_FLAG: "GET_ACC_BOARD_FLAG"}

#: Reply type each request expects (None: the device sends no descriptor).
EXPECTED_ANSWER = {CMD_STOP: None, CMD_RESET: None, CMD_SET_MOTOR_PWM: None,
                   CMD_SCAN: (ANS_MEASUREMENT,), CMD_FORCE_SCAN: (ANS_MEASUREMENT,),
                   CMD_EXPRESS_SCAN: (ANS_CAPSULED, ANS_HQ, ANS_ULTRA_CAPSULED,
                                      ANS_DENSE_CAPSULED),
                   CMD_GET_INFO: (ANS_DEVINFO,), CMD_GET_HEALTH: (ANS_HEALTH,),
                   CMD_GET_SAMPLERATE: (ANS_SAMPLERATE,),
                   CMD_GET_LIDAR_CONF: (ANS_GET_LIDAR_CONF,),
                   CMD_GET_ACC_BOARD_FLAG: (ANS_ACC_BOARD_FLAG,)}


def checksum(data: bytes) -> int:
    """XOR of all bytes — the request checksum covers A5, cmd, size and payload."""
    c = 0
    for b in data:
        c ^= b
    return c


@dataclass(frozen=True)
class Request:
    """One host → device request. ``encode()`` gives its exact wire bytes."""

    cmd: int
    payload: bytes = b""

    def encode(self) -> bytes:
        if not self.cmd & 0x80:
            return bytes((SYNC_BYTE, self.cmd))
        head = bytes((SYNC_BYTE, self.cmd, len(self.payload))) + self.payload
        return head + bytes((checksum(head),))

    @property
    def name(self) -> str:
        return COMMAND_NAMES.get(self.cmd, f"CMD_0x{self.cmd:02X}")

    @property
    def conf_type(self) -> int | None:
        """For GET_LIDAR_CONF, the queried conf type (else None)."""
        if self.cmd == CMD_GET_LIDAR_CONF and len(self.payload) >= 4:
            return int(struct.unpack_from("<I", self.payload)[0])
        return None


def _u8(name: str, v: int) -> int:
    if not isinstance(v, int) or not 0 <= v <= 0xFF:
        raise ProtocolError(f"{name} must be an integer 0..255, got {v!r}")
    return v


def _u16(name: str, v: int) -> int:
    if not isinstance(v, int) or not 0 <= v <= 0xFFFF:
        raise ProtocolError(f"{name} must be an integer 0..65535, got {v!r}")
    return v


def stop() -> Request:
    return Request(CMD_STOP)


def reset() -> Request:
    return Request(CMD_RESET)


def scan() -> Request:
    return Request(CMD_SCAN)


def force_scan() -> Request:
    return Request(CMD_FORCE_SCAN)


def express_scan(working_mode: int = 0, flags: int = 0, param: int = 0) -> Request:
    """EXPRESS_SCAN: ``working_mode`` is the scan-mode id from GET_LIDAR_CONF (0 = legacy
    express). The 5-byte payload is mandatory (adafruit's driver omits it)."""
    return Request(CMD_EXPRESS_SCAN, struct.pack("<BHH", _u8("working_mode", working_mode),
                                                 _u16("flags", flags), _u16("param", param)))


def get_info() -> Request:
    return Request(CMD_GET_INFO)


def get_health() -> Request:
    return Request(CMD_GET_HEALTH)


def get_samplerate() -> Request:
    return Request(CMD_GET_SAMPLERATE)


def get_acc_board_flag() -> Request:
    return Request(CMD_GET_ACC_BOARD_FLAG, bytes(4))


def get_lidar_conf(conf_type: int, mode_id: int | None = None) -> Request:
    """GET_LIDAR_CONF: u32 type, plus a u16 scan-mode id for the per-mode types."""
    if not isinstance(conf_type, int) or not 0 <= conf_type <= 0xFFFFFFFF:
        raise ProtocolError(f"conf_type must be a u32, got {conf_type!r}")
    payload = struct.pack("<I", conf_type)
    if mode_id is not None:
        payload += struct.pack("<H", _u16("mode_id", mode_id))
    elif conf_type in CONF_PER_MODE:
        raise ProtocolError(f"conf type 0x{conf_type:02X} needs a scan-mode id")
    return Request(CMD_GET_LIDAR_CONF, payload)


def set_motor_pwm(pwm: int) -> Request:
    """SET_MOTOR_PWM (A2 via its USB adapter): 0 stops the motor, 660 is ~10 Hz."""
    if not isinstance(pwm, int) or not 0 <= pwm <= MAX_MOTOR_PWM:
        raise ProtocolError(f"motor PWM must be an integer 0..{MAX_MOTOR_PWM}, got {pwm!r}")
    return Request(CMD_SET_MOTOR_PWM, struct.pack("<H", pwm))


def parse_requests(data: bytes) -> tuple[list[Request], bytes]:
    """Split host → device bytes into requests (used by the emulator and by replay).

    Returns the requests and the unconsumed tail (an incomplete request). Bytes that do
    not start with ``A5``, and payload requests with a bad checksum, are dropped one byte
    at a time, as a device would.
    """
    out: list[Request] = []
    i, n = 0, len(data)
    while i < n:
        if data[i] != SYNC_BYTE:
            i += 1
            continue
        if i + 1 >= n:
            break
        cmd = data[i + 1]
        if not cmd & 0x80:
            out.append(Request(cmd))
            i += 2
            continue
        if i + 2 >= n:
            break
        size = data[i + 2]
        end = i + 3 + size + 1
        if end > n:
            break
        if checksum(data[i:end - 1]) != data[end - 1]:
            i += 1
            continue
        out.append(Request(cmd, bytes(data[i + 3:end - 1])))
        i = end
    return out, bytes(data[i:])


# --- descriptors ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Descriptor:
    """The 7-byte response descriptor."""

    length: int  #: bytes of one response packet
    send_mode: int  #: 0 single response, 1 multiple (continuous) responses
    data_type: int

    def encode(self) -> bytes:
        return bytes((SYNC_BYTE, SYNC_BYTE2)) + struct.pack(
            "<IB", (self.length & 0x3FFFFFFF) | (self.send_mode << 30), self.data_type)


def parse_descriptor(raw: bytes) -> Descriptor | None:
    """Parse 7 bytes; None if they are not a descriptor (wrong sync bytes)."""
    if len(raw) < DESCRIPTOR_LEN or raw[0] != SYNC_BYTE or raw[1] != SYNC_BYTE2:
        return None
    word, dtype = struct.unpack_from("<IB", raw, 2)
    return Descriptor(word & 0x3FFFFFFF, word >> 30, dtype)


# --- single-response bodies ---------------------------------------------------------------
HEALTH_STATUS = {0: "Good", 1: "Warning", 2: "Error"}


@dataclass(frozen=True)
class DeviceInfo:
    model: int
    firmware_major: int
    firmware_minor: int
    hardware: int
    serial_number: bytes

    @property
    def firmware(self) -> tuple[int, int]:
        return (self.firmware_major, self.firmware_minor)

    @property
    def model_name(self) -> str:
        """SDK naming rule: high nibble = series, low nibble = sub-model (0x2C → A2M12)."""
        return f"A{self.model >> 4}M{self.model & 0xF}"

    @property
    def serial_hex(self) -> str:
        """Serial as the SDK prints it: byte 0 first."""
        return self.serial_number.hex().upper()

    @property
    def supports_conf(self) -> bool:
        """GET_LIDAR_CONF exists from firmware 1.24 (SDK ``checkSupportConfigCommands``)."""
        return (self.firmware_major, self.firmware_minor) >= (1, 24)

    @property
    def native_baud(self) -> int:
        """SDK ``_getNativeBaudRate`` for the A series: 256000 if hardware >= 6."""
        return 256000 if self.hardware >= 6 else 115200

    def to_dict(self) -> dict:
        return {"model": self.model, "model_name": self.model_name,
                "firmware": f"{self.firmware_major}.{self.firmware_minor:02d}",
                "hardware": self.hardware, "serial_number": self.serial_hex}

    def encode(self) -> bytes:
        return struct.pack("<BBBB16s", self.model, self.firmware_minor, self.firmware_major,
                           self.hardware, self.serial_number)


def parse_device_info(body: bytes) -> DeviceInfo:
    if len(body) < 20:
        raise ProtocolError(f"GET_INFO body is {len(body)} bytes, expected 20")
    model, fw_minor, fw_major, hw = body[:4]
    return DeviceInfo(model, fw_major, fw_minor, hw, bytes(body[4:20]))


@dataclass(frozen=True)
class Health:
    status: int
    error_code: int

    @property
    def status_name(self) -> str:
        return HEALTH_STATUS.get(self.status, f"Unknown({self.status})")

    def to_dict(self) -> dict:
        return {"status": self.status, "status_name": self.status_name,
                "error_code": self.error_code}

    def encode(self) -> bytes:
        return struct.pack("<BH", self.status, self.error_code)


def parse_health(body: bytes) -> Health:
    if len(body) < 3:
        raise ProtocolError(f"GET_HEALTH body is {len(body)} bytes, expected 3")
    status, code = struct.unpack_from("<BH", body)
    return Health(status, code)


@dataclass(frozen=True)
class SampleRate:
    standard_us: int
    express_us: int


def parse_samplerate(body: bytes) -> SampleRate:
    if len(body) < 4:
        raise ProtocolError(f"GET_SAMPLERATE body is {len(body)} bytes, expected 4")
    return SampleRate(*struct.unpack_from("<HH", body))


@dataclass(frozen=True)
class LidarConf:
    """A GET_LIDAR_CONF reply: the echoed type and the raw value bytes."""

    conf_type: int
    value: bytes

    def as_u16(self) -> int:
        return int(struct.unpack_from("<H", self.value.ljust(2, b"\0"))[0])

    def as_u32(self) -> int:
        return int(struct.unpack_from("<I", self.value.ljust(4, b"\0"))[0])

    def as_u8(self) -> int:
        return self.value[0] if self.value else 0

    def as_str(self) -> str:
        return self.value.split(b"\0", 1)[0].decode("ascii", "replace")


def parse_lidar_conf(body: bytes) -> LidarConf:
    if len(body) < 4:
        raise ProtocolError(f"GET_LIDAR_CONF body is {len(body)} bytes, expected >= 4")
    return LidarConf(int(struct.unpack_from("<I", body)[0]), bytes(body[4:]))


@dataclass(frozen=True)
class ScanMode:
    """One scan mode as enumerated with GET_LIDAR_CONF (ids differ between firmwares)."""

    id: int
    name: str
    us_per_sample: float
    max_distance_m: float
    answer_type: int
    extra: dict = field(default_factory=dict, compare=False)

    @property
    def sample_rate(self) -> float:
        return 1e6 / self.us_per_sample if self.us_per_sample > 0 else 0.0

    def to_dict(self) -> dict:
        return {"id": self.id, "name": self.name, "us_per_sample": self.us_per_sample,
                "sample_rate": round(self.sample_rate, 1), "max_distance_m": self.max_distance_m,
                "answer_type": f"0x{self.answer_type:02X}"}


#: Modes assumed for firmware without GET_LIDAR_CONF (< 1.24): SCAN and legacy EXPRESS.
LEGACY_MODES = (
    ScanMode(0, "Standard", 500.0, 12.0, ANS_MEASUREMENT),
    ScanMode(1, "Express", 250.0, 12.0, ANS_CAPSULED),
)


def scan_request_for(mode: ScanMode) -> Request:
    """SCAN for an 0x81 mode, else EXPRESS_SCAN with the mode id (SDK ``startScan``)."""
    if mode.answer_type == ANS_MEASUREMENT:
        return scan()
    # Legacy firmware (no GET_LIDAR_CONF) knows only working mode 0 = legacy express.
    return express_scan(0 if mode in LEGACY_MODES else mode.id)
