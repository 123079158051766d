"""Helpers shared by the tests that drive ``flightd.vehicle.Vehicle`` against a virtual PX4."""

from __future__ import annotations

import socket
import time

from flightd.vehicle import Vehicle


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def wait_state(vehicle: Vehicle, pred, timeout: float):
    deadline = time.monotonic() + timeout
    async for st in vehicle.states():
        if pred(st):
            return st
        if time.monotonic() > deadline:
            raise AssertionError(f"state condition not met in {timeout} s; last {st}")
    raise AssertionError("state stream ended")
