"""Functions the test files share: free loopback ports, polling, zenoh peers, small ONNX
policies, ROS 2 LaserScan messages and hand-placed forests. (Fixtures live in conftest.py.)"""

from __future__ import annotations

import json
import math
import socket
import time
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import onnx
import zenoh
from onnx import TensorProto, helper, numpy_helper
from rosbags.typesys import Stores, get_typestore

from flightd.contract import PolicyContract
from flightd.replay import LASERSCAN

if TYPE_CHECKING:
    from flightd.vehicle import Vehicle
    from forestsim.sim.world import BatchWorld

__all__ = ["LASERSCAN", "TS", "free_tcp_port", "free_udp_port", "laserscan", "place_trees",
           "wait_for", "wait_state", "write_model", "zenoh_peer"]


# ----------------------------------------------------------------------------- loopback
def _free_port(kind: socket.SocketKind) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    return _free_port(socket.SOCK_STREAM)


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nothing is bound to right now."""
    return _free_port(socket.SOCK_DGRAM)


def needs_px4():
    """The real-PX4 tests' skip marker: a clear reason where no PX4 SITL is found."""
    import pytest

    from forestsim.sitl.real_px4 import Px4SitlError, find_px4

    try:
        find_px4()
        missing = ""
    except Px4SitlError as e:
        missing = str(e)
    return pytest.mark.skipif(bool(missing), reason=f"no PX4 SITL: {missing}")


def wait_for(pred, timeout: float = 10.0) -> bool:
    """Poll ``pred()`` every 20 ms until it is true (→ True) or ``timeout`` s pass (→ False)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


def zenoh_peer(port: int, user: str | None = None, password: str | None = None) -> zenoh.Session:
    """A ground-side zenoh peer that connects only to ``tcp/127.0.0.1:port`` (no scouting),
    with user/password authentication when ``user`` is given."""
    cfg: dict = {
        "mode": "peer",
        "listen": {"endpoints": []},
        "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    if user is not None:
        cfg["transport"] = {"auth": {"usrpwd": {"user": user, "password": password}}}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))


async def wait_state(vehicle: Vehicle, pred, timeout: float):
    """The first ``vehicle.states()`` item for which ``pred`` holds, within ``timeout`` s."""
    deadline = time.monotonic() + timeout
    async for st in vehicle.states():
        if pred(st):
            return st
        if time.monotonic() > deadline:
            raise AssertionError(f"state condition not met in {timeout} s; last {st}")
    raise AssertionError("state stream ended")


# ----------------------------------------------------------------------------- policies
def write_model(path: Path, contract: PolicyContract | None, *, n_in: int | None = None,
                bias: tuple[float, float] = (0.2, -0.1), scale_out: float = 1.0,
                meta: dict[str, str] | None = None, add_nan: bool = False) -> Path:
    """obs (batch, n) → action = tanh(obs·0 + bias)·scale_out (optionally + obs·NaN)."""
    c = contract or PolicyContract()
    n = n_in or c.n_beams
    w = np.zeros((n, 2), dtype=np.float32)
    if add_nan:
        w[:] = np.nan
    nodes = [helper.make_node("MatMul", ["obs", "W"], ["xw"]),
             helper.make_node("Add", ["xw", "b"], ["z"]),
             helper.make_node("Tanh", ["z"], ["t"]),
             helper.make_node("Mul", ["t", "s"], ["action"])]
    graph = helper.make_graph(
        nodes, "g", [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", n])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", 2])],
        initializer=[numpy_helper.from_array(w, "W"),
                     numpy_helper.from_array(np.array(bias, dtype=np.float32), "b"),
                     numpy_helper.from_array(np.array(scale_out, dtype=np.float32), "s")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    props = meta if meta is not None else (contract.to_metadata() if contract else {})
    if props:
        helper.set_model_props(model, props)
    onnx.save(model, str(path))
    return path


# ----------------------------------------------------------------------------- LaserScan
TS = get_typestore(Stores.ROS2_HUMBLE)


def laserscan(t: float, ranges: np.ndarray, angle_min: float = -math.pi,
              range_min: float = 0.15, range_max: float = 12.0):
    """A ``sensor_msgs/msg/LaserScan`` stamped ``t`` s, one full turn of ``len(ranges)``
    beams from ``angle_min``, frame ``laser``."""
    n = len(ranges)
    Time = TS.types["builtin_interfaces/msg/Time"]
    Header = TS.types["std_msgs/msg/Header"]
    LaserScan = TS.types[LASERSCAN]
    sec = int(t)
    return LaserScan(
        header=Header(stamp=Time(sec=sec, nanosec=round((t - sec) * 1e9)), frame_id="laser"),
        angle_min=angle_min, angle_max=angle_min + 2 * math.pi * (n - 1) / n,
        angle_increment=2 * math.pi / n, time_increment=0.0, scan_time=0.1,
        range_min=range_min, range_max=range_max,
        ranges=np.asarray(ranges, dtype=np.float32), intensities=np.zeros(0, dtype=np.float32))


# ----------------------------------------------------------------------------- forests
def place_trees(
    world: BatchWorld, i: int, trees=(),
    pos: tuple[float, float] = (0.0, 0.0), vel: tuple[float, float] = (0.0, 0.0),
) -> None:
    """Replace world ``i``'s forest by ``trees`` (x, y, r), put the drone at ``pos`` with
    velocity ``vel`` and take a revolution there (refreshes obs and the near-tree list)."""
    from forestsim.sim.forest import PAD_XY

    g = world.grid
    world.tree_xy[i] = PAD_XY
    world.tree_r[i] = 0.0
    used: dict[int, int] = defaultdict(int)
    for x, y, r in trees:
        ix, iy = g.cell_of(np.array([x]), np.array([y]))
        c = int(ix[0] * g.ny + iy[0])
        k = used[c]
        used[c] += 1
        world.tree_xy[i, c, k] = (x, y)
        world.tree_r[i, c, k] = r
    world.pos[i] = pos
    world.vel[i] = vel
    world.vcmd[i] = vel
    world.hist[i] = pos
    world._scan(np.array([i]))
