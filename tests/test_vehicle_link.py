"""flightd.vehicle against a virtual PX4 *process* with the real mavsdk library: connect, health,
errors, link loss and restore."""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from testlib import free_udp_port, wait_state

from flightd.vehicle import Vehicle, VehicleCommandError, VehicleConnectError, VehicleError
from forestsim.sitl.px4 import Px4Process


@pytest.fixture
def px4():
    port = free_udp_port()
    proc = Px4Process(port)
    try:
        yield proc
    finally:
        proc.stop()


def run(coro, timeout=30.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


@pytest.mark.parametrize("url", ["udp:14540", "/dev/ttyUSB0", "http://x", ""])
def test_bad_url_is_refused_with_the_expected_forms(url):
    async def go():
        v = Vehicle()
        with pytest.raises(VehicleConnectError, match="not a MAVSDK connection URL") as e:
            await v.connect(url, 1.0)
        assert "udpin://0.0.0.0:14540" in str(e.value)
        await v.close()

    run(go())


def test_no_autopilot_times_out_with_a_clear_error():
    async def go():
        v = Vehicle()
        t0 = time.monotonic()
        with pytest.raises(VehicleConnectError, match="no autopilot heartbeat") as e:
            await v.connect(f"udpin://127.0.0.1:{free_udp_port()}", 0.8)
        assert time.monotonic() - t0 < 5.0
        assert "within 0.8 s" in str(e.value)
        with pytest.raises(VehicleError, match="not connected"):
            await v.set_velocity_body_flu(0, 0, 0, 0)
        await v.close()

    run(go())


def test_connect_health_state_and_refused_command(px4):
    async def go():
        async with Vehicle() as v:
            await v.connect(f"udpin://127.0.0.1:{px4.port}", 10.0)
            await v.wait_healthy(10.0)
            st = await wait_state(v, lambda s: math.isfinite(s.down_m) and s.health_ok, 5.0)
            assert st.connected and not st.armed and not st.in_air
            assert st.flight_mode == "HOLD"
            assert st.north_m == pytest.approx(0.0, abs=1e-3)
            assert st.t == pytest.approx(time.monotonic(), abs=1.0)
            # ATTITUDE (level) and the battery (4 cells at 4.05 V, 80 % left)
            st = await wait_state(v, lambda s: math.isfinite(s.roll_deg)
                                  and math.isfinite(s.battery_v), 5.0)
            assert st.roll_deg == pytest.approx(0.0) and st.pitch_deg == pytest.approx(0.0)
            assert st.battery_v == pytest.approx(16.2, abs=0.01)
            assert st.battery_remaining == pytest.approx(0.8, abs=0.01)
            # LAND while disarmed: the virtual PX4 denies it, like PX4 does
            with pytest.raises(VehicleCommandError, match="land refused") as e:
                await v.land()
            assert e.value.result == "COMMAND_DENIED"
            with pytest.raises(VehicleError, match="non-finite"):
                await v.set_velocity_body_flu(math.nan, 0, 0, 0)
            assert px4.control.snapshot()["setpoint_count"] == 0

    run(go())


def test_link_loss_is_reported_and_recovers(px4):
    async def go():
        async with Vehicle(link_timeout_s=1.0) as v:
            await v.connect(f"udpin://127.0.0.1:{px4.port}", 10.0)
            await wait_state(v, lambda s: s.connected and s.flight_mode == "HOLD", 5.0)
            px4.control.set_link(False)
            t0 = time.monotonic()
            await wait_state(v, lambda s: not s.connected, 4.0)
            lost_after = time.monotonic() - t0
            assert lost_after < 2.5  # our telemetry-silence timeout beats MAVSDK's heartbeat one
            px4.control.set_link(True)
            await wait_state(v, lambda s: s.connected and s.flight_mode == "HOLD", 6.0)

    run(go())


def test_udpin_port_taken_by_another_process_is_an_error_not_a_share():
    # MAVSDK binds with address reuse: without the check, two daemons would split one
    # vehicle's traffic silently
    import socket

    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    other.bind(("0.0.0.0", 0))
    port = other.getsockname()[1]

    async def go():
        v = Vehicle()
        with pytest.raises(VehicleConnectError, match=f"UDP port {port} is already in use"):
            await v.connect(f"udpin://0.0.0.0:{port}", 1.0)
        await v.close()

    try:
        run(go())
    finally:
        other.close()
