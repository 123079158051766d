"""The vehicle link: a thin asyncio adapter over the MAVSDK 4.x *native* API.

It keeps MAVSDK's object model, its FRD body frame and its 4.x getter/stream split out of the
rest of flightd. It offers:

* :meth:`Vehicle.states` — an async iterator of :class:`~flightd.vehicle_state.VehicleState`
  snapshots (connection, arming, in-air, flight mode, local NED position/velocity, attitude,
  battery, health);
* :meth:`Vehicle.set_velocity_body_flu` — a body-frame velocity command in *our* convention
  (REP 103 FLU, CCW yaw rate), converted once with :func:`flightd.frames.flu_to_frd`;
* :meth:`Vehicle.send_obstacle_distance` — MAVLink ``OBSTACLE_DISTANCE`` for PX4's collision
  prevention, through MAVSDK's ``mavlink_direct`` plugin (MAVSDK has no API for it);
* a handful of mode requests (offboard start/stop, hold, land, return) that raise
  :class:`VehicleCommandError` naming the refusal instead of returning result codes.

Link loss: MAVSDK marks a system disconnected ~3 s after the last HEARTBEAT (measured,
``benchmarks/bench_vehicle_link.py``); we additionally mark the link down when no telemetry
arrived for ``link_timeout_s`` (default 1.5 s), so the supervisor hears about it sooner.
States then carry ``connected=False``. UDP links recover by themselves (MAVSDK keeps
listening); serial links are re-opened after ``reopen_after_s``.

Offboard and RC override: MAVSDK stops streaming setpoints by itself once the autopilot reports a
mode other than OFFBOARD (3 s after ``start()``); PX4 accepts OFFBOARD only after a setpoint
stream of about 1 s, so :meth:`Vehicle.start_offboard` sends a hover setpoint if needed and waits
until the stream is old enough.

MAVSDK's own log lines are routed to the ``flightd.mavsdk`` logger (not stdout), so a daemon's
stdout stays machine-readable; a line repeated at full rate is logged once every 10 s.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import replace
from typing import Any

from flightd.config import URL_SCHEMES
from flightd.frames import flu_to_frd
from flightd.lograte import RepeatLimiter
from flightd.vehicle_state import VehicleState

log = logging.getLogger("flightd.vehicle")
_mavsdk_log = logging.getLogger("flightd.mavsdk")
# after a link loss MAVSDK reports each failed send, 20 times a second
_mavsdk_log.addFilter(RepeatLimiter())

__all__ = [
    "URL_SCHEMES",
    "Vehicle",
    "VehicleCommandError",
    "VehicleConnectError",
    "VehicleError",
    "VehicleState",
    "check_udpin_free",
]

class VehicleError(Exception):
    """Base class of everything this module raises; the message names the problem."""


class VehicleConnectError(VehicleError):
    """Bad connection URL, port busy, serial device missing, or no autopilot within the timeout."""


class VehicleCommandError(VehicleError):
    """The autopilot (or MAVSDK) refused or timed out a command; ``result`` is MAVSDK's name."""

    def __init__(self, message: str, result: str = "UNKNOWN") -> None:
        super().__init__(message)
        self.result = result


def check_udpin_free(url: str) -> None:
    """Refuse a ``udpin://`` port that another process has bound.

    MAVSDK binds with address reuse, so a second process on the same port would silently
    share (and steal) the vehicle's traffic instead of failing: bind it once ourselves,
    without reuse, to find out. Raises :class:`VehicleConnectError` naming the port.
    """
    if not url.startswith("udpin://"):
        return
    hostport = url[len("udpin://"):]
    host, _, port_txt = hostport.rpartition(":")
    try:
        port = int(port_txt)
    except ValueError:
        raise VehicleConnectError(f"vehicle URL {url!r}: {port_txt!r} is not a UDP port") from None
    if not 0 < port < 65536:
        raise VehicleConnectError(f"vehicle URL {url!r}: port {port} is out of range 1–65535")
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        try:
            sock.bind((host or "0.0.0.0", port))
        except OSError as exc:
            raise VehicleConnectError(
                f"vehicle URL {url}: UDP port {port} is already in use by another process "
                f"({exc.strerror}); stop it or pick another port"
            ) from None


