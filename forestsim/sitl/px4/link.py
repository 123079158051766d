"""The virtual PX4 on UDP: a :class:`Px4Model` stepped by a background thread, sending to and
receiving from a MAVLink client the way PX4 SITL does."""

from __future__ import annotations

import math
import select
import socket
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from forestsim.sitl.px4.model import Px4Model, _wrap_pi
from forestsim.sitl.px4.records import ModeChange, Setpoint, Snapshot
from forestsim.sitl.px4.script import PilotStep, parse_script


class VirtualPX4:
    """A :class:`Px4Model` on a UDP socket, run by a background thread at ``physics_hz``.

    ``port``/``host`` is where the client listens (PX4 SITL convention: the vehicle sends to
    127.0.0.1:14540). The other keywords go to :class:`Px4Model`: the start (``yaw_deg``,
    ``ned``), ``params``, ``offboard_min_stream_s`` and the velocity response (``tau_s``,
    ``delay_s``, ``max_acc_m_s2``, ``slow_tau_s``, ``slow_frac``; e.g. ``**PX4_SIH_RESPONSE``).
    Accessors return consistent snapshots; they are safe from any thread.
    """

    def __init__(
        self,
        port: int,
        host: str = "127.0.0.1",
        *,
        script: str | Iterable[PilotStep] = (),
        physics_hz: float = 50.0,
        sysid: int = 1,
        compid: int = 1,
        clock: Callable[[], float] = time.monotonic,
        **model: Any,
    ) -> None:
        if not 0 < int(port) < 65536:
            raise ValueError(f"port must be 1..65535, got {port}")
        steps = parse_script(script) if isinstance(script, str) else list(script)
        self.target = (host, int(port))
        self.clock = clock
        self.physics_hz = float(physics_hz)
        self.model = Px4Model(now=clock(), script=steps, **model)
        self._mav_out = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._mav_in = mavlink.MAVLink(None)
        self._mav_in.robust_parsing = True
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self.sent_count = 0

    # lifecycle
    def start(self) -> VirtualPX4:
        """Open the socket and start the vehicle thread (the pilot script's clock starts now)."""
        if self._thread is not None:
            return self
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("0.0.0.0", 0))
        self._sock.setblocking(False)
        with self._lock:
            now = self.clock()
            self.model.t_start = self.model.t = self.model._t_phys = now
            self.model.events["start"] = now
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="virtual-px4", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close the socket (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> VirtualPX4:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def local_port(self) -> int:
        """The vehicle's own UDP port (where the client's replies arrive)."""
        return self._sock.getsockname()[1] if self._sock else 0

    # accessors
    def snapshot(self) -> Snapshot:
        with self._lock:
            return self.model.snapshot()

    def pose(self) -> tuple[float, float, float, float]:
        """(north, east, down, yaw_deg) in local NED; yaw clockwise from north."""
        s = self.snapshot()
        return s.north, s.east, s.down, s.yaw_deg

    def velocity(self) -> tuple[float, float, float]:
        s = self.snapshot()
        return s.vn, s.ve, s.vd

    @property
    def mode(self) -> str:
        return self.snapshot().mode

    @property
    def armed(self) -> bool:
        return self.snapshot().armed

    @property
    def in_air(self) -> bool:
        return self.snapshot().in_air

    def setpoints(self, since: float | None = None) -> list[Setpoint]:
        """Received setpoints (receive-time stamped), optionally only those after ``since``."""
        with self._lock:
            sps = list(self.model.setpoints)
        return sps if since is None else [s for s in sps if s.t > since]

    def mode_log(self) -> list[ModeChange]:
        with self._lock:
            return list(self.model.mode_log)

    def statustexts(self) -> list[tuple[float, str]]:
        with self._lock:
            return list(self.model.statustexts)

    def obstacle_distances(self, since: float | None = None) -> list[tuple[float, Any]]:
        """Received OBSTACLE_DISTANCE messages (pymavlink-decoded, receive-time stamped)."""
        with self._lock:
            msgs = list(self.model.obstacle_distances)
        return msgs if since is None else [m for m in msgs if m[0] > since]

    def received_counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self.model.received)

    # control
    def pilot(self, action: str, arg: str | None = None) -> str:
        """Do a pilot action now (same actions as the script)."""
        with self._lock:
            return self.model.pilot(action, arg)

    def run_script(self, script: str | Iterable[PilotStep]) -> None:
        """Replace the pilot script and start it now (its ``start`` anchor is now; events
        already seen — armed, airborne, offboard — keep their times)."""
        steps = parse_script(script) if isinstance(script, str) else list(script)
        with self._lock:
            m = self.model
            m.script = steps
            m._done_steps = set()
            m.events["start"] = self.clock()

    def set_link(self, up: bool) -> None:
        """Drop (False) or restore (True) the MAVLink link in both directions."""
        with self._lock:
            self.model.link_up = bool(up)

    def set_param(self, name: str, value: float) -> None:
        with self._lock:
            if name not in self.model.params:
                raise ValueError(f"unknown parameter {name!r}")
            self.model.params[name] = float(value)

    def set_pose(self, north: float, east: float, down: float, yaw_deg: float | None = None):
        """Teleport (for SITL resets); velocities are zeroed."""
        with self._lock:
            m = self.model
            m.n, m.e, m.d = float(north), float(east), float(down)
            m.vn = m.ve = m.vd = 0.0
            if yaw_deg is not None:
                m.yaw = _wrap_pi(math.radians(yaw_deg))

    # the thread
    def _send(self, msgs: list) -> None:
        if not msgs or self._sock is None:
            return
        for msg in msgs:
            try:
                self._sock.sendto(msg.pack(self._mav_out), self.target)
                self.sent_count += 1
            except OSError:
                pass  # nobody listening yet (ECONNREFUSED on loopback) — like a radio link

    def _run(self) -> None:
        period = 1.0 / self.physics_hz
        next_tick = self.clock()
        sock = self._sock
        assert sock is not None
        while not self._stop.is_set():
            timeout = max(0.0, next_tick - self.clock())
            try:
                ready, _, _ = select.select([sock], [], [], timeout)
            except (OSError, ValueError):
                break
            if ready:
                self._receive(sock)
            now = self.clock()
            if now >= next_tick:
                next_tick = max(next_tick + period, now - period)
                with self._lock:
                    self.model.step(now)
                    msgs = self.model.due_messages(now)
                    up = self.model.link_up
                if up:
                    self._send(msgs)

    def _receive(self, sock: socket.socket) -> None:
        for _ in range(64):
            try:
                data, _addr = sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            now = self.clock()
            with self._lock:
                if not self.model.link_up:
                    continue
                try:
                    msgs = self._mav_in.parse_buffer(data) or []
                except mavlink.MAVError:
                    continue
                replies: list = []
                for m in msgs:
                    if m.get_type() == "BAD_DATA":
                        continue
                    replies.extend(self.model.handle(m, now))
                replies.extend(self.model._out)
                self.model._out = []
            self._send(replies)
