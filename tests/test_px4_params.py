"""The PX4 parameter files in ``px4/``: their format, their documentation, and their agreement
with flightd's own defaults and with a real PX4 build.

``px4/flightd.params`` holds what the daemon expects of PX4 on the drone; ``px4/sitl_sih.params``
the SITL-only settings applied on top of it. Both are QGroundControl parameter files: ``#``
comment lines, then one row per parameter, ``Vehicle-Id<TAB>Component-Id<TAB>Name<TAB>Value<TAB>
Type`` with the MAVLink ``MAV_PARAM_TYPE`` (PX4 uses only 6 = INT32 and 9 = REAL32).

With ``PX4_SITL_DIR`` naming a PX4 SITL build (a directory holding ``bin/px4`` and ``etc/``),
two more tests run: every row against the build's own parameter metadata
(``etc/extras/parameters.json.xz``: name, type, range, enum values, bitmask bits), and a boot of
that PX4 (SIH quadrotor, headless) with both files applied through ``PX4_PARAM_<NAME>``
overrides, reading every parameter back over its ground-station link.
"""

from __future__ import annotations

import json
import lzma
import math
import os
import re
import struct
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from flightd.app import TICK_S
from flightd.config import EXAMPLE_CONFIG, GeofenceConfig, VehicleConfig
from forestsim.sitl.real_px4 import instance_ports, stop_process_group, udp_free

ROOT = Path(__file__).resolve().parents[1]
FIELD = ROOT / "px4" / "flightd.params"
SITL = ROOT / "px4" / "sitl_sih.params"
DOC = ROOT / "docs" / "px4_params.md"
HEADER = "# Onboard parameters for Vehicle 1"
COLUMNS = "# Vehicle-Id Component-Id Name Value Type"
INT32, REAL32 = 6, 9
#: Generated per board from its serial ports (Tools/serial in PX4): a SITL build has none.
BOARD_ONLY = re.compile(r"^(MAV_\d_CONFIG|SER_[A-Z0-9]+_BAUD)$")
#: The only rows the SITL file may carry: SIH's EKF2 noise and the no-radio relaxations.
SITL_ONLY = {"EKF2_ACC_NOISE", "EKF2_GYR_NOISE", "COM_RC_IN_MODE", "NAV_DLL_ACT", "COM_RCL_EXCEPT",
             "MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC"}


# ------------------------------------------------------------------------ the loader
class ParamFileError(ValueError):
    """A malformed parameter file; the message names the file and line."""


@dataclass(frozen=True)
class Param:
    vehicle: int
    component: int
    name: str
    value: int | float
    type: int
    line: int


def load_params(path: Path) -> dict[str, Param]:
    """Parse a QGroundControl parameter file as QGroundControl reads it, but strictly."""
    text = path.read_bytes().decode("utf-8")  # no newline translation: a CR must show
    if "\r" in text:
        raise ParamFileError(f"{path.name}: carriage returns (QGC would read them into the type)")
    lines = text.split("\n")
    if lines[0] != HEADER:
        raise ParamFileError(f"{path.name}:1: first line must be {HEADER!r}")
    if COLUMNS not in lines:
        raise ParamFileError(f"{path.name}: no {COLUMNS!r} line")
    out: dict[str, Param] = {}
    for i, line in enumerate(lines, 1):
        if not line or line.startswith("#"):
            continue
        where = f"{path.name}:{i}"
        cols = line.split("\t")
        if len(cols) != 5:
            raise ParamFileError(f"{where}: {len(cols)} tab-separated columns, expected 5")
        vehicle, component, name, value, ptype = cols
        if not re.fullmatch(r"[A-Z][A-Z0-9_]{0,15}", name):
            raise ParamFileError(f"{where}: {name!r} is not a PX4 parameter name (<= 16 chars)")
        if name in out:
            raise ParamFileError(f"{where}: {name} twice (first on line {out[name].line})")
        if not (vehicle.isdigit() and component.isdigit() and ptype.isdigit()):
            raise ParamFileError(f"{where}: Vehicle-Id, Component-Id and Type must be integers")
        t = int(ptype)
        if t == INT32:
            if not re.fullmatch(r"-?\d+", value) or not -2**31 <= int(value) < 2**31:
                raise ParamFileError(f"{where}: {name} = {value!r} is not an INT32")
            v: int | float = int(value)
        elif t == REAL32:
            try:
                v = float(value)
            except ValueError:
                raise ParamFileError(f"{where}: {name} = {value!r} is not a number") from None
            if not math.isfinite(v) or abs(v) > 3.4e38:
                raise ParamFileError(f"{where}: {name} = {value!r} is not a finite REAL32")
        else:
            raise ParamFileError(f"{where}: {name}: type {t}, PX4 has only 6 (INT32), 9 (REAL32)")
        out[name] = Param(int(vehicle), int(component), name, v, t, i)
    if not out:
        raise ParamFileError(f"{path.name}: no parameter rows")
    return out


