"""Decode throughput of rplidar_driver per format, vs the PyPI ``rplidar`` 0.9.2 and
``pyrplidar`` 0.1.2 on the same standard-mode stream, plus the CPU cost of a live 16 k
samples/s stream (A2M12 Sensitivity from the emulator, running in another process).

Run: ``python benchmarks/bench_rplidar_decode.py [--samples N] [--live-seconds S]``.
The peers are optional (``pip install -e .[bench]``); missing ones are reported, not fatal.
Targets: >= 2 M samples/s for every format, >= 5x the fastest peer, live < 2 %.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import subprocess
import sys
import time

import numpy as np

from rplidar_driver import encode as E
from rplidar_driver import protocol as P
from rplidar_driver.core import LidarProtocol

CHUNK = 4096


def standard_stream(n: int, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    ang = np.mod(np.arange(n) * (360.0 / 800.0), 360.0)
    start = np.r_[True, ang[1:] < ang[:-1]]
    return E.encode_standard(ang, rng.integers(100, 12000, n), np.full(n, 47), start)


def capsule_stream(at: int, n_samples: int, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    spp = P.SAMPLES_PER_PACKET[at]
    n_caps = n_samples // spp
    per_rev = 1600 // spp
    step = 360 * 64 // per_rev
    out = []
    d_next = rng.integers(100, 12000, spp)
    for i in range(n_caps):
        d = d_next
        d_next = rng.integers(100, 12000, spp)
        s = (i * step) % (360 * 64)
        if at == P.ANS_CAPSULED:
            out.append(E.encode_express(s, d, np.full(spp, 44), i == 0))
        elif at == P.ANS_ULTRA_CAPSULED:
            out.append(E.encode_ultra(s, d, int(d_next[0]), i == 0))
        elif at == P.ANS_DENSE_CAPSULED:
            out.append(E.encode_dense(s, d, i == 0))
        else:
            a = E.deg_to_q14((s / 64.0) + np.arange(spp) * (360.0 / 1600))
            out.append(E.encode_hq(a, d * 4, np.full(spp, 188), np.zeros(spp, bool), i))
    return b"".join(out)


def bench_ours(at: int, stream: bytes, repeat: int = 3) -> tuple[float, int]:
    """Samples/s through the full core (descriptor, decoder, revolution assembly)."""
    best = 0.0
    n = 0
    desc = P.Descriptor(P.PACKET_LEN[at], 1, at).encode()
    for _ in range(repeat):
        proto = LidarProtocol()
        proto.send(P.scan() if at == P.ANS_MEASUREMENT else P.express_scan(2))
        proto.receive_data(desc, 0.0)
        t0 = time.perf_counter()
        for i in range(0, len(stream), CHUNK):
            proto.receive_data(stream[i:i + CHUNK], 1.0)
            proto.events()
        dt = time.perf_counter() - t0
        n = proto.stats.samples
        best = max(best, n / dt)
    return best, n


class FakeSerial:
    """Answers GET_HEALTH and SCAN, then serves the stream; ends with EOFError."""

    def __init__(self, stream: bytes) -> None:
        self._stream = stream
        self._buf = io.BytesIO(b"")
        self.dtr = False

    def write(self, data: bytes) -> int:
        if data[:2] == b"\xa5\x52":
            self._buf = io.BytesIO(P.Descriptor(3, 0, 6).encode() + b"\0\0\0")
        elif data[:2] == b"\xa5\x20":
            self._buf = io.BytesIO(P.Descriptor(5, 1, 0x81).encode() + self._stream)
        return len(data)

    def read(self, n: int = 1) -> bytes:
        b = self._buf.read(n)
        if len(b) < n:
            raise EOFError
        return b

    @property
    def in_waiting(self) -> int:
        return 0

    def inWaiting(self) -> int:
        return 0

    def setDTR(self, v: bool) -> None:
        pass

    def read_all(self) -> bytes:
        return b""

    def close(self) -> None:
        pass


def bench_rplidar_peer(stream: bytes) -> float | None:
    try:
        import logging

        import rplidar
    except ImportError:
        return None
    lid = rplidar.RPLidar.__new__(rplidar.RPLidar)
    lid._serial_port = FakeSerial(stream)
    lid.logger = logging.getLogger("peer")
    lid.motor = False
    for attr, val in (("port", "fake"), ("baudrate", 115200), ("timeout", 1)):
        setattr(lid, attr, val)
    n = 0
    t0 = time.perf_counter()
    try:
        for _ in lid.iter_measurments(max_buf_meas=0):
            n += 1
    except EOFError:
        pass
    return n / (time.perf_counter() - t0)


def bench_pyrplidar_peer(stream: bytes) -> float | None:
    try:
        import contextlib
        import io as _io

        from pyrplidar import PyRPlidar
        from pyrplidar_serial import PyRPlidarSerial
    except ImportError:
        return None
    lid = PyRPlidar()
    lid.lidar_serial = PyRPlidarSerial()
    lid.lidar_serial._serial = FakeSerial(stream)
    n = 0
    with contextlib.redirect_stdout(_io.StringIO()):
        gen = lid.start_scan()
    t0 = time.perf_counter()
    try:
        for _ in gen():
            n += 1
    except EOFError:
        pass
    return n / (time.perf_counter() - t0)


def live_cpu(seconds: float) -> dict[str, float]:
    """CPU share of one core used by the driver on a live A2M12 16 k samples/s stream."""
    from rplidar_driver import AsyncLidar, Lidar

    proc = subprocess.Popen([sys.executable, "-m", "rplidar_driver.cli", "emulate",
                             "--personality", "A2M12"], stdout=subprocess.PIPE, text=True)
    out: dict[str, float] = {}
    try:
        path = proc.stdout.readline().strip()  # type: ignore[union-attr]

        with Lidar(path, baud=256000, mode="Sensitivity") as lidar:
            it = lidar.iter_scans()
            next(it)
            c0, w0, n0 = time.process_time(), time.monotonic(), lidar.stats.samples
            while time.monotonic() - w0 < seconds:
                next(it)
            out["blocking_cpu_pct"] = 100 * (time.process_time() - c0) / (time.monotonic() - w0)
            out["blocking_sps"] = (lidar.stats.samples - n0) / (time.monotonic() - w0)

        async def run() -> None:
            async with AsyncLidar(path, baud=256000, mode="Sensitivity") as lidar:
                agen = lidar.scans()
                await agen.__anext__()
                c0, w0, n0 = time.process_time(), time.monotonic(), lidar.stats.samples
                while time.monotonic() - w0 < seconds:
                    await agen.__anext__()
                out["asyncio_cpu_pct"] = 100 * (time.process_time() - c0) / (time.monotonic() - w0)
                out["asyncio_sps"] = (lidar.stats.samples - n0) / (time.monotonic() - w0)
                await agen.aclose()

        asyncio.run(run())
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=400_000)
    ap.add_argument("--live-seconds", type=float, default=5.0)
    args = ap.parse_args()
    print(f"rplidar_driver decode throughput ({args.samples} samples per format, "
          f"{CHUNK}-byte chunks, full core incl. revolution assembly)")
    names = {P.ANS_MEASUREMENT: "standard 0x81", P.ANS_CAPSULED: "express 0x82",
             P.ANS_HQ: "hq 0x83", P.ANS_ULTRA_CAPSULED: "ultra 0x84",
             P.ANS_DENSE_CAPSULED: "dense 0x85"}
    ours = {}
    std = standard_stream(args.samples)
    for at, name in names.items():
        stream = std if at == P.ANS_MEASUREMENT else capsule_stream(at, args.samples)
        sps, n = bench_ours(at, stream)
        ours[at] = sps
        print(f"  {name:<14} {sps / 1e6:7.2f} M samples/s  ({n} samples)"
              f"  {'OK' if sps >= 2e6 else 'BELOW 2 M/s TARGET'}")
    peer_stream = std[: 5 * min(args.samples, 200_000)]
    print("peers, same standard-mode stream through a fake serial port:")
    peers = {"rplidar 0.9.2": bench_rplidar_peer(peer_stream),
             "pyrplidar 0.1.2": bench_pyrplidar_peer(peer_stream)}
    for k, v in peers.items():
        print(f"  {k:<16} " + ("not installed" if v is None else f"{v / 1e6:7.3f} M samples/s"
                                f"   ours/peer = {ours[P.ANS_MEASUREMENT] / v:6.1f}x"))
    got = [v for v in peers.values() if v]
    if got:
        ratio = ours[P.ANS_MEASUREMENT] / max(got)
        print(f"  vs fastest peer: {ratio:.1f}x  {'OK' if ratio >= 5 else 'BELOW 5x TARGET'}")
    if args.live_seconds > 0:
        print(f"live A2M12 Sensitivity stream ({args.live_seconds:.0f} s each, emulator in "
              "another process):")
        for k, v in live_cpu(args.live_seconds).items():
            unit = "% of one core" if k.endswith("pct") else " samples/s"
            print(f"  {k:<18} {v:9.2f}{unit}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
