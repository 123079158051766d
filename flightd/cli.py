"""``flightd`` — the onboard daemon's command line.

::

    flightd --config /etc/flightd/flightd.yaml          # fly (systemd runs this)
    flightd --dry-run                                    # replay the shipped sample, no vehicle
    flightd --bridge                                     # only LiDAR → PX4 collision prevention
    flightd --dry-run --replay flight.bag --json         # a ROS bag / MCAP / RPLCAP capture
    flightd --dry-run --set vehicle.max_speed_m_s=0.5    # any config key, parsed as YAML
    flightd --dry-run --record flights/                  # and write its flight log there
    flightd --dry-run --replay flights/flight-….mcap     # replay a flight log's LiDAR
    flightd report flight.mcap [--out flight.html]       # a flight log as one HTML page

User-facing errors never print a traceback: one line on stderr, exit status 2 for config
and input errors (bad YAML, unknown key, policy contract mismatch, unreadable recording),
1 for run-time failures (vehicle unreachable), 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from flightd import __version__

EXIT_OK, EXIT_RUNTIME, EXIT_USAGE, EXIT_INTERRUPT = 0, 1, 2, 130


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="flightd",
        description="Onboard daemon: RPLIDAR → perception → ONNX policy → safety → PX4 (MAVSDK).")
    ap.add_argument("--config", "-c", type=Path, help="YAML config (default: built-in defaults; "
                    "see examples/flightd.example.yaml)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key, e.g. --set vehicle.max_speed_m_s=0.5 "
                         "(repeatable; the value is parsed as YAML)")
    ap.add_argument("--dry-run", action="store_true",
                    help="never command a vehicle: replay a recording through the policy and the "
                         "supervisor against a simulated drone whose pilot engages OFFBOARD")
    ap.add_argument("--bridge", action="store_true",
                    help="collision prevention only: send the LiDAR to PX4 as OBSTACLE_DISTANCE "
                         "and publish telemetry; no policy, never commands the vehicle")
    ap.add_argument("--replay", type=Path, metavar="FILE",
                    help="dry-run recording: RPLCAP capture, flightd flight log, ROS 1/2 bag or "
                         "MCAP (default: the sample shipped in the package)")
    ap.add_argument("--topic", help="LaserScan topic in a bag (default: the only one)")
    ap.add_argument("--speed", type=float, default=1.0,
                    help="dry-run replay speed factor; 0 = as fast as possible (default 1)")
    ap.add_argument("--max-revolutions", type=int, metavar="N", help="stop after N revolutions")
    ap.add_argument("--record", nargs="?", const="", metavar="DIR",
                    help="write a flight log (MCAP) into DIR (default: recorder.dir); real runs "
                         "record whenever recorder.enabled, a dry-run only with --record")
    ap.add_argument("--json", action="store_true",
                    help="make the last line of stdout a JSON summary")
    ap.add_argument("--quiet", "-q", action="store_true", help="no live status line")
    # shorthands for the most used keys (they win over --set and the file)
    ap.add_argument("--url", help="vehicle.url, e.g. udpin://0.0.0.0:14540")
    ap.add_argument("--engagement", choices=["pilot", "auto"], help="vehicle.engagement")
    ap.add_argument("--policy", help="policy.path (ONNX file)")
    ap.add_argument("--lidar-port", help="lidar.port")
    tel = ap.add_mutually_exclusive_group()
    tel.add_argument("--telemetry", dest="telemetry", action="store_true", default=None,
                     help="publish Zenoh telemetry (default: config; off in dry-run)")
    tel.add_argument("--no-telemetry", dest="telemetry", action="store_false")
    ap.add_argument("--log-level", default=os.environ.get("FLIGHTD_LOG_LEVEL", "WARNING"),
                    choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    ap.add_argument("--version", action="version", version=f"flightd {__version__}")
    return ap


def _overrides(args: argparse.Namespace) -> dict[str, str]:
    from flightd.config import ConfigError
    from flightd.overrides import OverrideError, parse

    try:
        out = parse(args.overrides)
    except OverrideError as e:
        raise ConfigError(str(e), source="command line") from None
    for key, value in (("vehicle.url", args.url), ("vehicle.engagement", args.engagement),
                       ("policy.path", args.policy), ("lidar.port", args.lidar_port),
                       ("telemetry.enabled", args.telemetry)):
        if value is not None:
            out[key] = json.dumps(value)  # JSON is YAML: strings stay strings, true stays true
    return out


def _fail(msg: str, code: int) -> int:
    print(f"flightd: {msg}", file=sys.stderr)
    return code


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["report"]:  # `flightd report FLIGHT.mcap`: a flight log → an HTML page
        from flightd.report import main as report_main
        return report_main(argv[1:])
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from flightd.config import ConfigError, load_config

    if args.speed < 0:
        return _fail(f"--speed must be >= 0, got {args.speed}", EXIT_USAGE)
    if args.max_revolutions is not None and args.max_revolutions < 1:
        return _fail("--max-revolutions must be >= 1", EXIT_USAGE)
    if (args.replay or args.topic) and not args.dry_run:
        return _fail("--replay and --topic need --dry-run (a replay never flies)", EXIT_USAGE)
    if args.bridge and (args.dry_run or args.policy or args.engagement):
        return _fail("--bridge flies no policy: it takes no --dry-run, --policy or --engagement",
                     EXIT_USAGE)
    try:
        cfg = load_config(args.config, overrides=_overrides(args))
    except ConfigError as e:
        return _fail(f"config error: {e}", EXIT_USAGE)
    if args.bridge and not cfg.collision_prevention.enabled:
        return _fail("--bridge sends only OBSTACLE_DISTANCE, but collision_prevention.enabled "
                     "is false", EXIT_USAGE)

    from flightd.app import AppError, Daemon, RunOptions
    from flightd.policy import PolicyError
    from flightd.replay import ReplayError

    opts = RunOptions(dry_run=args.dry_run, replay=args.replay, topic=args.topic,
                      speed=args.speed, telemetry=args.telemetry,
                      max_revolutions=args.max_revolutions, bridge=args.bridge,
                      record=args.record,
                      status=None if args.quiet else sys.stderr)
    import asyncio

    try:
        daemon = Daemon(cfg, opts)
        summary = asyncio.run(daemon.run())
    except (PolicyError, ReplayError) as e:
        return _fail(str(e), EXIT_USAGE)
    except AppError as e:
        return _fail(str(e), EXIT_RUNTIME)
    except KeyboardInterrupt:  # before the daemon's own handler was installed
        return _fail("interrupted (Ctrl-C) while starting up", EXIT_INTERRUPT)
    except Exception as e:  # last resort: still one line, with the type for bug reports
        if args.log_level == "DEBUG":
            raise
        return _fail(f"internal error: {type(e).__name__}: {e} (run with --log-level DEBUG "
                     "for the traceback)", EXIT_RUNTIME)

    s = summary
    logs = (f"; flight log {', '.join(s.flight_logs)}"
            + (f" ({s.recorder_dropped} messages dropped)" if s.recorder_dropped else "")
            if s.flight_logs else "")
    if args.bridge:
        print(f"flightd bridge summary: {s.revolutions} revolutions, {s.obstacle_messages} "
              f"OBSTACLE_DISTANCE messages, {s.commands} setpoints, {s.requests} mode "
              f"requests{logs}")
        if args.json:
            print(json.dumps(s.as_json_dict()))
        sys.stdout.flush()
        return EXIT_INTERRUPT if s.interrupted else EXIT_OK
    print(f"flightd {'dry-run ' if args.dry_run else ''}summary: {s.revolutions} revolutions, "
          f"{s.commands} setpoints ({s.policy_commands} from the policy), {s.requests} mode "
          f"requests, {s.safety_events} safety events, final state {s.final_state}{logs}")
    print(f"  latency revolution → setpoint: p50 {s.latency_ms_p50:.2f} ms, "
          f"p99 {s.latency_ms_p99:.2f} ms; inference p50 {s.inference_ms_p50:.2f} ms; "
          f"distance flown {s.distance_m:.1f} m")
    for e in s.events:
        print(f"  event t+{e['t'] - (s.events[0]['t']):6.2f} s  {e['kind']:<16} "
              f"{e['from']} → {e['to']}: {e['reason']}")
    comparison = {}
    if args.dry_run and args.replay and args.policy and not s.interrupted:
        from flightd.compare import CompareError, compare_replay  # a flight log: open loop

        try:
            comparison = compare_replay(args.replay, cfg.policy.resolved_path, sys.stdout,
                                        max_revolutions=args.max_revolutions)
        except CompareError as e:
            return _fail(str(e), EXIT_USAGE)
    if args.json:
        print(json.dumps(s.as_json_dict() | comparison))
    sys.stdout.flush()
    if s.interrupted:
        return _fail("interrupted (Ctrl-C); the summary above is of what ran", EXIT_INTERRUPT)
    return EXIT_OK


if __name__ == "__main__":
    raise SystemExit(main())
