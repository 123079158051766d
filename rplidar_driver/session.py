"""The connect / start / stop sequences, written once as sans-IO generator scripts.

A script is a generator that yields *operations* (:class:`Write`, :class:`Sleep`,
:class:`Drain`, :class:`Expect`, :class:`SetBaud`, :class:`SetDTR`) and receives each
operation's result; :class:`~rplidar_driver.link.LidarLink` turns them into port I/O for
both transports, so the subtle parts (baud probing, flushing, mode fallback) exist once.

Connect sequence (what real A2 units need):
    for each baud (the given one, else 115200 then 256000): clear DTR (the adapter's DTR
    line stops the motor), STOP, wait 100 ms, drain until the line is quiet (a previous
    session may have left it streaming), GET_INFO. No answer anywhere → RESET at each
    baud (the boot banner is drained as text), GET_INFO again → else LidarNotResponding.
    Then GET_HEALTH (status 2 → RESET and re-check → LidarHealthError), ACC_BOARD_FLAG,
    and scan-mode enumeration with GET_LIDAR_CONF (firmware >= 1.24; legacy Standard +
    Express otherwise, or if any conf query fails).
"""

from __future__ import annotations

import logging
from collections.abc import Generator
from dataclasses import dataclass, field
from typing import Any

from . import protocol as P
from .core import AccBoardFlag, Banner, LidarProtocol, ScanStarted, UnexpectedReply
from .errors import LidarHealthError, LidarNotResponding, LidarTimeout, ProtocolError

log = logging.getLogger("rplidar_driver")

BAUD_CANDIDATES = (115200, 256000)
MODE_FALLBACK_ORDER = ("Sensitivity", "Boost", "Express", "Standard")


# --- operations ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Write:
    data: bytes


@dataclass(frozen=True)
class Sleep:
    seconds: float


@dataclass(frozen=True)
class Drain:
    """Read and discard until nothing arrived for ``quiet_s`` (at most ``max_s``)."""

    quiet_s: float = 0.05
    max_s: float = 1.0


@dataclass(frozen=True)
class Expect:
    """Read into the protocol core until an event of one of ``types`` appears; the result
    is the event, or None after ``timeout`` seconds."""

    types: tuple[type, ...]
    timeout: float = 1.0


@dataclass(frozen=True)
class SetBaud:
    baud: int


@dataclass(frozen=True)
class SetDTR:
    """Set DTR; transports ignore the error a pty raises (it has no modem lines)."""

    value: bool


@dataclass(frozen=True)
class Open:
    """Open the port at ``baud`` (a transport operation, not used by the scripts here)."""

    baud: int


@dataclass(frozen=True)
class Read:
    """The bytes that arrived, waiting up to about ``timeout`` for the first; ``paced``
    while streaming, when the caller already slept until a revolution is due."""

    timeout: float
    paced: bool = False


Op = Write | Sleep | Drain | Expect | SetBaud | SetDTR | Open | Read
Script = Generator[Op, Any, Any]


@dataclass
class DeviceState:
    """What the connect sequence learned."""

    baud: int = 0
    info: P.DeviceInfo | None = None
    health: P.Health | None = None
    modes: list[P.ScanMode] = field(default_factory=list)
    typical_mode_id: int | None = None
    pwm_supported: bool = True
    pwm_ref: int | None = None
    banner: list[str] = field(default_factory=list)

    def find_mode(self, wanted: str | int | None, fallback: bool = True) -> P.ScanMode:
        """Resolve ``wanted`` (name, id, "typical" or None) to one of the device's modes,
        falling back to the typical mode, then Sensitivity/Boost/Express/Standard."""
        from .errors import UnsupportedMode

        modes = self.modes or list(P.LEGACY_MODES)
        by_id = {m.id: m for m in modes}
        if isinstance(wanted, int) and wanted in by_id:
            return by_id[wanted]
        if isinstance(wanted, str) and wanted.lower() != "typical":
            for m in modes:
                if m.name.lower() == wanted.lower():
                    return m
            if not fallback:
                names = ", ".join(m.name for m in modes)
                raise UnsupportedMode(f"scan mode {wanted!r} is not supported by this device "
                                      f"(it has: {names})")
            log.warning("scan mode %r not supported (device has %s); using the typical mode",
                        wanted, [m.name for m in modes])
        if self.typical_mode_id in by_id:
            return by_id[self.typical_mode_id]
        for name in MODE_FALLBACK_ORDER:
            for m in modes:
                if m.name == name:
                    return m
        return modes[0]


def request_script(proto: LidarProtocol, req: P.Request, types: tuple[type, ...],
             timeout: float, retries: int = 1) -> Script:
    """Send a request and wait for its reply event (retrying once on silence)."""
    for _ in range(retries + 1):
        yield Write(proto.send(req))
        ev = yield Expect((*types, UnexpectedReply), timeout)
        if ev is not None and not isinstance(ev, UnexpectedReply):
            return ev
    return None


def probe_script(proto: LidarProtocol, bauds: tuple[int, ...], timeout: float = 0.5) -> Script:
    """Find the baud at which GET_INFO is answered; returns (baud, info, banner)."""
    banner: list[str] = []
    for use_reset in (False, True):
        for baud in bauds:
            yield SetBaud(baud)
            yield SetDTR(False)
            if use_reset:
                yield Write(proto.send(P.reset()))
                yield Sleep(0.05)
                ev = yield Expect((Banner,), 1.0)
                while ev is not None:
                    banner.append(ev.text)
                    ev = yield Expect((Banner,), 0.2)
            yield Write(proto.send(P.stop()))
            yield Sleep(0.1)
            yield Drain(0.05, 1.0)
            info = yield from request_script(proto, P.get_info(), (P.DeviceInfo,), timeout, 0)
            if info is not None:
                return baud, info, banner
    tried = ", ".join(str(b) for b in bauds)
    raise LidarNotResponding(f"no RPLIDAR answered GET_INFO at {tried} baud (also after RESET); "
                             "check the port, the cable and the power supply")


