"""The SITL forest world: a forest, a virtual PX4 flying in it, and a virtual RPLIDAR seeing it.

Why: the daemon (``flightd``) must be flown, unmodified, against something that behaves like
the drone — a LiDAR on a serial port that speaks the real RPLIDAR byte protocol, and a PX4
that speaks MAVLink over UDP — with the scene coming from the same forests the policy is
evaluated on. This module is that "something"; nothing in flightd knows it is a simulation.

Pieces (all in one process, three light threads):

* **forest** — ``forestsim.sim.forest.generate_forest`` with the held-out evaluation seeds: forest
  ``k`` of seed ``S`` comes from ``SeedSequence([EVAL_DOMAIN, S, k])``, split exactly as
  ``BatchWorld.reset_env`` splits it, and generated with the grid ``forestsim.evaluate``
  uses (goal ``max(48 m, goal)``) — so flight ``k`` here is forest ``k`` of
  ``forestsim evaluate --seed S``.
* **vehicle** — :class:`ForestPX4`, a :class:`forestsim.sitl.px4.VirtualPX4` (PX4 modes,
  offboard rules, first-order velocity lag, scripted pilot) that can also crash.
* **LiDAR** — ``rplidar_driver.emulator.Emulator`` on a pty; its ``range_fn`` casts every
  sample exactly (``forestsim.sim.raycast.cast_brute``) from the vehicle's pose *at the moment
  the sample is generated*, so a revolution is swept along the flight like a real one.
* **referee** — a 50 Hz loop: swept-disc collision (drone radius
  ``DroneConfig.drone_radius_m``), clearance, goal, out-of-bounds, timeout, the flight path.

Frames (the one mapping used everywhere in the SITL): the vehicle's local NED origin is the
forest start point, and **forest x = north, forest y = −east** (y is *left* when facing
north), so the forest frame is right-handed with z up. PX4 yaw ψ (clockwise from north) is
the forest heading −ψ (counter-clockwise from +x). A LiDAR sample at sensor angle θ (CW,
``rplidar_driver`` convention) looks along forest angle
``lidar_cw_to_body_ccw_deg(θ, mount, upside_down) − ψ`` (see ``flightd.frames``). The
vehicle starts at the origin facing north, i.e. along +x, towards the goal.

Use it in-process (tests, the demo, the benchmark)::

    with SitlWorld(SitlOptions(seed=0, episode=3, goal_m=15)) as w:
        cfg = w.write_flightd_config(tmpdir / "flightd.yaml")   # for `flightd --config`
        ...  # start flightd, watch w.status(), inject faults: w.lidar_unplug(), w.set_link()

or as a process (``forestsim sitl world``), controlled over a JSON/UDP port
(:class:`WorldControl`).
"""

from __future__ import annotations

import contextlib
import json
import math
import socket
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from flightd.frames import lidar_cw_to_body_ccw_deg
from forestsim.sim.config import EstimateConfig, WorldConfig
from forestsim.sim.forest import generate_forest
from forestsim.sim.raycast import cast_brute
from forestsim.sitl.px4 import VirtualPX4
from rplidar_driver.emulator import PERSONALITIES, Emulator, Faults

__all__ = [
    "OUTCOMES",
    "ForestPX4",
    "SitlOptions",
    "SitlWorld",
    "WorldControl",
    "forest_for",
    "free_udp_port",
]

#: Outcomes of a SITL flight (``running`` until one of the others happens).
OUTCOMES = ("running", "success", "collision", "out_of_bounds", "timeout", "aborted")
_CAST_MARGIN_M = 2.0  # the local tree set is refreshed after the drone moved this far


