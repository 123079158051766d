"""The virtual PX4 as a process of its own: ``python -m forestsim.sitl.px4``, its JSON control
port (:class:`Px4Control`), and :class:`Px4Process`, which starts one and waits for it."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import select
import signal
import socket
import sys
import threading
import time
from dataclasses import asdict

from flightd.overrides import OverrideError, parse_value, split
from forestsim.sitl.px4.link import VirtualPX4
from forestsim.sitl.px4.model import PX4_SIH_RESPONSE, PX4_SIH_STOCK_RESPONSE

#: The velocity response's parameters → (command-line flag, help); their defaults are Px4Model's.
_RESPONSE_FLAGS: dict[str, tuple[str, str]] = {
    "tau_s": ("--tau", "velocity lag time constant, s"),
    "delay_s": ("--delay", "velocity response delay, s"),
    "max_acc_m_s2": ("--max-acc", "horizontal acceleration limit, m/s² (0: none)"),
    "slow_tau_s": ("--slow-tau", "slow part of the horizontal lag, s (0: none)"),
    "slow_frac": ("--slow-frac", "fraction of the response that is slow"),
}


class Px4Control:
    """Client of a ``python -m forestsim.sitl.px4`` process's control port.

    Requests are JSON datagrams; every call returns the decoded JSON reply or raises
    ``TimeoutError``/``RuntimeError`` naming the problem.
    """

    def __init__(self, port: int, host: str = "127.0.0.1", timeout_s: float = 2.0) -> None:
        self.addr = (host, int(port))
        self.timeout_s = timeout_s
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.settimeout(timeout_s)
        self._seq = 0

    def call(self, cmd: str, **kw: object) -> dict:
        self._seq += 1
        req = {"cmd": cmd, "id": self._seq, **kw}
        self._sock.sendto(json.dumps(req).encode(), self.addr)
        deadline = time.monotonic() + self.timeout_s
        while True:
            self._sock.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                data, _ = self._sock.recvfrom(1 << 20)
            except TimeoutError:
                raise TimeoutError(
                    f"virtual PX4 control port {self.addr} did not answer {cmd!r}"
                ) from None
            reply = json.loads(data)
            if reply.get("id") != self._seq:
                continue  # a late answer to an earlier, timed-out request
            if "error" in reply:
                raise RuntimeError(f"virtual PX4 refused {cmd!r}: {reply['error']}")
            return reply

    def snapshot(self) -> dict:
        return self.call("snapshot")["snapshot"]

    def pilot(self, action: str, arg: str | None = None) -> str:
        return self.call("pilot", action=action, arg=arg)["result"]

    def set_link(self, up: bool) -> None:
        self.call("link", up=up)

    def set_param(self, name: str, value: float) -> None:
        self.call("param", name=name, value=value)

    def setpoints(self, since: float | None = None, limit: int = 1000) -> dict:
        """``{"count": total, "now": vehicle clock, "setpoints": [last <= limit as dicts]}``."""
        return self.call("setpoints", since=since, limit=limit)

    def modes(self) -> list[dict]:
        return self.call("modes")["modes"]

    def close(self) -> None:
        self._sock.close()


class Px4Process:
    """A ``python -m forestsim.sitl.px4`` child process (for tests and the SITL runner).

    ``Px4Process(port, script=...)`` starts it and waits for its ``ready`` line; ``.control``
    is a :class:`Px4Control`; :meth:`stop` (also on context exit) terminates and reaps it.
    ``response`` is the velocity response, as for :class:`VirtualPX4`.
    """

    def __init__(
        self,
        port: int,
        *,
        script: str = "",
        params: dict[str, float] | None = None,
        yaw_deg: float = 0.0,
        startup_timeout_s: float = 15.0,
        python: str = sys.executable,
        **response: float,
    ) -> None:
        import subprocess

        cmd = [
            python,
            "-m",
            "forestsim.sitl.px4",
            "--port",
            str(port),
            "--control-port",
            "0",
            "--yaw-deg",
            repr(float(yaw_deg)),
        ]
        for name, value in response.items():
            if name not in _RESPONSE_FLAGS:
                known = ", ".join(_RESPONSE_FLAGS)
                raise TypeError(f"unknown response parameter {name!r} (known: {known})")
            cmd += [_RESPONSE_FLAGS[name][0], repr(float(value))]
        if script:
            cmd += ["--script", script]
        for k, v in (params or {}).items():
            cmd += ["--param", f"{k}={float(v)!r}"]
        self.port = int(port)
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ready: dict = {}
        result: list[str] = []
        reader = threading.Thread(
            target=lambda: result.append(self.proc.stdout.readline()), daemon=True
        )
        reader.start()
        reader.join(startup_timeout_s)
        if result and result[0].strip():
            with contextlib.suppress(json.JSONDecodeError):
                ready = json.loads(result[0])
        if ready.get("event") != "ready":
            err = ""
            self.stop()
            with contextlib.suppress(Exception):
                err = self.proc.stderr.read()[-2000:]
            raise RuntimeError(f"virtual PX4 process did not start: {err or result!r}")
        self.control = Px4Control(int(ready["control_port"]))

    def stop(self) -> int | None:
        """Terminate (SIGTERM, then SIGKILL after 3 s) and reap; returns the exit code."""
        import subprocess

        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(3.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(3.0)
        if hasattr(self, "control"):
            self.control.close()
        for f in (self.proc.stdout, self.proc.stderr):
            with contextlib.suppress(Exception):
                f.close()
        return self.proc.returncode

    def __enter__(self) -> Px4Process:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _serve_control(vehicle: VirtualPX4, sock: socket.socket, stop: threading.Event) -> None:
    while not stop.is_set():
        try:
            ready, _, _ = select.select([sock], [], [], 0.2)
        except (OSError, ValueError):
            return
        if not ready:
            continue
        try:
            data, addr = sock.recvfrom(65536)
        except OSError:
            continue
        try:
            req = json.loads(data)
            reply = {"id": req.get("id"), **_control_reply(vehicle, req, stop)}
        except Exception as exc:  # a bad request must not kill the vehicle
            reply = {"id": None, "error": f"{type(exc).__name__}: {exc}"}
            with contextlib.suppress(Exception):
                reply["id"] = json.loads(data).get("id")
        with contextlib.suppress(OSError):
            sock.sendto(json.dumps(reply).encode(), addr)


def _control_reply(vehicle: VirtualPX4, req: dict, stop: threading.Event) -> dict:
    cmd = req.get("cmd")
    if cmd == "snapshot":
        return {"snapshot": asdict(vehicle.snapshot())}
    if cmd == "pilot":
        return {"result": vehicle.pilot(str(req["action"]), req.get("arg"))}
    if cmd == "link":
        vehicle.set_link(bool(req["up"]))
        return {"result": "ok"}
    if cmd == "param":
        vehicle.set_param(str(req["name"]), float(req["value"]))
        return {"result": "ok"}
    if cmd == "setpoints":
        sps = vehicle.setpoints(req.get("since"))
        limit = int(req.get("limit", 1000))
        return {
            "count": vehicle.snapshot().setpoint_count,
            "now": vehicle.clock(),
            "matched": len(sps),
            "setpoints": [asdict(s) for s in sps[-limit:]] if limit > 0 else [],
        }
    if cmd == "modes":
        return {"modes": [asdict(m) for m in vehicle.mode_log()]}
    if cmd == "statustexts":
        return {"statustexts": vehicle.statustexts()}
    if cmd == "received":
        return {"received": vehicle.received_counts()}
    if cmd == "stop":
        stop.set()
        return {"result": "stopping"}
    return {"error": f"unknown command {cmd!r}"}


def main(argv: list[str] | None = None) -> int:
    """``python -m forestsim.sitl.px4``: run a virtual PX4 until SIGINT/SIGTERM or --duration."""
    ap = argparse.ArgumentParser(
        prog="python -m forestsim.sitl.px4", description="A virtual PX4 multicopter (MAVLink/UDP)."
    )
    ap.add_argument("--port", type=int, default=14540, help="UDP port the client listens on")
    ap.add_argument("--host", default="127.0.0.1", help="host the client listens on")
    ap.add_argument("--script", default="", help='pilot script, e.g. "arm@0.5,takeoff@1"')
    ap.add_argument(
        "--control-port",
        type=int,
        default=None,
        help="JSON control port on 127.0.0.1 (0 = pick a free one)",
    )
    ap.add_argument("--yaw-deg", type=float, default=0.0, help="initial heading, CW from north")
    ap.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set a PX4 parameter (repeatable)",
    )
    for flag, help_text in _RESPONSE_FLAGS.values():
        ap.add_argument(flag, type=float, default=None, help=help_text)
    ap.add_argument(
        "--response",
        choices=("sih", "sih-stock"),
        default=None,
        help="PX4 SITL SIH's fitted response (PX4_SIH_RESPONSE / PX4_SIH_STOCK_RESPONSE) "
        "instead of the above",
    )
    ap.add_argument("--duration", type=float, default=0.0, help="exit after this many s (0 = run)")
    args = ap.parse_args(argv)
    params: dict[str, float] = {}
    for item in args.param:
        try:
            name, raw = split(item, flag="--param")
            value = parse_value(raw)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise OverrideError(item)
        except OverrideError:
            print(f"error: --param {item!r}: expected NAME=NUMBER", file=sys.stderr)
            return 2
        params[name] = float(value)
    try:
        vehicle = VirtualPX4(
            args.port,
            args.host,
            script=args.script,
            yaw_deg=args.yaw_deg,
            params=params,
            **(
                {"sih": PX4_SIH_RESPONSE, "sih-stock": PX4_SIH_STOCK_RESPONSE}[args.response]
                if args.response
                else {
                    name: value
                    for name, (flag, _) in _RESPONSE_FLAGS.items()
                    if (value := getattr(args, flag[2:].replace("-", "_"))) is not None
                }
            ),
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    ctl_sock = None
    ctl_thread = None
    vehicle.start()
    try:
        if args.control_port is not None:
            ctl_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            ctl_sock.bind(("127.0.0.1", args.control_port))
            ctl_thread = threading.Thread(
                target=_serve_control, args=(vehicle, ctl_sock, stop), daemon=True
            )
            ctl_thread.start()
        print(
            json.dumps(
                {
                    "event": "ready",
                    "port": args.port,
                    "local_port": vehicle.local_port,
                    "control_port": ctl_sock.getsockname()[1] if ctl_sock else None,
                }
            ),
            flush=True,
        )
        deadline = time.monotonic() + args.duration if args.duration > 0 else math.inf
        while not stop.is_set() and time.monotonic() < deadline:
            stop.wait(0.2)
    finally:
        stop.set()
        vehicle.stop()
        if ctl_thread is not None:
            ctl_thread.join(timeout=1.0)
        if ctl_sock is not None:
            ctl_sock.close()
    return 0