def assert_refused(path: Path, text: str | bytes, match: str) -> None:
    """:func:`load_params` refuses ``path`` holding ``text`` with an error matching ``match``."""
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    with pytest.raises(ParamFileError, match=match):
        load_params(path)


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


@pytest.fixture(scope="module")
def field() -> dict[str, Param]:
    return load_params(FIELD)


@pytest.fixture(scope="module")
def sitl() -> dict[str, Param]:
    return load_params(SITL)


def value(params: dict[str, Param], name: str) -> float:
    return params[name].value


# ------------------------------------------------------------------------ format
def test_both_files_parse_as_qgroundcontrol_parameter_files(field, sitl):
    for params in (field, sitl):
        # QGC refuses a whole file whose Vehicle-Id is not the vehicle's system id; one file is
        # one vehicle, and PX4's parameters live on the autopilot component (1)
        assert {p.vehicle for p in params.values()} == {1}
        assert {p.component for p in params.values()} == {1}
    assert len(field) >= 25 and len(sitl) == len(SITL_ONLY)


@pytest.mark.parametrize("row, message", [
    ("1\t1\tCOM_OF_LOSS_T\t1.0", "4 tab-separated columns"),
    ("1\t1\tCOM_OF_LOSS_T\t1.0\t9\t", "6 tab-separated columns"),
    ("1 1 COM_OF_LOSS_T 1.0 9", "1 tab-separated columns"),
    ("1\t1\tCOM_OF_LOSS_T\t1.0\t4", "type 4"),
    ("1\t1\tNAV_RCL_ACT\t3.0\t6", "not an INT32"),
    ("1\t1\tNAV_RCL_ACT\t4294967296\t6", "not an INT32"),
    ("1\t1\tCOM_OF_LOSS_T\tone\t9", "not a number"),
    ("1\t1\tCOM_OF_LOSS_T\tnan\t9", "not a finite REAL32"),
    ("1\t1\tcom_of_loss_t\t1.0\t9", "not a PX4 parameter name"),
    ("1\t1\tCOM_OF_LOSS_T_TOO_LONG\t1.0\t9", "not a PX4 parameter name"),
    ("1\t1\tCOM_OF_LOSS_T\t1.0\t9\n1\t1\tCOM_OF_LOSS_T\t2.0\t9", "twice"),
    ("x\t1\tCOM_OF_LOSS_T\t1.0\t9", "must be integers"),
])
def test_the_loader_refuses_what_qgroundcontrol_would_misread(tmp_path, row, message):
    assert_refused(tmp_path / "bad.params", f"{HEADER}\n#\n{COLUMNS}\n{row}\n", message)


def test_the_loader_refuses_a_file_without_qgroundcontrols_frame(tmp_path):
    p = tmp_path / "bad.params"
    row = "1\t1\tCOM_OF_LOSS_T\t1.0\t9"
    assert_refused(p, f"{HEADER}\r\n{COLUMNS}\r\n{row}\r\n".encode(), "carriage returns")
    assert_refused(p, f"# parameters\n{COLUMNS}\n{row}\n", "first line")
    assert_refused(p, f"{HEADER}\n{row}\n", "no '# Vehicle-Id")
    assert_refused(p, f"{HEADER}\n{COLUMNS}\n", "no parameter rows")
    p.write_text(f"{HEADER}\n{COLUMNS}\n{row}\n")
    assert load_params(p)["COM_OF_LOSS_T"] == Param(1, 1, "COM_OF_LOSS_T", 1.0, REAL32, 3)