def free_udp_port() -> int:
    """A UDP port that nobody uses right now (bind port 0, read it, release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def forest_for(cfg: WorldConfig, seed: int, episode: int) -> tuple[np.ndarray, np.ndarray]:
    """Trees ``(xy (K, 2), r (K,))`` of evaluation forest ``episode`` of ``seed``.

    Same forest as ``forestsim.evaluate.evaluate(..., seed=seed)`` flies as its episode
    ``episode``: the same seed split as ``BatchWorld.reset_env`` and the same grid (evaluate
    runs every flight to at least 48 m, and the grid depends on the goal).
    """
    from forestsim.learn.env import EVAL_DOMAIN

    run_cfg = replace(cfg, task=replace(cfg.task, goal_x_m=max(48.0, cfg.task.goal_x_m)))
    forest_ss, _noise_ss = np.random.SeedSequence([EVAL_DOMAIN, int(seed), int(episode)]).spawn(2)
    forest = generate_forest(run_cfg, np.random.default_rng(forest_ss))
    return forest.flat()


class ForestPX4(VirtualPX4):
    """A :class:`VirtualPX4` that can hit a tree: :meth:`crash` disarms it where it is, and
    it falls (a disarmed multicopter in the air sinks; the model already does that)."""

    def crash(self, reason: str = "collision") -> None:
        with self._lock:
            m = self.model
            m.vn = m.ve = 0.0
            m.status(f"Crash: {reason}")
            m.set_armed(False, reason)

    def run_script(self, script: str) -> None:
        """Start a pilot script now (its ``start`` is now; events already seen keep their
        times). The SITL starts the pilot only once the daemon is up, as a pilot would."""
        from forestsim.sitl.px4 import parse_script

        steps = parse_script(script)
        with self._lock:
            m = self.model
            m.script = steps
            m._done_steps = set()
            m.events["start"] = self.clock()


def make_vehicle(o: SitlOptions, port: int):
    """The world's vehicle: the virtual PX4, or PX4 SITL itself (``o.px4 == "real"``)."""
    if o.px4 == "virtual":
        from forestsim.sitl.px4.model import PX4_SIH_RESPONSE

        response = PX4_SIH_RESPONSE if o.response == "sih" else {"tau_s": o.tau_s}
        return ForestPX4(port, script=o.script, params=o.params, yaw_deg=o.start_heading_deg,
                         estimate=o.estimate, estimate_seed=1000003 * o.seed + o.episode,
                         **response)
    from forestsim.sitl.real_px4 import RealPX4

    return RealPX4(port, px4_dir=o.px4_dir, params={"MIS_TAKEOFF_ALT": o.takeoff_alt_m, **o.params},
                   ekf2_matched=o.ekf2 == "matched", script=o.script, yaw_deg=o.start_heading_deg)


