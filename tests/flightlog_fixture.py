"""A synthetic flight written as a real flight log (``flightd.flightlog.FlightLogWriter``).

The drone hovers at 2 m, heading 30° from north, among analytic tree trunks; the pilot selects
OFFBOARD and the shipped policy (real onnxruntime) flies it forward at about 1 m/s on the real
perception and the real safety supervisor, which decide every command and every safety event
of the file. The vehicle is a first-order velocity lag. The LiDAR is mounted with its 0° mark
to the left (``mount_yaw_deg`` 90), so a reader that ignores the mounting draws the map
rotated. The default flight: engaged at 3 s, the pilot takes over at 11 s and hands back at
13 s, the goal (14 m along the second engagement's heading) is reached near 30 s, and the
supervisor hands the vehicle back to HOLD.

Use :func:`write_flight` (a path, keyword options for other flights) and
:func:`truncate_copy` (a file cut short, as by a power loss).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from flightd import flightlog, frames
from flightd.config import defaults as config_defaults
from flightd.config import with_overrides
from flightd.perception import normalise, scan_to_ranges
from flightd.policy import Policy
from flightd.safety import Command, LidarRevolution, PolicyOutput, Request, Supervisor
from flightd.vehicle_state import VehicleState

REPO = Path(__file__).resolve().parents[1]
POLICY = REPO / "policies" / "forest_v2.onnx"

T0 = 1000.0  # the daemon's monotonic clock at the start of the file (s)
WALL0_NS = 1_765_000_000 * 10**9  # the wall clock at the start of the file
YAW_DEG = 30.0  # heading, clockwise from north
ALTITUDE_M = 2.5
MOUNT_YAW_DEG = 90.0
SAMPLES = 400  # per revolution (an A2 at 4 k samples/s, 10 Hz)
MAX_RANGE_M = 12.0
TAU_S = 0.35  # the vehicle's velocity lag

#: Tree trunks (forward, left, radius) in metres, in the frame of the start point and heading.
TREES_FL = np.array([
    (3.0, 1.6, 0.20), (5.5, -1.2, 0.25), (7.0, 2.5, 0.30), (9.0, -0.4, 0.18),
    (11.0, 1.8, 0.22), (12.5, -2.6, 0.35), (14.0, 0.6, 0.20), (16.5, -1.5, 0.25),
    (18.0, 2.2, 0.30), (20.0, 0.0, 0.28), (22.5, -1.0, 0.25), (24.0, 1.4, 0.30),
    (6.0, 5.0, 0.40), (10.0, -5.5, 0.35), (15.0, 5.5, 0.30), (26.5, -0.2, 0.22),
])


def trees_ne() -> np.ndarray:
    """The trunks as (north, east, radius)."""
    out = []
    for f, left, r in TREES_FL:
        n, e = frames.body_flu_to_ned_velocity(f, left, YAW_DEG)  # a rotation, as for velocity
        out.append((n, e, r))
    return np.array(out)


@dataclass
class Flight:
    """What a synthetic flight does; every time is seconds after the start of the file."""

    duration_s: float = 32.0
    #: (time, flight mode the pilot selects)
    pilot: list[tuple[float, str]] = field(
        default_factory=lambda: [(3.0, "OFFBOARD"), (11.0, "POSCTL"), (13.0, "OFFBOARD")])
    goal_m: float = 14.0
    lidar_stops_s: float | None = None  # no revolution after this (the driver stalls)
    extras: bool = True  # roll_deg, pitch_deg, battery_v, battery_remaining in vehicle state
    seed: int = 7
    config_text: str | None = None  # the recorded config (default: :func:`config_yaml`)


def _ray_cast(n: float, e: float, yaw_deg: float, angle_cw_deg: np.ndarray,
              trees: np.ndarray) -> np.ndarray:
    """Distance from (n, e) along each RPLIDAR ray to the nearest trunk (0: no return)."""
    body = frames.lidar_cw_to_body_ccw_deg(angle_cw_deg, MOUNT_YAW_DEG, False)
    th = np.deg2rad(body)
    fwd = frames.body_flu_to_ned_velocity(1.0, 0.0, yaw_deg)
    left = frames.body_flu_to_ned_velocity(0.0, 1.0, yaw_deg)
    dn = (np.cos(th) * fwd[0] + np.sin(th) * left[0])[:, None]
    de = (np.cos(th) * fwd[1] + np.sin(th) * left[1])[:, None]
    cn, ce, r = trees[:, 0] - n, trees[:, 1] - e, trees[:, 2]
    b = dn * cn + de * ce
    disc = b * b - (cn * cn + ce * ce - r * r)
    with np.errstate(invalid="ignore"):
        hit = b - np.sqrt(disc)
    d = np.where((disc >= 0) & (hit > 0), hit, np.inf).min(axis=1)
    return np.where(d <= MAX_RANGE_M, d, 0.0)


def config_yaml(goal_m: float) -> str:
    return yaml.safe_dump({
        "lidar": {"mount_yaw_deg": MOUNT_YAW_DEG, "upside_down": False},
        "goal": {"distance_m": goal_m, "action": "hold"},
        "vehicle": {"engagement": "pilot"},
    }, sort_keys=False)


def write_flight(path: str | Path, flight: Flight | None = None) -> Path:
    """Fly ``flight`` (default :class:`Flight`) and write its log to ``path``."""
    fl = flight or Flight()
    rng = np.random.default_rng(fl.seed)
    cfg = with_overrides(config_defaults(), goal={"distance_m": fl.goal_m},
                         lidar={"mount_yaw_deg": MOUNT_YAW_DEG})
    pcfg = cfg.perception_config()
    policy = Policy(POLICY, pcfg, max_speed_m_s=cfg.vehicle.max_speed_m_s,
                    scan_rate_hz=cfg.lidar.scan_rate_hz, max_acc_m_s2=cfg.vehicle.max_acc_m_s2)
    sup = Supervisor(cfg)
    trees = trees_ne()
    out = Path(path)
    w = flightlog.FlightLogWriter(out)
    w.metadata(flightlog.META_FLIGHT, {"format": flightlog.FORMAT,
                                       "start_wall_ns": str(WALL0_NS), "started_by": "armed"})
    w.metadata(flightlog.META_CONFIG, {"yaml": fl.config_text if fl.config_text is not None
                                                else config_yaml(fl.goal_m)})
    w.metadata(flightlog.META_POLICY, {
        "path": str(POLICY.relative_to(REPO)),
        "sha256": hashlib.sha256(POLICY.read_bytes()).hexdigest()})

    def put(topic: str, t: float, payload: dict) -> None:
        w.write(topic, WALL0_NS + round((t - T0) * 1e9), {"t": t, **payload})

    n, e = 0.0, 0.0
    vn, ve = 0.0, 0.0
    mode = "POSCTL"
    cmd_ned = (0.0, 0.0)
    pilot = sorted(fl.pilot)
    pending_mode: tuple[float, str] | None = None
    dt = 0.01
    steps = round(fl.duration_s / dt)
    prev_v_body = (0.0, 0.0)
    for k in range(steps + 1):
        t_rel = k * dt
        t = T0 + t_rel
        yaw = YAW_DEG + 1.0 * math.sin(0.3 * t_rel)
        while pilot and pilot[0][0] <= t_rel + 1e-9:
            mode = pilot.pop(0)[1]
        if pending_mode and pending_mode[0] <= t_rel + 1e-9:
            mode, pending_mode = pending_mode[1], None
        target = cmd_ned if mode == "OFFBOARD" else (0.0, 0.0)
        vn += (target[0] - vn) * dt / TAU_S
        ve += (target[1] - ve) * dt / TAU_S
        n += vn * dt
        e += ve * dt
        decisions = []
        if k % 5 == 1:  # vehicle state, 20 Hz, 10 ms after each revolution and between them
            state = VehicleState(t=t, connected=True, armed=True, in_air=True, flight_mode=mode,
                                 north_m=n, east_m=e, down_m=-ALTITUDE_M + 0.02 * rng.normal(),
                                 vn=vn + 0.02 * rng.normal(), ve=ve + 0.02 * rng.normal(),
                                 vd=0.01 * rng.normal(), yaw_deg=yaw, health_ok=True,
                                 landed_state="IN_AIR")
            decisions.append(sup.handle(state))
            payload = {f: getattr(state, f) for f in (
                "connected", "armed", "in_air", "flight_mode", "landed_state", "north_m",
                "east_m", "down_m", "vn", "ve", "vd", "yaw_deg")}
            if fl.extras:
                fwd_v = frames.ned_velocity_to_body_flu(vn, ve, yaw)
                acc = [(a - b) / 0.05 for a, b in zip(fwd_v, prev_v_body)]
                prev_v_body = fwd_v
                payload.update(
                    pitch_deg=-math.degrees(math.atan2(acc[0], 9.81)) + 0.3 * rng.normal(),
                    roll_deg=-math.degrees(math.atan2(acc[1], 9.81)) + 0.3 * rng.normal(),
                    battery_v=16.6 - 0.025 * t_rel + 0.01 * rng.normal(),
                    battery_remaining=max(0.0, 0.95 - 0.004 * t_rel))
            put("/vehicle/state", t, payload)
        lidar_on = fl.lidar_stops_s is None or t_rel < fl.lidar_stops_s
        if k % 10 == 0 and lidar_on:  # a revolution, 10 Hz
            ang = np.round(np.sort((np.arange(SAMPLES) * (360.0 / SAMPLES)
                                    + rng.uniform(0, 0.5, SAMPLES)) % 360.0), 3)
            # the values a float32 flight log keeps, as an A2's fixed-point samples are
            ang = ang.astype(np.float32).astype(np.float64)
            dist = np.round(_ray_cast(n, e, yaw, ang, trees), 3).astype(np.float32).astype(float)
            put("/lidar/revolution", t, flightlog.pack_revolution(t, ang, dist, None))
            decisions.append(sup.handle(LidarRevolution(t)))
            ranges = scan_to_ranges(ang, dist, pcfg)
            put("/scan", t, {
                "timestamp": {"sec": int(t), "nsec": int((t % 1) * 1e9)}, "frame_id": "base_link",
                "pose": {"position": {"x": 0, "y": 0, "z": 0},
                         "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
                "start_angle": 0.0, "end_angle": 2 * math.pi * (1 - 1 / pcfg.n_beams),
                "ranges": np.round(ranges, 3).tolist(), "intensities": []})
            obs = normalise(ranges, pcfg.range_max_m)
            v_body = frames.ned_velocity_to_body_flu(vn, ve, yaw)
            put("/policy/observation", t, {"obs": obs.tolist(),
                                           "body_velocity": list(v_body)})
            f, left = policy.act(obs, v_body)
            put("/policy/output", t, {"raw": [f / policy.action_scale_m_s,
                                              left / policy.action_scale_m_s],
                                      "forward": f, "left": left})
            d = sup.handle(PolicyOutput(t, f, left))
            decisions.append(d)
            put("/safety/state", t, {"state": d.state.value, "command": d.command.value})
            if d.command != Command.NONE:
                v = d.velocity
                c = {"kind": d.command.value, "forward": v.forward, "left": v.left, "up": v.up,
                     "yaw_rate_ccw_deg_s": v.yaw_rate_ccw_deg_s}
                put("/command/limited", t, c)
                latency = float(rng.lognormal(math.log(1.0), 0.25))
                put("/command/sent", t + latency / 1e3, {**c, "latency_ms": latency})
                cmd_ned = frames.body_flu_to_ned_velocity(v.forward, v.left, yaw)
        for d in decisions:
            for tr in d.events:
                put("/safety/event", tr.t, tr.as_dict())
            if d.request in (Request.HOLD, Request.LAND) and pending_mode is None:
                pending_mode = (t_rel + 0.3, "HOLD" if d.request == Request.HOLD else "LAND")
        if k % 100 == 0:
            w.flush()
    w.close()
    return out


def truncate_copy(src: Path, dst: Path, fraction: float = 0.6) -> Path:
    """``src`` cut to ``fraction`` of its bytes, as a power loss leaves it."""
    data = Path(src).read_bytes()
    Path(dst).write_bytes(data[: int(len(data) * fraction)])
    return Path(dst)
