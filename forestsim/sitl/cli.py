"""``forestsim sitl ...``: software-in-the-loop forest flights with the real daemon.

::

    forestsim sitl demo                       # fly the shipped policy through forest 0/0
    forestsim sitl demo --seed 3 --json       # last stdout line: the verdict as JSON
    forestsim sitl demo --render flight.png   # and a picture of the path
    forestsim sitl world --engagement auto --write-config f.yaml   # then: flightd -c f.yaml
    forestsim sitl demo --px4 real            # PX4 SITL itself ($PX4_SITL_DIR or --px4-dir)

``forestsim.cli`` calls :func:`add_sitl_parser` to add these subcommands.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from pathlib import Path

#: Where ``--telemetry`` makes flightd listen (loopback only), for flightd-monitor --connect.
TELEMETRY_LISTEN = "tcp/127.0.0.1:7447"

_PERSONALITIES = ("A2M8", "A2M12")


def _options(a: argparse.Namespace):
    from forestsim.sitl.world import SitlOptions

    policy = a.policy or str(_shipped_policy())
    world = _world_config(policy)
    return SitlOptions(seed=a.seed, episode=a.episode, goal_m=a.goal, world=world,
                       personality=a.personality, noise_std_m=a.noise, port=a.port,
                       max_time_s=a.max_time, px4=a.px4, px4_dir=a.px4_dir, ekf2=a.ekf2)


def _shipped_policy() -> Path:
    from flightd.config import SHIPPED_POLICY

    return SHIPPED_POLICY


def _world_config(policy: str):
    """The forest the policy was trained for (its ONNX metadata), like ``forestsim evaluate``."""
    from forestsim.runs import world_for

    return world_for(policy, [], False)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="evaluation seed (forestsim evaluate's)")
    p.add_argument("--episode", type=int, default=0, help="forest number within the seed")
    p.add_argument("--goal", type=float, default=15.0, help="goal distance along x, m")
    p.add_argument("--personality", choices=_PERSONALITIES, default="A2M8",
                   help="virtual RPLIDAR model (A2M8: 115200 baud, A2M12: 256000 baud)")
    p.add_argument("--noise", type=float, default=0.0, help="LiDAR range noise std, m")
    p.add_argument("--port", type=int, default=0,
                   help="UDP port flightd listens on (udpin://); 0 = a free one")
    p.add_argument("--max-time", type=float, default=90.0,
                   help="flight time after engagement before 'timeout', s")
    p.add_argument("--policy", help="ONNX policy for flightd (default: the shipped one)")
    p.add_argument("--px4", choices=["virtual", "real"], default="virtual",
                   help="the vehicle: our virtual PX4, or PX4 SITL itself (SIH quadrotor)")
    p.add_argument("--px4-dir", metavar="DIR",
                   help="real PX4: the build directory holding bin/px4 and etc/ "
                        "(default: $PX4_SITL_DIR)")
    p.add_argument("--ekf2", choices=["matched", "stock"], default="matched",
                   help="real PX4: EKF2 inertial noise matched to SIH's sensors, or PX4's stock")


def cmd_demo(a: argparse.Namespace) -> int:
    from forestsim.sitl.demo import fly
    from forestsim.sitl.pilot import PilotPlan

    opts = _options(a)
    plan = PilotPlan(engagement=a.engagement, takeoff_alt_m=opts.takeoff_alt_m)
    config: dict[str, dict] = {}
    if a.policy:
        config["policy"] = {"path": str(Path(a.policy).resolve())}
    if a.flight_log:  # flightd records every real run; here into a directory the user keeps
        config["recorder"] = {"dir": str(Path(a.flight_log).resolve())}
    before = set(Path(a.flight_log).glob("flight-*.mcap")) if a.flight_log else set()
    last = [0.0]

    def progress(st: dict) -> None:
        if a.json or st["t"] - last[0] < 1.0:
            return
        last[0] = st["t"]
        print(f"t {st['t']:5.1f} s | {st['mode']:<8} | x {st['x']:5.1f} m  y {st['y']:+5.1f} m "
              f"alt {st['altitude']:4.1f} m | clearance {st['min_clearance_m']:5.2f} m",
              flush=True)

    if not a.json:
        print(f"SITL: forest {a.seed}/{a.episode}, goal {a.goal:g} m, {a.personality}, "
              f"engagement {a.engagement}; starting flightd ...", flush=True)
    rep = fly(opts, plan, telemetry=TELEMETRY_LISTEN if a.telemetry else False,
              progress=progress, render=a.render, config=config or None,
              timeout_s=a.max_time + 60.0)
    r = rep.result
    if not a.json:
        print(f"outcome: {r['outcome']} ({rep.reason}); {r['distance_m']:.1f} m in "
              f"{r['time_s']:.1f} s, min clearance {r['min_clearance_m']} m, engaged "
              f"{r['engaged_s']:.1f} s")
        if rep.latency_ms:
            import numpy as np

            print(f"scan → setpoint at the vehicle: p50 {np.percentile(rep.latency_ms, 50):.1f}"
                  f" ms, p99 {np.percentile(rep.latency_ms, 99):.1f} ms "
                  f"({len(rep.latency_ms)} decisions)")
        for e in rep.daemon_events:
            print(f"  flightd: {e['from']} → {e['to']} ({e['kind']}): {e['reason']}")
        if a.render:
            print(f"path: {a.render}")
        if a.flight_log:
            for f in sorted(set(Path(a.flight_log).glob("flight-*.mcap")) - before):
                print(f"flight log: {f}")
    print(json.dumps(r))
    return 0


def cmd_world(a: argparse.Namespace) -> int:
    """Run only the world and print how to connect flightd; control port for scripts."""
    import signal
    import socket

    from forestsim.sitl.pilot import PilotPlan
    from forestsim.sitl.world import SitlWorld, serve_control

    opts = _options(a)
    plan = PilotPlan(engagement=a.engagement, takeoff_alt_m=opts.takeoff_alt_m)
    world = SitlWorld(opts)
    stop = threading.Event()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", a.control_port))
    try:
        world.start()
        if a.write_config:
            world.write_flightd_config(a.write_config, a.engagement)
        if not a.no_pilot:
            world.vehicle.run_script(a.script or plan.script())
        info = {"event": "ready", **world.describe(), "control_port": sock.getsockname()[1],
                "flightd_config": a.write_config}
        print(json.dumps(info), flush=True)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        server = threading.Thread(target=serve_control, args=(world, sock, stop), daemon=True)
        server.start()
        while not stop.wait(0.5):
            pass
    finally:
        world.stop()
        sock.close()
    print(json.dumps({"event": "stopped", **world.result()}), flush=True)
    return 0


def add_sitl_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``forestsim sitl {demo,world}`` to forestsim's subcommands."""
    s = sub.add_parser("sitl", help="software-in-the-loop flights with the real flightd")
    ss = s.add_subparsers(dest="sitl_cmd", required=True)

    d = ss.add_parser("demo", help="fly the shipped policy with flightd through a virtual forest")
    _common(d)
    d.add_argument("--engagement", choices=["pilot", "auto"], default="pilot",
                   help="pilot: the scripted pilot flips to OFFBOARD; auto: flightd requests it")
    d.add_argument("--json", action="store_true", help="only the verdict, as one JSON line")
    d.add_argument("--render", metavar="FILE.png", help="draw the flight path")
    d.add_argument("--flight-log", metavar="DIR",
                   help="keep flightd's flight log (MCAP) in DIR (see flightd report)")
    d.add_argument("--telemetry", action="store_true",
                   help="let flightd publish Zenoh telemetry on "
                   f"{TELEMETRY_LISTEN} (watch with flightd-monitor --connect)")
    d.set_defaults(func=_guard(cmd_demo))

    w = ss.add_parser("world", help="run the world only (virtual PX4 + RPLIDAR); prints a "
                                    "ready line with the pty, the UDP port and a control port")
    _common(w)
    w.add_argument("--engagement", choices=["pilot", "auto"], default="pilot",
                   help="pilot: the scripted pilot flips to OFFBOARD soon after lift-off, "
                        "accepted only if flightd streams by then; auto: flightd requests it")
    w.add_argument("--script", help="pilot script instead of the standard one, e.g. "
                                    "'arm@0.5,takeoff:2.5@1,offboard@airborne+3'")
    w.add_argument("--no-pilot", action="store_true", help="no scripted pilot at all")
    w.add_argument("--control-port", type=int, default=0, help="JSON/UDP control port")
    w.add_argument("--write-config", metavar="FILE.yaml",
                   help="write a flightd config for this world")
    w.set_defaults(func=_guard(cmd_world))


def _guard(fn):
    """User errors (bad seed, missing policy, no pty) → one line and status 2."""

    def run(a: argparse.Namespace) -> int:
        from rplidar_driver.errors import RPLidarError

        if a.goal <= 0 or a.max_time <= 0:
            print("forestsim sitl: error: --goal and --max-time must be positive",
                  file=sys.stderr)
            return 2
        if a.policy and not Path(a.policy).exists():
            print(f"forestsim sitl: error: policy file not found: {a.policy}", file=sys.stderr)
            return 2
        if a.px4 == "real":
            from forestsim.sitl.real_px4 import Px4SitlError, find_px4

            try:
                find_px4(a.px4_dir)
            except Px4SitlError as e:
                print(f"forestsim sitl: error: {e}", file=sys.stderr)
                return 2
        try:
            return fn(a)
        except (ValueError, RPLidarError, TimeoutError, RuntimeError) as e:
            print(f"forestsim sitl: error: {e}", file=sys.stderr)
            return 2 if isinstance(e, ValueError) else 1

    return run