@dataclass
class SitlOptions:
    """Everything a SITL flight is made of. Defaults: the paper's world, a 15 m goal."""

    seed: int = 0
    episode: int = 0
    goal_m: float = 15.0
    world: WorldConfig = field(default_factory=WorldConfig)
    personality: str = "A2M8"  # A2M8 (115200 baud) or A2M12 (256000 baud)
    rpm: float = 600.0  # 10 revolutions per second, like the policy's decisions
    noise_std_m: float = 0.0  # Gaussian range noise of the virtual LiDAR
    mount_yaw_deg: float = 0.0  # where the sensor's 0° mark points (body CCW)
    upside_down: bool = False
    port: int = 0  # UDP port the daemon listens on (udpin://); 0 = a free one
    takeoff_alt_m: float = 2.5
    max_time_s: float = 90.0  # flight time after engagement before "timeout"
    engage_timeout_s: float = 40.0  # no engagement after start for this long → "aborted"
    crash_on_collision: bool = True
    tau_s: float = 0.3  # PX4-like velocity tracking lag
    params: dict[str, float] = field(default_factory=dict)  # PX4 parameters
    script: str = ""  # pilot script (forestsim.sitl.pilot builds them)
    start_heading_deg: float = 0.0  # PX4 yaw at start (0 = north = forest +x)
    px4: str = "virtual"  # "virtual": forestsim.sitl.px4; "real": PX4 SITL (SIH) as a child
    px4_dir: str | None = None  # the real PX4's build directory (default: $PX4_SITL_DIR)
    ekf2: str = "matched"  # real PX4: "matched" EKF2 inertial noise to SIH's, or "stock"
    # virtual PX4: "plain" = a tau_s lag; "sih" = PX4 SITL SIH's fitted response (PX4_SIH_RESPONSE)
    response: str = "plain"
    # virtual PX4: its estimate errors, flown as PX4 flies them (None: it knows the truth);
    # e.g. forestsim.sim.config.px4_estimate(matched=True), fitted to PX4 SITL
    estimate: EstimateConfig | None = None

    def __post_init__(self) -> None:
        if self.personality not in PERSONALITIES:
            raise ValueError(f"unknown LiDAR personality {self.personality!r}; choose one of "
                             f"{', '.join(p for p in PERSONALITIES if p != 'TEST')}")
        if not self.goal_m > 0:
            raise ValueError(f"goal must be a positive distance in metres, got {self.goal_m}")
        if self.seed < 0 or self.episode < 0:
            raise ValueError("seed and episode must be >= 0")
        if self.px4 not in ("virtual", "real"):
            raise ValueError(f"px4 must be 'virtual' or 'real', not {self.px4!r}")
        if self.ekf2 not in ("matched", "stock"):
            raise ValueError(f"ekf2 must be 'matched' or 'stock', not {self.ekf2!r}")
        if self.response not in ("plain", "sih"):
            raise ValueError(f"response must be 'plain' or 'sih', not {self.response!r}")
        if self.px4 == "real" and (self.estimate is not None or self.response != "plain"):
            raise ValueError("response and estimate are the virtual PX4's; the real one has "
                             "its own")