# ------------------------------------------------------------------------ documentation
def doc_rows() -> dict[str, str]:
    """``| `NAME` | value | ...`` table rows of docs/px4_params.md, per file section."""
    rows: dict[str, str] = {}
    section = ""
    for line in DOC.read_text(encoding="utf-8").splitlines():
        if line.startswith("## "):
            section = line
        m = re.match(r"^\| `([A-Z0-9_]+)` \| `([^`]+)` \|", line)
        if m:
            key = ("sitl:" if "sitl_sih.params" in section else "field:") + m.group(1)
            assert key not in rows, f"{key} documented twice"
            cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
            assert len(cells) == 4 and all(cells), f"{key}: want name | value | PX4 | flightd"
            rows[key] = m.group(2)
    return rows


def test_every_parameter_is_explained_with_its_value(field, sitl):
    rows = doc_rows()
    for prefix, params in (("field:", field), ("sitl:", sitl)):
        for p in params.values():
            key = prefix + p.name
            assert key in rows, f"{p.name} ({prefix[:-1]} file) is not explained in {DOC.name}"
            assert float(rows[key]) == p.value, f"{DOC.name} says {p.name} = {rows[key]}"
    documented = set(rows)
    files = {"field:" + n for n in field} | {"sitl:" + n for n in sitl}
    assert documented == files, f"documented but not in the files: {documented - files}"


# ------------------------------------------------------------------------ flightd's defaults
def test_take_off_altitude_is_the_altitude_flightd_holds(field):
    assert value(field, "MIS_TAKEOFF_ALT") == VehicleConfig().target_altitude_m


def test_px4_velocity_limits_admit_what_flightd_commands(field):
    v = VehicleConfig()
    assert value(field, "MPC_XY_VEL_MAX") >= v.max_speed_m_s
    assert value(field, "MPC_Z_VEL_MAX_UP") >= v.max_vertical_speed_m_s
    assert value(field, "MPC_Z_VEL_MAX_DN") >= v.max_vertical_speed_m_s
    # PX4's braking in Hold/Position after a hand-back is no softer than flightd's own ramp:
    # the shipped policy's limit (the default takes it), or the limit without a policy
    import onnx

    from flightd.config import SHIPPED_POLICY
    from flightd.contract import PolicyContract

    meta = {p.key: p.value for p in onnx.load(str(SHIPPED_POLICY)).metadata_props}
    acc = max(PolicyContract.from_metadata(meta).max_acc_m_s2, v.acc_limit_m_s2)
    assert v.max_acc_m_s2 is None
    assert value(field, "MPC_ACC_HOR") >= acc
    assert value(field, "MPC_ACC_HOR_MAX") >= acc
    # the horizontal cap is PX4's: the manual and auto speeds must not exceed it, and the
    # "all limits at once" overrides must stay off (negative) or they rewrite the others
    assert value(field, "MPC_VEL_MANUAL") <= value(field, "MPC_XY_VEL_MAX")
    assert value(field, "MPC_XY_CRUISE") <= value(field, "MPC_XY_VEL_MAX")
    assert value(field, "MPC_XY_VEL_ALL") < 0 and value(field, "MPC_Z_VEL_ALL") < 0


def test_offboard_loss_timeout_outlasts_many_setpoint_periods(field):
    # flightd's control tick is its setpoint period (MAVSDK repeats the setpoint at 20 Hz):
    # ten periods leave room for a burst of lost packets on the serial link
    assert value(field, "COM_OF_LOSS_T") >= 10 * TICK_S
    assert value(field, "COM_OBL_RC_ACT") == 0  # Position mode: the pilot has the sticks


