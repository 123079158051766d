"""Real pyserial (blocking and asyncio) on a pty against the emulator: every mode of both
personalities, baud probing, fault injection, stalls (watchdog) and unplug/replug."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from rplidar_driver import AsyncLidar, Lidar, Scan
from rplidar_driver import protocol as P
from rplidar_driver.decode import DECODERS
from rplidar_driver.emulator import Emulator, EmulatorError, Faults
from rplidar_driver.errors import LidarDisconnected, LidarNotResponding, RPLidarError


def wall(angle_cw_deg: np.ndarray, t: float) -> np.ndarray:
    """A room-ish range function: 2..3 m, and no return in a 30° sector."""
    r = 2.5 + 0.5 * np.sin(np.radians(angle_cw_deg) * 2)
    return np.where((angle_cw_deg > 100) & (angle_cw_deg < 130), 0.0, r)


def _check_scan(s: Scan, mode: str, rate: float, rpm: float = 600.0, tol_m: float = 0.02) -> None:
    assert s.mode == mode
    n = len(s)
    per_rev = rate * 60 / rpm
    assert 0.9 * per_rev <= n <= 1.1 * per_rev
    assert s.angle_deg.dtype == np.float64 and s.distance_m.dtype == np.float64
    assert np.all((s.angle_deg >= 0) & (s.angle_deg < 360))
    v = s.valid
    gap = (s.angle_deg > 102) & (s.angle_deg < 128)
    assert not np.any(v & gap), "the no-return sector must decode as distance 0"
    assert v.mean() > 0.85
    np.testing.assert_allclose(s.distance_m[v], wall(s.angle_deg[v], 0.0), atol=tol_m)
    assert np.all(np.diff(s.t_sample) >= 0)
    assert abs(s.timestamp - time.time()) < 1.0


@pytest.mark.parametrize("personality", ["A2M8", "A2M12"])
def test_every_mode_blocking(personality: str) -> None:
    with Emulator(wall, personality=personality) as emu, Lidar(emu.path) as lidar:
        assert lidar.info.model_name == personality
        assert lidar.device.baud == (115200 if personality == "A2M8" else 256000)
        assert [m.name for m in lidar.modes] == ["Standard", "Express", "Boost", "Sensitivity"]
        assert lidar.mode.name == "Sensitivity"  # the typical mode
        assert lidar.health.status_name == "Good"
        for mode in lidar.modes:
            lidar.stop()
            lidar.start_scan(mode.name)
            assert emu.streaming_mode == mode.name
            scans = list(lidar.iter_scans(max_count=2))
            for s in scans:
                _check_scan(s, mode.name, mode.sample_rate)
        assert lidar.stats.bytes_skipped == 0 or lidar.stats.resyncs == 0
        assert lidar.stats.checksum_failures == 0
    assert "SET_MOTOR_PWM" in emu.requests_seen and emu.requests_seen[-1] == "SET_MOTOR_PWM"


@pytest.mark.parametrize("personality", ["A2M8", "A2M12"])
def test_every_mode_asyncio(personality: str) -> None:
    async def main() -> set[str]:
        seen = set()
        with Emulator(wall, personality=personality) as emu:
            async with AsyncLidar(emu.path, mode="typical") as lidar:
                assert lidar.info.model_name == personality
                assert lidar.health.status == 0 and lidar.mode.name == "Sensitivity"
                for mode in lidar.modes:
                    await lidar.stop()
                    await lidar.start_scan(mode.name)
                    async for s in lidar.scans(max_count=2):
                        _check_scan(s, mode.name, mode.sample_rate)
                        seen.add(s.mode)
                assert lidar.stats.checksum_failures == 0
        return seen

    assert asyncio.run(main()) == {"Standard", "Express", "Boost", "Sensitivity"}


@pytest.mark.parametrize("mode", ["DenseBoost", "HQ"])
def test_dense_and_hq_end_to_end(mode: str) -> None:
    with Emulator(wall, personality="TEST") as emu, \
            Lidar(emu.path, baud=256000, mode=mode) as lidar:
        assert lidar.mode.name == mode
        rate = lidar.mode.sample_rate
        for s in lidar.iter_scans(max_count=2):
            _check_scan(s, mode, rate)


def test_missing_mode_falls_back_to_typical_and_wrong_baud_is_reported() -> None:
    with Emulator(wall, personality="A2M8") as emu:
        with Lidar(emu.path, mode="Stability") as lidar:
            assert lidar.mode.name == "Sensitivity"
        t0 = time.monotonic()
        with pytest.raises(LidarNotResponding, match="256000"):
            Lidar(emu.path, baud=256000, timeout=0.3).connect()
        assert time.monotonic() - t0 < 6


def test_health_error_is_reset_and_reported() -> None:
    from rplidar_driver.errors import LidarHealthError

    with Emulator(wall, personality="A2M8") as emu:
        emu.health = P.Health(2, 0x1234)
        with pytest.raises(LidarHealthError) as ei:
            Lidar(emu.path, baud=115200).connect()
        assert ei.value.error_code == 0x1234 and "RESET" in emu.requests_seen


@pytest.mark.parametrize("mode", ["Standard", "Express", "Sensitivity"])
def test_one_percent_corruption_recovers(mode: str) -> None:
    """1 % of the streamed bytes damaged (flips, drops, inserts): scans keep coming, and in
    the checksummed formats no damaged sample is reported."""
    faults = Faults(bit_flip_rate=0.005, drop_rate=0.0025, insert_rate=0.0025, seed=7)
    flat = lambda a, t: np.full_like(a, 3.0)  # noqa: E731
    with Emulator(flat, personality="A2M12", faults=faults) as emu, \
            Lidar(emu.path, baud=256000, mode=mode) as lidar:
        scans = list(lidar.iter_scans(max_count=6))
        st = lidar.stats
    assert st.resyncs > 0 and st.bytes_skipped > 0
    spp = P.SAMPLES_PER_PACKET[lidar.mode.answer_type]
    plen = P.PACKET_LEN[lidar.mode.answer_type]
    # expected share of samples that survive: packet (and, for capsules, its successor) clean
    p_clean = 0.99 ** plen
    need = p_clean ** (1 if spp == 1 else 2)
    got = sum(len(s) for s in scans[1:]) / (len(scans) - 1) / (lidar.mode.sample_rate / 10)
    assert got > 0.7 * need
    d = np.concatenate([s.distance_m[s.valid] for s in scans])
    wrong = np.mean(np.abs(d - 3.0) > 0.004)
    if mode == "Standard":
        assert wrong < 0.1  # no checksum in this format: some garbage gets through
    else:
        # an 8-bit XOR misses only an even number of flips of the same bit in one capsule
        # (~1 % of capsules at this damage rate carry 2+ flips, 1/8 of those cancel)
        assert wrong < 0.005
    if mode != "Standard":
        assert st.checksum_failures > 0


def test_unplug_raises_then_reconnects_blocking() -> None:
    with Emulator(wall, personality="A2M8") as emu:
        lidar = Lidar(emu.path, baud=115200)
        try:
            it = lidar.iter_scans()
            next(it)
            emu.disconnect(seconds=0.5)
            with pytest.raises(LidarDisconnected, match="disconnected"):
                for _ in range(50):
                    next(it)
            lidar.reconnect(timeout=10)
            assert lidar.stats.reconnects == 1
            s = next(lidar.iter_scans(max_count=1))
            _check_scan(s, "Sensitivity", 8000)
            # and transparently, with reconnect=True
            got = []
            for s in lidar.iter_scans(max_count=4, reconnect=True):
                got.append(s)
                if len(got) == 1:
                    emu.disconnect(seconds=0.3)
            assert len(got) == 4 and lidar.stats.reconnects == 2
        finally:
            lidar.close()


def test_unplug_raises_then_reconnects_asyncio() -> None:
    async def main() -> None:
        with Emulator(wall, personality="A2M12") as emu:
            lidar = AsyncLidar(emu.path, baud=256000, mode="Boost")
            try:
                await lidar.connect()
                n = 0
                with pytest.raises(LidarDisconnected):
                    async for _s in lidar.scans():
                        n += 1
                        if n == 1:
                            emu.disconnect(seconds=0.4)
                await lidar.reconnect(timeout=10)
                got = [s async for s in lidar.scans(max_count=2)]
                assert [s.mode for s in got] == ["Boost", "Boost"]
                assert lidar.stats.reconnects == 1
            finally:
                await lidar.close()

    asyncio.run(main())


def test_watchdog_restarts_a_stalled_scan() -> None:
    with Emulator(wall, personality="A2M12") as emu, \
            Lidar(emu.path, baud=256000, mode="Express", watchdog_s=0.4) as lidar:
        it = lidar.iter_scans()
        next(it)
        emu.stall(1.0)
        t0 = time.monotonic()
        s = next(it)
        s = next(it)
        assert lidar.stats.watchdog_restarts >= 1
        assert time.monotonic() - t0 >= 0.9
        _check_scan(s, "Express", 8000)
        assert "RESET" in emu.requests_seen


def test_range_function_swapped_at_runtime_and_bad_arguments() -> None:
    with Emulator(wall, personality="A2M12") as emu, Lidar(emu.path, baud=256000) as lidar:
        it = lidar.iter_scans()
        next(it)
        emu.range_fn = lambda a, t: np.full_like(a, 1.25)
        for _ in range(3):
            s = next(it)
        np.testing.assert_allclose(s.distance_m[s.valid], 1.25, atol=0.003)
    with pytest.raises(EmulatorError):
        Emulator(wall, personality="A2M16")
    assert issubclass(EmulatorError, RPLidarError)
    assert set(DECODERS) >= {0x81, 0x82, 0x83, 0x84, 0x85}


def test_watchdog_and_transparent_reconnect_asyncio() -> None:
    async def main() -> None:
        with Emulator(wall, personality="A2M12") as emu:
            async with AsyncLidar(emu.path, baud=256000, mode="Express",
                                  watchdog_s=0.4) as lidar:
                agen = lidar.scans(max_count=6, reconnect=True)
                await agen.__anext__()
                emu.stall(1.0)
                t0 = time.monotonic()
                await agen.__anext__()
                assert lidar.stats.watchdog_restarts >= 1
                assert time.monotonic() - t0 >= 0.9
                emu.disconnect(seconds=0.3)
                got = [s async for s in agen]
                assert len(got) == 4 and lidar.stats.reconnects == 1
                _check_scan(got[-1], "Express", 8000)

    asyncio.run(main())