class SitlWorld:
    """The forest world: vehicle + LiDAR emulator + referee. Start with :meth:`start` (or
    ``with``); everything it started is stopped by :meth:`stop`."""

    def __init__(self, opts: SitlOptions | None = None, *, trees: tuple | None = None) -> None:
        self.opts = o = opts or SitlOptions()
        self.cfg = replace(o.world, task=replace(o.world.task, goal_x_m=float(o.goal_m)))
        xy, r = trees if trees is not None else forest_for(self.cfg, o.seed, o.episode)
        self.trees_xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        self.trees_r = np.asarray(r, dtype=np.float64).reshape(-1)
        self.radius = float(self.cfg.drone.drone_radius_m)
        self.range_max = float(self.cfg.sensor.range_max_m)
        self.port = int(o.port) or free_udp_port()
        self.vehicle = make_vehicle(o, self.port)
        self.emulator = Emulator(self._range_fn, personality=o.personality, rpm=o.rpm,
                                 seed=o.seed)
        self._rng = np.random.default_rng([o.seed, o.episode, 17])
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._local: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # centre, xy, r
        self._last_cw = -1.0
        #: monotonic times at which a revolution completed at the sensor (angle wrapped)
        self.revolution_times: deque[float] = deque(maxlen=100_000)
        # referee state
        self.t_start = 0.0
        self.outcome = "running"
        self.outcome_reason = ""
        self.t_outcome: float | None = None
        self.t_engaged: float | None = None  # first time the vehicle was in OFFBOARD
        self.engaged_s = 0.0
        self.left_offboard_t: float | None = None
        self.min_clearance = math.inf
        self.path: list[tuple[float, float, float]] = []  # (t, x, y) at 10 Hz
        self._pos: tuple[float, float] | None = None
        self._last_path_t = -1.0
        self._last_t: float | None = None
        self.started = False
        self._vehicle_started = False

    # ------------------------------------------------------------------ lifecycle
    def start(self, vehicle: bool = True) -> SitlWorld:
        """Start the LiDAR, the referee and (unless ``vehicle`` is False: see
        :meth:`start_vehicle`) the vehicle."""
        if self.started:
            return self
        self.started = True
        try:
            self.emulator.start()
            if vehicle:
                self.start_vehicle()
            self.t_start = time.monotonic()
            self._thread = threading.Thread(target=self._referee, name="sitl-referee",
                                            daemon=True)
            self._thread.start()
        except BaseException:
            self.stop()
            raise
        return self

    def start_vehicle(self) -> None:
        """Boot the vehicle (later than the rest: a daemon that starts before its PX4)."""
        if not self._vehicle_started:
            self._vehicle_started = True
            self.vehicle.start()

    def stop(self) -> None:
        """Stop the referee, the vehicle and the emulator (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with contextlib.suppress(Exception):
            self.vehicle.stop()
        with contextlib.suppress(Exception):
            self.emulator.stop()

    def __enter__(self) -> SitlWorld:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def lidar_path(self) -> str:
        """The virtual LiDAR's serial port (a stable symlink to the current pty)."""
        return self.emulator.path

    @property
    def url(self) -> str:
        """The MAVSDK URL the daemon must listen on."""
        return f"udpin://0.0.0.0:{self.port}"

    # ------------------------------------------------------------------ frames
    def forest_pose(self) -> tuple[float, float, float, float]:
        """(x, y, altitude, heading CCW from +x in degrees) of the vehicle in the forest."""
        n, e, d, yaw = self.vehicle.pose()
        return n, -e, -d, -yaw

    # ------------------------------------------------------------------ the LiDAR
    def _local_trees(self, x: float, y: float) -> tuple[np.ndarray, np.ndarray]:
        loc = self._local
        if loc is None or math.hypot(x - loc[0][0], y - loc[0][1]) > _CAST_MARGIN_M:
            reach = self.range_max + _CAST_MARGIN_M + self.trees_r
            d = np.hypot(self.trees_xy[:, 0] - x, self.trees_xy[:, 1] - y)
            m = d < reach
            loc = (np.array([x, y]), self.trees_xy[m], self.trees_r[m])
            self._local = loc
        return loc[1], loc[2]

    def _range_fn(self, angle_cw_deg: np.ndarray, t: float) -> np.ndarray:
        """Metres for each sensor angle, cast from the vehicle's pose now (0 = no return)."""
        a = np.asarray(angle_cw_deg, dtype=np.float64)
        if a.size == 0:
            return np.zeros(0)
        # a revolution completes where the clockwise angle wraps through 0
        if a[0] < self._last_cw - 180.0 or (a.size > 1 and np.any(np.diff(a) < -180.0)):
            self.revolution_times.append(time.monotonic())
        self._last_cw = float(a[-1])
        x, y, _alt, heading = self.forest_pose()
        o = self.opts
        world_deg = lidar_cw_to_body_ccw_deg(a, o.mount_yaw_deg, o.upside_down) + heading
        xy, r = self._local_trees(x, y)
        rng = cast_brute(np.array([[x, y]]), np.deg2rad(world_deg)[None, :], xy[None], r[None])[0]
        if o.noise_std_m > 0:
            rng = rng + self._rng.normal(0.0, o.noise_std_m, rng.shape)
        s = self.cfg.sensor
        return np.where(np.isfinite(rng) & (rng >= s.range_min_m) & (rng <= self.range_max),
                        rng, 0.0)

    # ------------------------------------------------------------------ faults
    def lidar_unplug(self, seconds: float | None = None) -> None:
        """USB unplug of the LiDAR (the pty disappears); replugged after ``seconds``."""
        self.emulator.disconnect(seconds)

    def lidar_replug(self) -> None:
        self.emulator.replug()

    def lidar_garbage(self, rate: float = 0.05, seed: int | None = 1) -> None:
        """Corrupt the byte stream: flip/insert/drop ``rate`` of the bytes (0 clears)."""
        if rate <= 0:
            self.emulator.set_faults()
        else:
            self.emulator.set_faults(Faults(bit_flip_rate=rate, insert_rate=rate / 2,
                                            drop_rate=rate / 2, seed=seed))

    def lidar_stall(self, seconds: float) -> None:
        """The sensor goes silent for ``seconds`` (a firmware hang)."""
        self.emulator.stall(seconds)

    def set_link(self, up: bool) -> None:
        """Drop or restore the MAVLink link (both directions)."""
        self.vehicle.set_link(up)

    def pilot(self, action: str, arg: str | None = None) -> str:
        """A pilot action now (arm, takeoff, offboard, mode, sticks, land, rtl, hold, …)."""
        return self.vehicle.pilot(action, arg)

    # ------------------------------------------------------------------ the referee
    def _referee(self) -> None:
        period = 0.02
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += period
            self._stop.wait(max(0.0, next_t - time.monotonic()))
            try:
                self._judge()
            except Exception:  # the referee must never die silently mid-flight
                import logging

                logging.getLogger("forestsim.sitl").exception("referee step failed")

    def _set_outcome(self, now: float, outcome: str, reason: str) -> None:
        if self.outcome == "running":
            self.outcome, self.outcome_reason, self.t_outcome = outcome, reason, now

    def _judge(self) -> None:
        s = self.vehicle.snapshot()
        now = time.monotonic()
        x, y = s.north, -s.east
        o, tc = self.opts, self.cfg.task
        with self._lock:
            dt = 0.0 if self._last_t is None else now - self._last_t
            self._last_t = now
            prev = self._pos or (x, y)
            self._pos = (x, y)
            if s.mode == "OFFBOARD" and s.armed:
                if self.t_engaged is None:
                    self.t_engaged = now
                if self.outcome == "running":
                    self.engaged_s += dt
                self.left_offboard_t = None
            elif self.t_engaged is not None and self.left_offboard_t is None:
                self.left_offboard_t = now
            if now - self._last_path_t >= 0.1:
                self._last_path_t = now
                self.path.append((now - self.t_start, x, y))
            if self.outcome != "running":
                return
            # swept disc against the trees near the segment
            seg = np.array([x - prev[0], y - prev[1]])
            clear_all = np.hypot(self.trees_xy[:, 0] - x, self.trees_xy[:, 1] - y) \
                - self.trees_r - self.radius
            if self.t_engaged is not None and clear_all.size:
                self.min_clearance = min(self.min_clearance, float(clear_all.min()))
            near = clear_all < 1.0 + float(np.hypot(*seg))
            if near.any() and s.in_air:
                c, r = self.trees_xy[near], self.trees_r[near]
                w = c - np.array(prev)
                seg2 = max(float(seg @ seg), 1e-18)
                tt = np.clip((w @ seg) / seg2, 0.0, 1.0)
                dist = np.hypot(w[:, 0] - tt * seg[0], w[:, 1] - tt * seg[1]) - r - self.radius
                if dist.min() <= 0.0:
                    k = int(np.argmin(dist))
                    self._set_outcome(now, "collision",
                                      f"hit the tree at ({c[k, 0]:.1f}, {c[k, 1]:.1f}) m, "
                                      f"radius {r[k]:.2f} m")
                    self.min_clearance = min(self.min_clearance, float(dist.min()))
                    if o.crash_on_collision:
                        self.vehicle.crash("collision with a tree")
                    return
            if x >= tc.goal_x_m:
                self._set_outcome(now, "success", f"reached x = {x:.1f} m")
            elif abs(y) > tc.corridor_half_width_m or x < tc.x_min_m:
                self._set_outcome(now, "out_of_bounds", f"left the corridor at ({x:.1f}, {y:.1f})")
            elif self.t_engaged is not None and now - self.t_engaged > o.max_time_s:
                self._set_outcome(now, "timeout", f"no goal after {o.max_time_s:g} s")
            elif self.t_engaged is None and now - self.t_start > o.engage_timeout_s:
                self._set_outcome(now, "aborted", f"never engaged in {o.engage_timeout_s:g} s")

    def mark_aborted(self, reason: str) -> None:
        """The orchestrator decided the flight ended without a verdict (daemon stopped
        commanding, exited, ...)."""
        with self._lock:
            self._set_outcome(time.monotonic(), "aborted", reason)

    # ------------------------------------------------------------------ reports
    def status(self) -> dict[str, Any]:
        """The world's state now (JSON-friendly)."""
        s = self.vehicle.snapshot()
        now = time.monotonic()
        with self._lock:
            t_end = self.t_outcome if self.t_outcome is not None else now
            return {
                "t": now - self.t_start, "outcome": self.outcome, "reason": self.outcome_reason,
                "x": s.north, "y": -s.east, "altitude": -s.down, "heading_deg": -s.yaw_deg,
                "mode": s.mode, "armed": s.armed, "in_air": s.in_air, "link_up": s.link_up,
                "engaged": self.t_engaged is not None,
                "time_s": (t_end - self.t_engaged) if self.t_engaged is not None else 0.0,
                "engaged_s": self.engaged_s, "min_clearance_m": self.min_clearance,
                "setpoints": s.setpoint_count, "lidar_port": self.lidar_path, "url": self.url,
            }

    def result(self) -> dict[str, Any]:
        """The demo's verdict: outcome, distance along the goal axis, times, clearance."""
        st = self.status()
        mc = st["min_clearance_m"]
        return {
            "outcome": st["outcome"],
            "distance_m": round(float(st["x"]), 3),
            "time_s": round(float(st["time_s"]), 3),
            "min_clearance_m": round(float(mc), 3) if math.isfinite(mc) else None,
            "engaged_s": round(float(st["engaged_s"]), 3),
        }

    def path_xy(self) -> np.ndarray:
        with self._lock:
            return np.array([(x, y) for _t, x, y in self.path]).reshape(-1, 2)

    # ------------------------------------------------------------------ flightd config
    def flightd_config(self, engagement: str = "pilot", telemetry: bool | str = False,
                       goal_margin_m: float = 1.0, **sections: dict) -> dict[str, Any]:
        """A flightd config (as a dict) for this world: the LiDAR's pty, the UDP port, a
        geofence around the forest corridor and the goal a little past the world's (so the
        world sees the goal line before the daemon stops). ``sections`` override keys,
        e.g. ``geofence={"forward_max_m": 4.0}``."""
        tc = self.cfg.task
        cfg: dict[str, Any] = {
            "vehicle_id": "sitl",
            "lidar": {"port": self.lidar_path, "baud": "auto", "mode": "auto",
                      "mount_yaw_deg": self.opts.mount_yaw_deg,
                      "upside_down": self.opts.upside_down},
            "vehicle": {"url": self.url, "engagement": engagement,
                        "target_altitude_m": self.opts.takeoff_alt_m, "health_timeout_s": 20.0},
            "geofence": {"shape": "box", "forward_min_m": -5.0,
                         "forward_max_m": tc.goal_x_m + 10.0,
                         "left_min_m": -tc.corridor_half_width_m - 2.0,
                         "left_max_m": tc.corridor_half_width_m + 2.0,
                         "min_altitude_m": 0.5, "max_altitude_m": 6.0, "margin_m": 0.5,
                         "breach_action": "hold"},
            "goal": {"distance_m": tc.goal_x_m + goal_margin_m, "action": "hold"},
            # a string is an endpoint to listen on, so flightd-monitor can connect to it
            "telemetry": ({"enabled": True, "listen": [telemetry]} if isinstance(telemetry, str)
                          else {"enabled": bool(telemetry)}),
        }
        for name, values in sections.items():
            cfg.setdefault(name, {}).update(values)
        return cfg

    def write_flightd_config(self, path: str | Path, engagement: str = "pilot",
                             telemetry: bool | str = False, **sections: dict) -> Path:
        import yaml

        p = Path(path)
        p.write_text("# generated by forestsim.sitl for a SITL flight\n" + yaml.safe_dump(
            self.flightd_config(engagement, telemetry, **sections), sort_keys=False))
        return p

    def describe(self) -> dict[str, Any]:
        o = self.opts
        return {"seed": o.seed, "episode": o.episode, "goal_m": o.goal_m,
                "trees": len(self.trees_r), "personality": o.personality,
                "lidar_port": self.lidar_path, "url": self.url, "udp_port": self.port}


