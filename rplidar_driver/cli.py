"""The ``rplidar`` command line: info, health, modes, scan, record, replay, emulate.

``rplidar scan --json`` and ``rplidar replay FILE --json`` print one JSON object per
revolution on stdout: ``{"t": <host time s>, "angle_deg": [...], "distance_m": [...],
"quality": [...]}`` with angles in the sensor's own clockwise convention and invalid
samples included with distance 0. Errors print one line on stderr (``rplidar: error: ...``)
and exit with status 2; Ctrl-C / SIGTERM stop the scan and the motor before exiting.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Sequence

import numpy as np

from .errors import RPLidarError

DEFAULT_PORT = "/dev/ttyUSB0"


def _positive(v: str) -> int:
    n = int(v)
    if n <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {v}")
    return n


def _port_args(p: argparse.ArgumentParser, mode: bool = False) -> None:
    p.add_argument("--port", default=DEFAULT_PORT, help=f"serial port (default {DEFAULT_PORT})")
    p.add_argument("--baud", type=int, default=None,
                   help="baud rate (default: auto, probing 115200 then 256000)")
    if mode:
        p.add_argument("--mode", default="typical",
                       help="scan mode name (Standard/Express/Boost/Sensitivity/...) or "
                            "'typical' (default); a missing mode falls back to the typical one")
        p.add_argument("--count", type=_positive, default=None,
                       help="number of revolutions (default: until stopped)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rplidar", description="RPLIDAR A2 tool")
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name, helptext in (("info", "print GET_INFO"), ("health", "print GET_HEALTH"),
                           ("modes", "list the scan modes")):
        p = sub.add_parser(name, help=helptext)
        _port_args(p)
        p.add_argument("--json", action="store_true", help="print JSON")
    p = sub.add_parser("scan", help="print revolutions")
    _port_args(p, mode=True)
    p.add_argument("--json", action="store_true", help="one JSON object per revolution")
    p = sub.add_parser("record", help="record raw bytes to a capture file")
    p.add_argument("file")
    _port_args(p, mode=True)
    p = sub.add_parser("replay", help="decode a capture file")
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="one JSON object per revolution")
    p.add_argument("--realtime", action="store_true", help="replay at the recorded speed")
    p.add_argument("--count", type=_positive, default=None, help="stop after N revolutions")
    p = sub.add_parser("emulate", help="serve a fake A2 on a pseudo-terminal")
    p.add_argument("--personality", default="A2M12", help="A2M8, A2M12 or TEST")
    p.add_argument("--rpm", type=float, default=600.0)
    p.add_argument("--range", default="room",
                   help="'room' (a 4 m x 6 m room) or a constant distance in metres")
    p.add_argument("--bit-flip-rate", type=float, default=0.0)
    p.add_argument("--drop-rate", type=float, default=0.0)
    p.add_argument("--insert-rate", type=float, default=0.0)
    return ap


def _install_sigterm() -> None:
    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, handler)


def _print_json(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def _summary(scan) -> str:
    v = scan.valid
    d = scan.distance_m[v]
    rng = f"{d.min():.3f}..{d.max():.3f} m" if d.size else "no returns"
    return (f"t={scan.timestamp:.3f} mode={scan.mode} samples={len(scan)} valid={int(v.sum())} "
            f"range {rng}")


def _cmd_device(args: argparse.Namespace) -> int:
    from .sync import Lidar

    lidar = Lidar(args.port, baud=args.baud)
    try:
        lidar.connect()
        dev = lidar.device
        if args.cmd == "info":
            out = dict(dev.info.to_dict(), baud=dev.baud)  # type: ignore[union-attr]
        elif args.cmd == "health":
            out = dev.health.to_dict()  # type: ignore[union-attr]
        else:
            out = {"typical_mode": dev.typical_mode_id,
                   "modes": [m.to_dict() for m in dev.modes]}
        if args.json:
            _print_json(out)
        elif args.cmd == "modes":
            for m in out["modes"]:
                star = "*" if m["id"] == out["typical_mode"] else " "
                print(f"{star} {m['id']:2d} {m['name']:<12} {m['sample_rate']:8.0f} sps "
                      f"{m['max_distance_m']:5.1f} m  answer {m['answer_type']}")
        else:
            for k, v in out.items():
                print(f"{k}: {v}")
    finally:
        lidar.close()
    return 0


def _cmd_scan(args: argparse.Namespace, record: bool = False) -> int:
    from .capture import CaptureWriter
    from .sync import Lidar

    lidar = Lidar(args.port, baud=args.baud, mode=args.mode)
    writer = None
    n = 0
    try:
        lidar.connect()
        if record:
            writer = CaptureWriter(args.file, {
                "port": args.port, "baud": lidar.device.baud,
                "device": lidar.info.to_dict() if lidar.info else None,
                "mode": lidar.mode.to_dict() if lidar.mode else None})
            lidar.capture = writer
        for scan in lidar.iter_scans(max_count=args.count):
            n += 1
            if record:
                print(f"\rrecorded {n} revolutions", end="", file=sys.stderr)
            elif args.json:
                _print_json(scan.to_json_dict())
            else:
                print(_summary(scan), flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        lidar.close()
        if writer is not None:
            writer.close()
            print(f"\nwrote {args.file} ({n} revolutions)", file=sys.stderr)
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from .capture import replay_scans

    n = 0
    try:
        for scan in replay_scans(args.file, realtime=args.realtime):
            if args.json:
                _print_json(scan.to_json_dict())
            else:
                print(_summary(scan), flush=True)
            n += 1
            if args.count is not None and n >= args.count:
                break
    except KeyboardInterrupt:
        pass
    return 0


def room_range_fn(width_m: float = 4.0, length_m: float = 6.0):
    """Ranges from the centre of a ``length`` (front-back) × ``width`` room."""

    def fn(angle_cw_deg: np.ndarray, t: float) -> np.ndarray:
        th = np.radians(angle_cw_deg)
        cx, cy = np.abs(np.cos(th)), np.abs(np.sin(th))
        with np.errstate(divide="ignore"):
            return np.minimum(np.where(cx > 1e-9, (length_m / 2) / cx, np.inf),
                              np.where(cy > 1e-9, (width_m / 2) / cy, np.inf))

    return fn


def _cmd_emulate(args: argparse.Namespace) -> int:
    import time

    from .emulator import Emulator, Faults

    if args.range == "room":
        fn = room_range_fn()
    else:
        try:
            dist = float(args.range)
        except ValueError:
            raise RPLidarError(f"--range must be 'room' or a distance in metres, "
                               f"got {args.range!r}") from None
        fn = lambda a, t: np.full_like(a, dist)  # noqa: E731
    faults = Faults(args.bit_flip_rate, args.drop_rate, args.insert_rate)
    emu = Emulator(fn, personality=args.personality, faults=faults, rpm=args.rpm)
    path = emu.start()
    print(path, flush=True)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        emu.stop()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _install_sigterm()
    try:
        if args.cmd in ("info", "health", "modes"):
            return _cmd_device(args)
        if args.cmd == "scan":
            return _cmd_scan(args)
        if args.cmd == "record":
            return _cmd_scan(args, record=True)
        if args.cmd == "replay":
            return _cmd_replay(args)
        return _cmd_emulate(args)
    except RPLidarError as e:
        print(f"rplidar: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
