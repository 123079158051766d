"""flightd.vehicle offboard control against a virtual PX4 process with the real mavsdk library:
body-frame FLU conventions end to end, and an RC takeover seen as a flight-mode change after
which MAVSDK stops streaming setpoints."""

from __future__ import annotations

import asyncio
import math

import pytest
from pymavlink.dialects.v20 import common as mavlink
from testlib import free_udp_port, wait_state

from flightd.vehicle import Vehicle
from forestsim.sitl.px4 import Px4Process


def run(coro, timeout=40.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


async def airborne(px4: Px4Process) -> Vehicle:
    v = Vehicle()
    await v.connect(f"udpin://127.0.0.1:{px4.port}", 10.0)
    await v.wait_healthy(10.0)
    await wait_state(v, lambda s: s.in_air and s.flight_mode == "HOLD" and s.down_m < -2.3, 10.0)
    return v


async def displacement(v: Vehicle, seconds: float) -> tuple[float, float, float]:
    s0 = v.state
    await asyncio.sleep(seconds)
    s1 = v.state
    return s1.north_m - s0.north_m, s1.east_m - s0.east_m, s1.down_m - s0.down_m


def test_body_flu_velocity_moves_the_vehicle_the_right_way():
    """Heading east (yaw 90): forward → east, left → north, up → less down, CCW yaw → yaw falls."""
    port = free_udp_port()
    with Px4Process(port, script="arm@0.2,takeoff@0.4", yaw_deg=90.0) as px4:

        async def go():
            v = await airborne(px4)
            try:
                await v.start_offboard()  # no setpoint yet: it sends hover and waits ~1.1 s
                await wait_state(v, lambda s: s.flight_mode == "OFFBOARD", 3.0)
                assert await v.offboard_active()

                await v.set_velocity_body_flu(1.0, 0.0, 0.0, 0.0)
                await asyncio.sleep(0.6)  # let the 0.3 s lag settle
                dn, de, dd = await displacement(v, 1.0)
                assert de == pytest.approx(1.0, abs=0.25) and abs(dn) < 0.15 and abs(dd) < 0.15

                await v.set_velocity_body_flu(0.0, 1.0, 0.0, 0.0)
                await asyncio.sleep(0.6)
                dn, de, dd = await displacement(v, 1.0)
                assert dn == pytest.approx(1.0, abs=0.25) and abs(de) < 0.15

                await v.set_velocity_body_flu(0.0, 0.0, 0.5, 0.0)
                await asyncio.sleep(0.6)
                _, _, dd = await displacement(v, 1.0)
                assert dd == pytest.approx(-0.5, abs=0.15)

                yaw0 = v.state.yaw_deg
                await v.set_velocity_body_flu(0.0, 0.0, 0.0, 30.0)  # CCW seen from above
                await asyncio.sleep(1.0)
                assert (yaw0 - v.state.yaw_deg) % 360 == pytest.approx(30 - 4.5, abs=6)

                # what actually went over the wire: BODY_NED, FRD (right = -left, down = -up)
                sps = px4.control.setpoints(limit=400)["setpoints"]
                frames = {s["frame"] for s in sps}
                assert frames == {mavlink.MAV_FRAME_BODY_NED}
                lefts = [s for s in sps if s["vy"] < -0.5]
                ups = [s for s in sps if s["vz"] < -0.4]
                assert lefts and all(s["vy"] == pytest.approx(-1.0) for s in lefts)
                assert ups and all(s["vz"] == pytest.approx(-0.5) for s in ups)
                assert sps[-1]["yaw_rate"] == pytest.approx(-math.radians(30), abs=1e-4)

                await v.stop_offboard()
                await wait_state(v, lambda s: s.flight_mode == "HOLD", 3.0)
            finally:
                await v.close()

        run(go())


@pytest.mark.parametrize("takeover", ["sticks:3", "mode:POSCTL"])
def test_rc_takeover_is_seen_and_mavsdk_stops_streaming(takeover):
    port = free_udp_port()
    script = f"arm@0.2,takeoff@0.4,{takeover}@offboard+3.3"
    with Px4Process(port, script=script) as px4:

        async def go():
            v = await airborne(px4)
            try:
                await v.set_velocity_body_flu(0.5, 0.0, 0.0, 0.0)
                await v.start_offboard()
                await wait_state(v, lambda s: s.flight_mode == "OFFBOARD", 3.0)
                st = await wait_state(v, lambda s: s.flight_mode != "OFFBOARD", 6.0)
                assert st.flight_mode == "POSCTL"
                await asyncio.sleep(1.5)  # MAVSDK's watchdog acts on the next heartbeat
                assert not await v.offboard_active()
                n1 = px4.control.setpoints(limit=0)["count"]
                await asyncio.sleep(1.0)
                n2 = px4.control.setpoints(limit=0)["count"]
                assert n2 == n1, "MAVSDK kept streaming setpoints after the takeover"
                assert px4.control.snapshot()["mode"] == "POSCTL"
            finally:
                await v.close()

        run(go())