# ---------------------------------------------------------------------- control port
def serve_control(world: SitlWorld, sock: socket.socket, stop: threading.Event) -> None:
    """Answer JSON requests on ``sock`` until ``stop`` (used by ``forestsim sitl world``)."""
    sock.settimeout(0.2)
    while not stop.is_set():
        try:
            data, addr = sock.recvfrom(65536)
        except TimeoutError:
            continue
        except OSError:
            return
        try:
            req = json.loads(data)
            reply = {"ok": True, **_control_reply(world, req, stop)}
        except Exception as e:  # a bad request gets a precise error, never kills the world
            reply = {"ok": False, "error": f"{type(e).__name__}: {e}"}
        with contextlib.suppress(OSError):
            sock.sendto(json.dumps(reply).encode(), addr)


def _control_reply(world: SitlWorld, req: dict, stop: threading.Event) -> dict:
    cmd = req.get("cmd")
    if cmd == "status":
        return {"status": world.status()}
    if cmd == "result":
        return {"result": world.result()}
    if cmd == "pilot":
        return {"result": world.pilot(str(req["action"]), req.get("arg"))}
    if cmd == "link":
        world.set_link(bool(req["up"]))
        return {}
    if cmd == "lidar":
        what = req.get("fault")
        if what == "unplug":
            world.lidar_unplug(req.get("seconds"))
        elif what == "replug":
            world.lidar_replug()
        elif what == "garbage":
            world.lidar_garbage(float(req.get("rate", 0.05)))
        elif what == "stall":
            world.lidar_stall(float(req["seconds"]))
        else:
            raise ValueError(f"unknown LiDAR fault {what!r} (unplug, replug, garbage, stall)")
        return {}
    if cmd == "setpoints":
        sps = world.vehicle.setpoints(req.get("since"))
        return {"setpoints": [asdict(s) for s in sps[-int(req.get("limit", 1000)):]]}
    if cmd == "modes":
        return {"modes": [asdict(m) for m in world.vehicle.mode_log()]}
    if cmd == "stop":
        stop.set()
        return {}
    raise ValueError(f"unknown command {cmd!r} (status, result, pilot, link, lidar, setpoints, "
                     "modes, stop)")


class WorldControl:
    """Client of a ``forestsim sitl world`` process's control port (JSON over UDP)."""

    def __init__(self, port: int, host: str = "127.0.0.1", timeout_s: float = 2.0) -> None:
        self.addr = (host, int(port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(timeout_s)

    def call(self, cmd: str, **kw: Any) -> dict:
        self.sock.sendto(json.dumps({"cmd": cmd, **kw}).encode(), self.addr)
        try:
            data, _ = self.sock.recvfrom(1 << 20)
        except TimeoutError:
            raise TimeoutError(f"SITL world at {self.addr[0]}:{self.addr[1]} did not answer "
                               f"{cmd!r}") from None
        reply = json.loads(data)
        if not reply.pop("ok", False):
            raise RuntimeError(reply.get("error", "request failed"))
        return reply

    def status(self) -> dict:
        return self.call("status")["status"]

    def close(self) -> None:
        self.sock.close()