def test_px4_geofence_lies_outside_flightds_box(field):
    g = GeofenceConfig()
    corners = [(f, left) for f in (g.forward_min_m, g.forward_max_m)
               for left in (g.left_min_m, g.left_max_m)]
    reach = max(math.hypot(f, left) for f, left in corners)  # from the engage point
    assert value(field, "GF_MAX_HOR_DIST") > reach
    assert value(field, "GF_MAX_VER_DIST") > g.max_altitude_m
    assert value(field, "GF_MAX_VER_DIST") > value(field, "MIS_TAKEOFF_ALT")
    assert value(field, "GF_ACTION") in (2, 5)  # Hold or Land: no Return climb into a canopy


def test_companion_link_baud_is_the_one_flightd_is_configured_for(field):
    (baud,) = re.findall(r"serial://\S+:(\d+)", EXAMPLE_CONFIG.read_text(encoding="utf-8"))
    assert value(field, "SER_TEL2_BAUD") == int(baud)
    assert value(field, "MAV_1_CONFIG") == 102  # TELEM 2 in PX4's serial port table
    assert value(field, "MAV_1_MODE") == 2  # Onboard


def test_pilot_takeover_settings_match_the_virtual_px4_the_sitl_tests_fly(field):
    from forestsim.sitl.px4 import DEFAULT_PARAMS

    for name in ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_RC_OVERRIDE", "COM_DL_LOSS_T",
                 "GF_ACTION"):
        assert value(field, name) == DEFAULT_PARAMS[name], name
    assert int(value(field, "COM_RC_OVERRIDE")) & 0b10, "sticks must take over from OFFBOARD"


def test_the_field_file_carries_none_of_the_sitl_relaxations(field, sitl):
    assert set(sitl) == SITL_ONLY
    assert not {"EKF2_ACC_NOISE", "EKF2_GYR_NOISE"} & set(field)  # a real IMU's own values
    assert value(field, "NAV_DLL_ACT") != 0
    assert int(value(field, "COM_RCL_EXCEPT")) & 0b110 == 0  # radio loss acts in auto/offboard
    assert value(field, "COM_RC_IN_MODE") == 0  # the radio, not a ground-station joystick
    for name in set(field) & set(sitl):
        assert value(field, name) != value(sitl, name), f"{name}: no point in overriding"


def test_the_sitl_flights_fly_what_the_files_say(field, sitl):
    # forestsim's real-PX4 backend sets its parameters itself (PX4_PARAM_*): each one is the
    # SITL file's value, or else the field file's
    from forestsim.sitl.real_px4 import EKF2_MATCHED, SITL_PARAMS

    for name, v in {**SITL_PARAMS, **EKF2_MATCHED}.items():
        source = sitl if name in sitl else field
        assert name in source, f"{name} is set for SITL flights but in neither file"
        assert float(value(source, name)) == pytest.approx(float(v)), name


# ------------------------------------------------------------------------ a real PX4 build
def px4_dir() -> Path:
    where = os.environ.get("PX4_SITL_DIR")
    if not where:
        pytest.skip("PX4_SITL_DIR is not set (a PX4 SITL build: bin/px4 and etc/)")
    d = Path(where)
    if not (d / "bin" / "px4").is_file() or not (d / "etc" / "init.d-posix" / "rcS").is_file():
        pytest.skip(f"PX4_SITL_DIR={d} holds no bin/px4 and etc/init.d-posix/rcS")
    return d