_LOG_LEVELS = {0: logging.DEBUG, 1: logging.INFO, 2: logging.WARNING, 3: logging.ERROR}
_log_routed = False


def _route_mavsdk_logs() -> None:
    """Send MAVSDK's C++ log lines to Python logging instead of stdout (once per process)."""
    global _log_routed
    if _log_routed:
        return
    from mavsdk import logging as mlog

    def handler(level: Any, message: str, file: str | None, line: int) -> bool:
        _mavsdk_log.log(_LOG_LEVELS.get(int(level), logging.INFO), "%s", message)
        return True  # suppress MAVSDK's default stdout printing

    mlog.log_subscribe(handler)
    _log_routed = True


def _result_name(exc: BaseException) -> str:
    result = getattr(exc, "result", None)
    return getattr(result, "name", str(result)) if result is not None else type(exc).__name__


class Vehicle:
    """MAVSDK 4.x vehicle adapter. Create, ``await connect(url)``, use, ``await close()``.

    ``link_timeout_s``: telemetry silence that counts as link loss. ``min_stream_s``: how long a
    setpoint stream must run before OFFBOARD is requested (PX4 wants > 1 s).
    ``command_timeout_s``: upper bound for any one mode request.
    """

    def __init__(
        self,
        *,
        link_timeout_s: float = 1.5,
        min_stream_s: float = 1.1,
        command_timeout_s: float = 5.0,
        reopen_after_s: float = 5.0,
        route_mavsdk_logs: bool = True,
    ) -> None:
        self.link_timeout_s = float(link_timeout_s)
        self.min_stream_s = float(min_stream_s)
        self.command_timeout_s = float(command_timeout_s)
        self.reopen_after_s = float(reopen_after_s)
        self._route_logs = route_mavsdk_logs
        self._mavsdk: Any = None
        self._system: Any = None
        self._tel: Any = None
        self._offboard: Any = None
        self._action: Any = None
        self._direct: Any = None
        self._conn_handle: Any = None
        self._url = ""
        self._tasks: list[asyncio.Task] = []
        self._subscribers: set[asyncio.Queue[VehicleState]] = set()
        self._raw = VehicleState()
        self._mavsdk_connected = False
        self._last_rx = 0.0
        self._state = VehicleState(t=time.monotonic())
        self._stream_since: float | None = None
        self._last_setpoint: tuple[float, float, float, float] | None = None
        self._closed = False

    # -- connection -----------------------------------------------------------------------------
    async def connect(self, url: str, timeout_s: float = 10.0) -> None:
        """Open ``url`` (``udpin://0.0.0.0:14540``, ``serial:///dev/ttyTHS1:921600``, …) and
        wait up to ``timeout_s`` for an autopilot HEARTBEAT. Raises :class:`VehicleConnectError`.
        """
        if self._mavsdk is not None:
            raise VehicleError("connect() called twice; create a new Vehicle instead")
        if not isinstance(url, str) or not url.startswith(URL_SCHEMES):
            raise VehicleConnectError(
                f"vehicle URL {url!r} is not a MAVSDK connection URL; expected one of "
                f"{', '.join(s + '…' for s in URL_SCHEMES)} (e.g. udpin://0.0.0.0:14540 or "
                "serial:///dev/ttyTHS1:921600)"
            )
        if not (timeout_s > 0 and math.isfinite(timeout_s)):
            raise VehicleConnectError(f"connect timeout must be > 0 s, got {timeout_s!r}")
        check_udpin_free(url)
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        if self._route_logs:
            _route_mavsdk_logs()
        self._url = url
        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        self._mavsdk = Mavsdk(cfg)
        try:
            self._conn_handle = await self._mavsdk.add_any_connection(url)
        except MavsdkConnectionError as exc:
            await self.close()
            raise VehicleConnectError(f"cannot open vehicle link {url}: {exc}") from None
        system = await self._mavsdk.first_autopilot(timeout_s=float(timeout_s))
        if system is None:
            await self.close()
            raise VehicleConnectError(
                f"no autopilot heartbeat on {url} within {timeout_s:g} s "
                "(is PX4 running and sending to this port / is the baud rate right?)"
            )
        self._system = system
        self._tel = TelemetryAsync(system)
        self._offboard = OffboardAsync(system)
        self._action = ActionAsync(system)
        self._direct = MavlinkDirectAsync(system)
        self._mavsdk_connected = True
        self._last_rx = time.monotonic()
        self._update(connected=True)
        for name, coro in (
            ("connected", self._watch_connected()),
            ("flight_mode", self._watch(self._tel.subscribe_flight_mode, self._on_mode)),
            ("armed", self._watch(self._tel.subscribe_armed, lambda v: {"armed": bool(v)})),
            ("in_air", self._watch(self._tel.subscribe_in_air, lambda v: {"in_air": bool(v)})),
            (
                "landed_state",
                self._watch(self._tel.subscribe_landed_state,
                            lambda v: {"landed_state": getattr(v, "name", str(v))}),
            ),
            (
                "health",
                self._watch(self._tel.subscribe_health_all_ok, lambda v: {"health_ok": bool(v)}),
            ),
            ("position", self._watch(self._tel.subscribe_position_velocity_ned, self._on_pv)),
            (
                "attitude",
                self._watch(
                    self._tel.subscribe_attitude_euler,
                    lambda a: {"yaw_deg": float(a.yaw_deg), "roll_deg": float(a.roll_deg),
                               "pitch_deg": float(a.pitch_deg)},
                    publish=False,
                ),
            ),
            ("battery", self._watch(self._tel.subscribe_battery, self._on_battery, publish=False)),
            ("link", self._link_watchdog()),
        ):
            self._tasks.append(asyncio.create_task(coro, name=f"vehicle-{name}"))
        await self._seed()
        log.info("vehicle connected on %s", url)

    async def _seed(self) -> None:
        """Fill the state from MAVSDK's cached values: its streams only report on the next
        message, so without this the flight mode reads UNKNOWN for up to a heartbeat period
        and health reads False until the next SYS_STATUS."""
        tel = self._tel
        with contextlib.suppress(Exception):
            mode = await asyncio.wait_for(tel.flight_mode(), 1.0)
            if self._raw.flight_mode == "UNKNOWN":
                self._update(**self._on_mode(mode))
        with contextlib.suppress(Exception):
            armed = await asyncio.wait_for(tel.armed(), 1.0)
            in_air = await asyncio.wait_for(tel.in_air(), 1.0)
            self._update(armed=bool(armed), in_air=bool(in_air))
        with contextlib.suppress(Exception):
            # the SYS_STATUS that came with the first heartbeat arrived before our
            # subscription; without this health reads False until the next one (up to ~1 s)
            if bool(await asyncio.wait_for(tel.health_all_ok(), 1.0)):
                self._update(health_ok=True)

    async def wait_healthy(self, timeout_s: float = 10.0) -> None:
        """Wait until MAVSDK's ``health_all_ok`` (sensors, local+global position, home) is True.

        Raises :class:`VehicleError` naming the checks that are still failing.
        """
        self._require()
        deadline = time.monotonic() + timeout_s
        async for st in self.states():
            if st.health_ok:
                return
            if time.monotonic() >= deadline:
                break
            # states() yields at >= link-watchdog rate, so the deadline is honoured
        failing = "unknown"
        with contextlib.suppress(Exception):
            h = await asyncio.wait_for(self._tel.health(), 1.0)
            failing = ", ".join(k for k, v in vars(h).items() if v is False) or "none reported"
        raise VehicleError(f"vehicle not healthy within {timeout_s:g} s; failing checks: {failing}")

    @property
    def state(self) -> VehicleState:
        """The latest state (without waiting)."""
        return self._state

    async def states(self) -> AsyncIterator[VehicleState]:
        """Yield the current state, then every change (position updates at the telemetry rate,
        and mode/arming/health/connection changes at once; at least every 0.2 s).

        A slow consumer loses old states, never the newest one.
        """
        q: asyncio.Queue[VehicleState] = asyncio.Queue(maxsize=32)
        self._subscribers.add(q)
        try:
            yield self._state
            while not self._closed:
                yield await q.get()
        finally:
            self._subscribers.discard(q)

    # -- commands -------------------------------------------------------------------------------
    async def set_velocity_body_flu(
        self, forward: float, left: float, up: float, yaw_rate_ccw_deg_s: float
    ) -> None:
        """Command a body-frame velocity: forward/left/up m/s, yaw rate deg/s counter-clockwise.

        Hands the setpoint to MAVSDK, which repeats it at 20 Hz; call it when the command
        changes (the control loop calls it every revolution). Non-finite values are refused
        with :class:`VehicleError` — they must never reach the autopilot.
        """
        self._require()
        values = (forward, left, up, yaw_rate_ccw_deg_s)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
            raise VehicleError(f"refusing non-finite velocity setpoint {values!r}")
        from mavsdk.asyncio.plugins.offboard import VelocityBodyYawspeed

        f, r, d, yaw_cw = flu_to_frd(forward, left, up, yaw_rate_ccw_deg_s)
        await self._offboard.set_velocity_body(VelocityBodyYawspeed(f, r, d, yaw_cw))
        if self._stream_since is None:
            self._stream_since = time.monotonic()
        self._last_setpoint = (forward, left, up, yaw_rate_ccw_deg_s)

    async def send_obstacle_distance(self, fields: dict[str, Any]) -> None:
        """Send one ``OBSTACLE_DISTANCE`` (``fields``: MAVLink field names, e.g.
        :meth:`flightd.obstacle.ObstacleDistance.as_fields`). Raises :class:`VehicleError`
        when MAVSDK refuses it."""
        self._require()
        import json

        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectError, MavlinkMessage

        # the message has no target: 0 = broadcast; the sender ids are MAVSDK's own
        msg = MavlinkMessage(message_name="OBSTACLE_DISTANCE", system_id=0, component_id=0,
                             target_system_id=0, target_component_id=0,
                             fields_json=json.dumps(fields))
        try:
            await self._direct.send_message(msg)
        except MavlinkDirectError as exc:
            raise VehicleError(
                f"OBSTACLE_DISTANCE refused by MAVSDK: {_result_name(exc)}") from None

    async def start_offboard(self) -> None:
        """Request OFFBOARD. Sends a hover setpoint first if none is streaming, and waits until
        the stream is ``min_stream_s`` old (PX4's rule). Raises :class:`VehicleCommandError`."""
        self._require()
        if self._stream_since is None:
            await self.set_velocity_body_flu(0.0, 0.0, 0.0, 0.0)
        assert self._stream_since is not None
        wait = self._stream_since + self.min_stream_s - time.monotonic()
        if wait > 0:
            await asyncio.sleep(wait)
        await self._command("start offboard", self._offboard.start)

    async def stop_offboard(self) -> None:
        """Stop the setpoint stream; MAVSDK also switches PX4 to HOLD."""
        self._require()
        self._stream_since = None
        await self._command("stop offboard", self._offboard.stop)

    async def offboard_active(self) -> bool:
        """True while MAVSDK is streaming offboard setpoints (not the same as 'in OFFBOARD')."""
        self._require()
        return bool(await self._offboard.is_active())

    async def hold(self) -> None:
        """Switch to HOLD (PX4 AUTO.LOITER): brake and hover in place."""
        await self._action_command("hold", "hold")

    async def land(self) -> None:
        """Land where we are (PX4 AUTO.LAND)."""
        await self._action_command("land", "land")

    async def return_to_launch(self) -> None:
        """Return to the home position and land (PX4 AUTO.RTL)."""
        await self._action_command("return to launch", "return_to_launch")

    async def arm(self) -> None:
        """Arm (bench and SITL tools only — the daemon never arms a vehicle)."""
        await self._action_command("arm", "arm")

    async def takeoff(self) -> None:
        """Take off to MIS_TAKEOFF_ALT (bench and SITL tools only)."""
        await self._action_command("takeoff", "takeoff")

    async def close(self) -> None:
        """Stop the background tasks and release MAVSDK (idempotent)."""
        self._closed = True
        tasks, self._tasks = self._tasks, []
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        for q in list(self._subscribers):
            with contextlib.suppress(asyncio.QueueFull):
                q.put_nowait(self._state)  # wake consumers so they see _closed
        if self._mavsdk is not None:
            m, self._mavsdk = self._mavsdk, None
            with contextlib.suppress(Exception):
                m.destroy()
        self._system = self._tel = self._offboard = self._action = self._direct = None

    async def __aenter__(self) -> Vehicle:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # -- internals ------------------------------------------------------------------------------
    def _require(self) -> None:
        if self._closed or self._system is None:
            raise VehicleError("vehicle is not connected (call connect() first)")

    async def _action_command(self, what: str, method: str) -> None:
        self._require()
        await self._command(what, getattr(self._action, method))

    async def _command(self, what: str, fn: Callable[[], Awaitable[Any]]) -> None:
        from mavsdk.asyncio import MavsdkError

        try:
            await asyncio.wait_for(fn(), self.command_timeout_s)
        except asyncio.TimeoutError:
            raise VehicleCommandError(
                f"{what}: no answer from the vehicle within {self.command_timeout_s:g} s",
                "TIMEOUT",
            ) from None
        except MavsdkError as exc:
            name = _result_name(exc)
            raise VehicleCommandError(f"{what} refused by the vehicle: {name}", name) from None
        log.info("vehicle: %s accepted", what)

    def _on_mode(self, mode: Any) -> dict:
        name = getattr(mode, "name", str(mode))
        if self._raw.flight_mode == "OFFBOARD" and name != "OFFBOARD":
            # MAVSDK's watchdog stops its setpoint stream when OFFBOARD is left; the next
            # set_* restarts it, and PX4's 1 s stream rule starts counting again.
            self._stream_since = None
        return {"flight_mode": name}

    @staticmethod
    def _on_pv(pv: Any) -> dict:
        p, v = pv.position, pv.velocity
        return {
            "north_m": float(p.north_m),
            "east_m": float(p.east_m),
            "down_m": float(p.down_m),
            "vn": float(v.north_m_s),
            "ve": float(v.east_m_s),
            "vd": float(v.down_m_s),
        }

    @staticmethod
    def _on_battery(b: Any) -> dict:
        # MAVSDK reports percent (0..100, NaN when the autopilot does not know)
        return {"battery_v": float(b.voltage_v),
                "battery_remaining": float(b.remaining_percent) / 100.0}

    async def _watch(
        self,
        subscribe: Callable[[], AsyncIterator[Any]],
        convert: Callable[[Any], dict],
        publish: bool = True,
    ) -> None:
        while not self._closed:
            try:
                async for value in subscribe():
                    self._last_rx = time.monotonic()
                    fields = convert(value)
                    if publish:
                        self._update(**fields)
                    else:  # high-rate extras ride along with the next published update
                        self._raw = replace(self._raw, **fields)
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("vehicle telemetry stream %s failed; resubscribing", subscribe)
                await asyncio.sleep(0.5)

    async def _watch_connected(self) -> None:
        async for connected in self._system.is_connected_state():
            self._mavsdk_connected = bool(connected)
            if connected:
                self._last_rx = time.monotonic()
            log.log(
                logging.INFO if connected else logging.WARNING,
                "vehicle link %s (MAVSDK heartbeat)",
                "up" if connected else "lost",
            )
            self._update()

    async def _link_watchdog(self) -> None:
        down_since: float | None = None
        while not self._closed:
            await asyncio.sleep(0.2)
            self._update()  # re-evaluates staleness and gives consumers a periodic state
            now = time.monotonic()
            if self._state.connected:
                down_since = None
                continue
            down_since = down_since or now
            if self._url.startswith("serial") and now - down_since > self.reopen_after_s:
                down_since = now
                await self._reopen()

    async def _reopen(self) -> None:
        """Serial only: close and re-open the port (a USB adapter that re-enumerated)."""
        log.warning("vehicle link down for %.0f s: re-opening %s", self.reopen_after_s, self._url)
        with contextlib.suppress(Exception):
            await self._mavsdk.remove_connection(self._conn_handle)
        try:
            self._conn_handle = await self._mavsdk.add_any_connection(self._url)
        except Exception as exc:
            log.warning("re-opening %s failed: %s", self._url, exc)

    def _update(self, **fields: Any) -> None:
        if fields:
            self._raw = replace(self._raw, **fields)
        now = time.monotonic()
        connected = self._mavsdk_connected and now - self._last_rx <= self.link_timeout_s
        if connected != self._state.connected and not connected:
            log.warning("vehicle link lost (no telemetry for %.1f s)", now - self._last_rx)
        self._state = replace(self._raw, connected=connected, t=now)
        for q in self._subscribers:
            if q.full():
                with contextlib.suppress(asyncio.QueueEmpty):
                    q.get_nowait()
            q.put_nowait(self._state)