def connect_script(proto: LidarProtocol, baud: int | None = None,
                   timeout: float = 0.5) -> Script:
    """The full connect sequence; returns a :class:`DeviceState`."""
    st = DeviceState()
    bauds = (baud,) if baud else BAUD_CANDIDATES
    st.baud, st.info, st.banner = yield from probe_script(proto, bauds, timeout)
    health = yield from request_script(proto, P.get_health(), (P.Health,), timeout)
    if health is None:
        raise LidarTimeout("the device answered GET_INFO but not GET_HEALTH")
    if health.status == 2:
        log.warning("health is Error (code 0x%04X); sending RESET", health.error_code)
        yield Write(proto.send(P.reset()))
        yield Sleep(1.0)
        yield Drain(0.1, 2.0)
        health = yield from request_script(proto, P.get_health(), (P.Health,), timeout)
        if health is None or health.status == 2:
            code = health.error_code if health else 0
            raise LidarHealthError(f"device in Protection Stop (health Error, code 0x{code:04X})"
                                   " even after RESET", 2, code)
    st.health = health
    flag = yield from request_script(proto, P.get_acc_board_flag(), (AccBoardFlag,), timeout, 0)
    st.pwm_supported = True if flag is None else flag.motor_pwm_supported
    if st.info.supports_conf:
        st.modes, st.typical_mode_id = (yield from enumerate_modes(proto, timeout))
        rot = yield from request_script(proto, P.get_lidar_conf(P.CONF_DESIRED_ROT_FREQ),
                                  (P.LidarConf,), timeout, 0)
        if rot is not None and len(rot.value) >= 4:
            st.pwm_ref = int.from_bytes(rot.value[2:4], "little") or None
    if not st.modes:
        st.modes = list(P.LEGACY_MODES)
    return st


def enumerate_modes(proto: LidarProtocol, timeout: float) -> Script:
    """GET_LIDAR_CONF count/name/µs/max-distance/answer-type per mode, and the typical one.
    Returns ([], None) if anything fails, so the caller falls back to the legacy modes."""

    def conf(ct: int, mode_id: int | None = None) -> Script:
        return request_script(proto, P.get_lidar_conf(ct, mode_id), (P.LidarConf,), timeout)

    count = yield from conf(P.CONF_SCAN_MODE_COUNT)
    if count is None:
        return [], None
    modes = []
    for i in range(min(count.as_u16(), 32)):
        name = yield from conf(P.CONF_SCAN_MODE_NAME, i)
        us = yield from conf(P.CONF_SCAN_MODE_US_PER_SAMPLE, i)
        dist = yield from conf(P.CONF_SCAN_MODE_MAX_DISTANCE, i)
        ans = yield from conf(P.CONF_SCAN_MODE_ANS_TYPE, i)
        if None in (name, us, dist, ans):
            return [], None
        if ans.as_u8() not in P.MEASUREMENT_TYPES:
            log.warning("mode %d (%s) has unknown answer type 0x%02X; skipped", i,
                        name.as_str(), ans.as_u8())
            continue
        modes.append(P.ScanMode(i, name.as_str(), us.as_u32() / 256.0, dist.as_u32() / 256.0,
                                ans.as_u8()))
    typ = yield from conf(P.CONF_SCAN_MODE_TYPICAL)
    return modes, (typ.as_u16() if typ is not None else None)


def motor_script(proto: LidarProtocol, state: DeviceState, pwm: int | None) -> Script:
    """Start (pwm > 0) or stop (pwm == 0) the motor: DTR cleared + SET_MOTOR_PWM."""
    if pwm:
        yield SetDTR(False)
    if state.pwm_supported:
        yield Write(proto.send(P.set_motor_pwm(pwm or 0)))
        yield Sleep(0.01)
    if not pwm:
        yield SetDTR(True)


def start_scan_script(proto: LidarProtocol, state: DeviceState, mode: P.ScanMode,
                      motor_pwm: int | None, timeout: float = 3.0) -> Script:
    """Spin the motor and start ``mode``; returns the ScanStarted event."""
    pwm = motor_pwm if motor_pwm is not None else (state.pwm_ref or P.DEFAULT_MOTOR_PWM)
    if pwm <= 0:
        raise ProtocolError(f"motor_pwm must be positive to scan, got {pwm}")
    yield from motor_script(proto, state, pwm)
    yield Write(proto.send(P.scan_request_for(mode), mode))
    ev = yield Expect((ScanStarted,), timeout)
    if ev is None:
        raise LidarTimeout(f"no scan descriptor within {timeout:.1f} s after starting {mode.name}")
    return ev


def stop_script(proto: LidarProtocol, state: DeviceState | None, motor_off: bool = True) -> Script:
    """STOP, wait, motor off, drain (the clean exit)."""
    yield Write(proto.send(P.stop()))
    yield Sleep(0.1)
    if motor_off and state is not None:
        yield from motor_script(proto, state, 0)
    yield Drain(0.02, 0.3)


def restart_script(proto: LidarProtocol, state: DeviceState, mode: P.ScanMode,
                   motor_pwm: int | None) -> Script:
    """Watchdog recovery: RESET, wait out the boot banner, restart the scan."""
    yield Write(proto.send(P.reset()))
    yield Sleep(0.5)
    yield Drain(0.05, 2.0)
    yield Write(proto.send(P.stop()))
    yield Sleep(0.05)
    yield Drain(0.05, 1.0)
    return (yield from start_scan_script(proto, state, mode, motor_pwm))