def test_every_parameter_fits_the_builds_own_metadata(field, sitl):
    meta_file = px4_dir() / "etc" / "extras" / "parameters.json.xz"
    if not meta_file.is_file():
        pytest.skip(f"{meta_file} is missing (built without parameter metadata)")
    meta = {p["name"]: p for p in json.loads(lzma.decompress(meta_file.read_bytes()))["parameters"]}
    board_only = []
    for p in [*field.values(), *sitl.values()]:
        if p.name not in meta:
            assert BOARD_ONLY.match(p.name), f"{p.name} does not exist in this PX4 build"
            board_only.append(p.name)
            continue
        m = meta[p.name]
        assert {"Int32": INT32, "Float": REAL32}[m["type"]] == p.type, f"{p.name}: type"
        if "min" in m:
            assert p.value >= m["min"], f"{p.name} = {p.value} < min {m['min']}"
        if "max" in m:
            assert p.value <= m["max"], f"{p.name} = {p.value} > max {m['max']}"
        if "values" in m:
            assert p.value in {e["value"] for e in m["values"]}, f"{p.name} = {p.value}: no such"
        if "bitmask" in m:
            bits = sum(1 << b["index"] for b in m["bitmask"])
            assert int(p.value) & ~bits == 0, f"{p.name} = {p.value}: unknown bits"
    # the serial-port parameters are the companion link's; the rest of its instance is here
    assert sorted(board_only) == ["MAV_1_CONFIG", "SER_TEL2_BAUD"]
    assert "MAV_1_MODE" in meta and "MAV_1_RATE" in meta


def _stop(proc: subprocess.Popen) -> None:
    stop_process_group(proc, 3.0)


def test_a_booted_px4_holds_every_parameter_as_loaded(field, sitl, tmp_path):
    """PX4 itself (SIH, headless), every row set by ``PX4_PARAM_<NAME>``, read back by name."""
    d = px4_dir()
    from pymavlink import mavutil

    wanted = {**field, **sitl}  # the SITL rows replace the field ones, as documented
    env = {k: v for k, v in os.environ.items() if not k.startswith("PX4_PARAM_")}
    env.update(PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim")
    for p in wanted.values():
        if not BOARD_ONLY.match(p.name):
            env[f"PX4_PARAM_{p.name}"] = str(p.value)
    free = [n for n in range(9, 0, -1)
            if all(udp_free(port) for port in instance_ports(n).values())]
    if not free:
        pytest.skip("no PX4 instance 1-9 has all its UDP ports free")
    n = free[0]
    work = tmp_path / "px4"
    work.mkdir()
    log = work / "px4.log"
    with log.open("wb") as out:
        proc = subprocess.Popen([str(d / "bin" / "px4"), "-d", str(d / "etc"), "-w", str(work),
                                 "-i", str(n)], cwd=work, env=env, stdout=out,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
    link = None
    try:
        link = mavutil.mavlink_connection(f"udpout:127.0.0.1:{18570 + n}", source_system=255,
                                          source_component=190)
        deadline = time.monotonic() + 15.0
        hb = None
        while hb is None and time.monotonic() < deadline and proc.poll() is None:
            link.mav.heartbeat_send(6, 8, 0, 0, 0)  # a GCS: PX4 answers the sender
            hb = link.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        tail = log.read_text(errors="replace")[-1500:]
        assert hb is not None, f"PX4 instance {n} sent no heartbeat in 15 s:\n{tail}"
        assert hb.get_srcSystem() == n + 1
        got: dict[str, tuple[int, float]] = {}
        todo = [name for name in wanted if not BOARD_ONLY.match(name)]
        for _attempt in range(3):
            for name in todo:
                if name not in got:
                    link.mav.param_request_read_send(n + 1, 1, name.encode(), -1)
            end = time.monotonic() + 1.5
            while time.monotonic() < end and len(got) < len(todo):
                msg = link.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
                if msg is not None and msg.param_id in todo:
                    got[msg.param_id] = (msg.param_type, msg.param_value)
            if len(got) == len(todo):
                break
        missing = sorted(set(todo) - set(got))
        assert not missing, f"PX4 does not answer for {missing}"
        for name in todo:
            ptype, raw = got[name]
            p = wanted[name]
            assert ptype == p.type, f"{name}: PX4 type {ptype}, file {p.type}"
            if ptype == INT32:  # PX4 sends an INT32's bytes in the float field
                v = struct.unpack("<i", struct.pack("<f", raw))[0]
                assert v == p.value, f"{name}: PX4 holds {v}, file {p.value}"
            else:
                assert raw == f32(p.value), f"{name}: PX4 holds {raw}, file {p.value}"
        assert proc.poll() is None, "PX4 exited during the test"
    finally:
        if link is not None:
            link.close()
        _stop(proc)

