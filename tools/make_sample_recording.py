#!/usr/bin/env python3
"""Record the sample LiDAR capture for ``flightd --dry-run``: ``flightd/data/sample.rplcap``.

How: the ``rplidar_driver`` emulator (a fake A2 on a pseudo-terminal) serves ranges from a
few analytic tree trunks (circles) around a sensor that flies forward at 1 m/s with a gentle
weave; the real driver (``rplidar_driver.Lidar``, real pyserial on the pty) reads it and its
:class:`~rplidar_driver.capture.CaptureWriter` records every byte in both directions. So the
file is a genuine RPLCAP session that replays through the real decoder.

Run time equals the recording length (the emulator streams in real time). Keep the output
small (< 1 MB): the default is 12 s in the Express mode (4 k samples/s, 10 Hz).

Usage: ``python tools/make_sample_recording.py [OUT] [--seconds S] [--mode NAME]``
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from rplidar_driver import Lidar  # noqa: E402
from rplidar_driver.capture import CaptureWriter  # noqa: E402
from rplidar_driver.emulator import Emulator  # noqa: E402

# Tree trunks (x forward, y left, radius) in metres, in the frame of the start point.
TREES = np.array([
    (3.0, 1.6, 0.20), (5.5, -1.2, 0.25), (7.0, 2.5, 0.30), (9.0, -0.4, 0.18),
    (11.0, 1.8, 0.22), (12.5, -2.6, 0.35), (14.0, 0.6, 0.20), (16.5, -1.5, 0.25),
    (18.0, 2.2, 0.30), (2.0, -3.0, 0.30), (-2.0, 1.0, 0.25), (20.0, 0.0, 0.28),
    (6.0, 5.0, 0.40), (10.0, -5.5, 0.35), (15.0, 5.5, 0.30), (0.5, 4.5, 0.25),
])
SPEED_M_S = 1.0
MAX_RANGE_M = 12.0


def sensor_pose(t: float) -> tuple[float, float, float]:
    """x, y (m) and heading (rad, CCW) of the sensor at time t: forward with a weave."""
    return SPEED_M_S * t, 0.4 * np.sin(0.5 * t), 0.2 * np.cos(0.5 * t)


def ranges(angle_cw_deg: np.ndarray, t: float) -> np.ndarray:
    """Distance to the nearest trunk along each ray (0 = no return within range)."""
    x, y, yaw = sensor_pose(t)
    theta = yaw + np.radians(-np.asarray(angle_cw_deg, dtype=np.float64))  # CW → world CCW
    dx, dy = np.cos(theta)[:, None], np.sin(theta)[:, None]
    cx, cy, r = TREES[:, 0] - x, TREES[:, 1] - y, TREES[:, 2]
    b = dx * cx + dy * cy  # ray · centre
    c = cx * cx + cy * cy - r * r
    disc = b * b - c
    with np.errstate(invalid="ignore"):
        hit = b - np.sqrt(disc)
    hit = np.where((disc >= 0) & (hit > 0), hit, np.inf)
    d = hit.min(axis=1)
    return np.where(d <= MAX_RANGE_M, d, 0.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default=str(REPO / "flightd" / "data" / "sample.rplcap"))
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--mode", default="Express")
    args = ap.parse_args(argv)
    out = Path(args.out)
    with Emulator(ranges, personality="A2M12", rpm=600.0) as emu:
        header = {"note": "flightd sample: emulated A2M12, analytic tree trunks, sensor moving "
                          "forward at 1 m/s (tools/make_sample_recording.py)"}
        with CaptureWriter(out, header) as cap, Lidar(emu.path, mode=args.mode,
                                                      capture=cap) as lidar:
            t_end = time.monotonic() + args.seconds
            n = 0
            for _scan in lidar.iter_scans():
                n += 1
                if time.monotonic() >= t_end:
                    break
    print(f"wrote {out}: {n} revolutions, {out.stat().st_size} bytes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
