"""Every parameter of the simulated world, in one place, with the paper's values as defaults.

Where forestsim deliberately departs from the original simulator
(github.com/vision-agh/python_drone_game_laser_scan),
the departure is listed here — this docstring is the one place they are written down:

* **Speed limit on the norm**, not per axis: a requested velocity longer than
  ``max_speed`` is scaled down (the original allowed 1.41 m/s diagonally). The
  acceleration of eq. (1) is likewise clamped on its norm to ``max_acc``.
* **Collision every physics step, swept**: the drone is a disc of ``drone_radius_m``;
  a step collides when the segment it travels passes within ``r_tree + drone_radius``
  of a trunk centre, so nothing tunnels at any speed (the original checked a point,
  only at laser updates).
* **Exact ray casting** of every beam against every tree in range (the original only
  tested beams within ±45° of a tree's bearing and missed trunks at close range).
* **Scans at exactly 10 Hz** (every ``scan_period_s / dt`` physics steps; the original
  alternated 5 and 6 steps).
* **Reward ``×(−3)`` for backward flight** is read as tripling the penalty
  (``0.8·vx·3`` for ``vx < 0``), as the original code does; taken literally it would
  reward flying backwards. The four components are summed every physics step; a
  collision adds −1.5 and ends the episode. No terminal bonus.
* **Closeness** (−0.25) and collision are measured from the drone's body (its radius),
  not its centre.
* **Success at 30 m** along x (the paper), configurable (the original code used 48 m).
* **No in-place mutation** of the caller's action; actions outside [−1, 1] are clipped.
* All randomness comes from per-world ``numpy.random.Generator`` seeded from a
  ``SeedSequence``, so the same seed gives the same forest on every machine.

Kinematics follow the paper's equations (1)–(3) literally, per axis after the
norm clamp: ``a = (v_req − v0)/dt`` clamped, ``v = v0 + a·dt``,
``x = x0 + v·dt + a·dt²/2`` (with the *new* v, as eq. (3) is written).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from flightd.perception import CLOSE_GAPS_WINDOW_DEG, PerceptionConfig
from forestsim.sim.shield import ShieldConfig


@dataclass(frozen=True)
class ForestConfig:
    cell_size_m: float = 16.0
    trees_per_cell: tuple[int, int] = (30, 60)  # inclusive range, drawn per episode
    tree_radius_m: tuple[float, float] = (0.15, 0.55)
    tree_min_gap_m: float = 0.5  # bark to bark
    max_tries: int = 1000  # rejection-sampling candidates per cell
    clear_zone_m: float = 2.5  # no trunk (bark) closer than this to the start point
    terrain_grade: float = 0.0  # ground rise per metre along a per-episode random direction
    terrain_undulation_m: float = 0.0  # amplitude of a sinusoid along another random direction
    terrain_wavelength_m: float = 20.0  # ... its wavelength (random phase per episode)
    # Obstacle shapes at the LiDAR's height, each off by default: every obstacle is a set of
    # circles (kind 0 trunk, 1 branch, 2 shrub), so the ray cast and collision are unchanged.
    trunk_irregularity: float = 0.0  # outline within ±this × radius: lobed, elongated; 0 circle
    # max lean from vertical (per tree uniform, random direction): the section moves by
    # sensor.altitude_m·tan(lean) — the nominal altitude, not the terrain under the tree
    trunk_lean_deg: float = 0.0
    cluster_prob: float = 0.0  # a trunk is 2–3 stems from one spot, inside its footprint
    branch_prob: float = 0.0  # a trunk has one low branch in the scan plane
    branch_length_m: tuple[float, float] = (0.3, 1.2)  # from the bark, uniform
    branch_radius_m: tuple[float, float] = (0.01, 0.03)  # uniform per branch
    shrubs_per_cell: tuple[int, int] = (0, 0)  # inclusive range, drawn per cell
    shrub_radius_m: tuple[float, float] = (0.3, 1.0)  # the disc its twigs are scattered over
    shrub_density_per_m2: float = 6.0  # twigs crossing the scan plane per m² of shrub
    twig_radius_m: tuple[float, float] = (0.01, 0.03)  # uniform per twig

    def __post_init__(self) -> None:
        def number(name: str, lo: float, hi: float) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) \
                    or not math.isfinite(v) or not lo <= v <= hi:
                raise ValueError(f"forest.{name} must be a finite number in [{lo:g}, {hi:g}], "
                                 f"not {v!r}")

        def span(name: str, integer: bool = False) -> None:
            v = getattr(self, name)
            kind = int if integer else (int, float)
            ok = isinstance(v, (tuple, list)) and len(v) == 2 and all(
                isinstance(x, kind) and not isinstance(x, bool) and math.isfinite(x)
                for x in v) and (v[0] >= 0 if integer else v[0] > 0) and v[0] <= v[1]
            if not ok:
                raise ValueError(f"forest.{name} must be a pair low ≤ high of "
                                 f"{'integers ≥ 0' if integer else 'numbers > 0'}, not {v!r}")

        number("trunk_irregularity", 0.0, 0.5)
        number("trunk_lean_deg", 0.0, 45.0)
        number("cluster_prob", 0.0, 1.0)
        number("branch_prob", 0.0, 1.0)
        number("shrub_density_per_m2", 0.1, 100.0)
        for name in ("branch_length_m", "branch_radius_m", "shrub_radius_m", "twig_radius_m"):
            span(name)
        span("shrubs_per_cell", integer=True)
        if self.branch_length_m[0] < 2 * self.branch_radius_m[1]:
            raise ValueError(f"forest.branch_length_m must start at ≥ 2 × "
                             f"forest.branch_radius_m's high end ({2 * self.branch_radius_m[1]:g} "
                             f"m), not {self.branch_length_m[0]!r}")

    @property
    def shaped(self) -> bool:
        """Whether any obstacle-shape switch is on (off: every obstacle is one circle)."""
        return (self.trunk_irregularity > 0 or self.trunk_lean_deg > 0 or self.cluster_prob > 0
                or self.branch_prob > 0 or self.shrubs_per_cell[1] > 0)


@dataclass(frozen=True)
class SensorConfig:
    """A simulated RPLIDAR A2 revolution. Realism knobs are off when 0/False."""

    samples_per_rev: int = 360
    range_min_m: float = PerceptionConfig.range_min_m
    range_max_m: float = PerceptionConfig.range_max_m
    scan_period_s: float = 0.1
    noise_std_m: float = 0.0  # Gaussian range noise
    dropout_prob: float = 0.0  # a sample reports 0 (invalid) at random
    angle_jitter_deg: float = 0.0  # per-sample angle error (uniform ±)
    random_phase: bool = False  # revolution starts at a random sub-sample angle
    per_rev_timing: bool = False  # each sample cast from the pose at its own time
    mount_yaw_error_deg: float = 0.0  # std of a per-episode constant mounting error
    ground_returns: bool = False  # a beam meeting the ground before a trunk returns the ground
    altitude_m: float = 2.0  # the LiDAR's height above the ground (held over the terrain)
    tilt_from_acceleration: bool = False  # the scan plane tilts by atan(a/g) with the airframe
    # The A2's returns (off: every geometric hit within range returns, quality not modelled).
    # On: a hit returns with probability p_range(d)·p_width(w) (ground: p_range(d)·p_ground(d)),
    # a reported range below range_min_m is 0, and each sample carries a quality (0..255).
    return_model: bool = False
    return_range_full_m: float = 8.0  # p_range = 1 up to here, then linear down to ...
    return_prob_at_max: float = 0.5  # ... this at range_max_m
    return_width_full_deg: float = 1.0  # p_width = min(1, w / this), w = 2·asin(r/(d+r)) in °
    return_ground_full_m: float = 4.0  # p_ground = min(1, this / d): grazing incidence

    def __post_init__(self) -> None:
        if not (isinstance(self.altitude_m, (int, float)) and math.isfinite(self.altitude_m)
                and self.altitude_m > 0):
            raise ValueError(f"sensor.altitude_m must be a finite number > 0, "
                             f"not {self.altitude_m!r}")
        if not isinstance(self.return_model, bool):
            raise ValueError(f"sensor.return_model must be true or false, "
                             f"not {self.return_model!r}")
        for name, bounds, fits in (("return_range_full_m", "≥ 0", lambda v: v >= 0),
                                   ("return_prob_at_max", "in [0, 1]", lambda v: 0 <= v <= 1),
                                   ("return_width_full_deg", "≥ 0", lambda v: v >= 0),
                                   ("return_ground_full_m", "> 0", lambda v: v > 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or not fits(v):
                raise ValueError(f"sensor.{name} must be a finite number {bounds}, not {v!r}")
            if not self.return_model and v != getattr(SensorConfig, name):
                raise ValueError(f"sensor.{name} acts only with the return model: "
                                 "set sensor.return_model=true")


@dataclass(frozen=True)
class DroneConfig:
    max_speed_m_s: float = 1.0
    max_acc_m_s2: float = 0.6
    dt_s: float = 0.02
    drone_radius_m: float = 0.2
    velocity_tau_s: float = 0.0  # first-order tracking lag of the requested velocity (PX4-like)
    # Domain randomisation for the real stack (all off by default): per episode, the lag is
    # drawn uniformly from velocity_tau_range_s (overrides velocity_tau_s), and a decision
    # takes effect after a uniform 0..max_action_delay_steps physics steps (scan-to-setpoint
    # latency of driver, daemon and link; the previous command holds meanwhile).
    velocity_tau_range_s: tuple[float, float] | None = None
    max_action_delay_steps: int = 0
    # "paper": eqs. (1)–(3) — the (lagged) request drives an acceleration clamped to
    # max_acc. "px4": the real stack's chain — flightd limits the *command's* change to
    # max_acc per decision (flightd.safety), then PX4 tracks the command with a first-order
    # lag (velocity_tau_s) and no further limit. With the same lag, "px4" responds later:
    # the lag comes on top of the ramp instead of hiding under it.
    vehicle: str = "paper"

    def __post_init__(self) -> None:
        if self.vehicle not in ("paper", "px4"):
            raise ValueError(f"drone.vehicle must be 'paper' or 'px4', not {self.vehicle!r}")


@dataclass(frozen=True)
class TaskConfig:
    goal_x_m: float = 30.0
    corridor_half_width_m: float = 16.0  # |y| beyond this is out of bounds
    x_min_m: float = -16.0  # flying back past this is out of bounds
    max_time_s: float = 90.0
    near_tree_m: float = 0.15
    reward_near_tree: float = -0.25
    # true: the near-tree term grows as the bark nears, reward_near_tree × (1 − clearance /
    # near_tree_m), instead of switching on at near_tree_m: a gradient towards clearance
    near_tree_graded: bool = False
    reward_collision: float = -1.5
    reward_off_centre: float = -0.1  # × |y|
    reward_speed: float = 0.8  # × vx
    reward_backward_factor: float = 3.0  # vx < 0: 0.8·vx·3

    def __post_init__(self) -> None:
        if not isinstance(self.near_tree_graded, bool):
            raise ValueError(f"task.near_tree_graded must be true or false, "
                             f"not {self.near_tree_graded!r}")
        if self.near_tree_graded and not self.near_tree_m > 0:
            raise ValueError(f"task.near_tree_graded needs task.near_tree_m > 0, "
                             f"not {self.near_tree_m!r}")


@dataclass(frozen=True)
class EstimateConfig:
    """The flight controller's *estimate* of the vehicle's state, where it differs from the
    truth (all off when 0). On the drone the policy's velocity input is PX4's velocity
    estimate turned into the body frame with PX4's estimated heading (``flightd.frames``),
    and a body-frame velocity setpoint is flown in that estimated heading too — while the
    LiDAR turns with the true airframe. With a heading error ``e`` (estimated − true, CCW)
    the vehicle therefore flies the command rotated by ``+e`` in the LiDAR's frame, and its
    velocity input reports the true velocity rotated by ``−e`` (the command frame), plus the
    estimate's bias and noise, ``velocity_delay_s`` old. With ``flown`` the vehicle flies
    the error too, as PX4 does: its velocity controller drives the *estimate* to the
    setpoint, so the vehicle's target is the command minus the velocity error ``b + g``
    (bias and, when ``velocity_error_tau_s`` > 0, the correlated noise; white noise is the
    input's alone) — a steady command ``c`` settles at truth ``c − b − g`` (command frame)
    while the input reads ``c``. Otherwise physics flies the command, whatever the input says.
    Per-episode values come from the episode's own seed, per-step noise is counter-based:
    a world flies the same alone or in any batch. Presets: :func:`px4_estimate`,
    :data:`OTHER_ESTIMATES` (``vio``, ``gps``)."""

    velocity_bias_std_m_s: float = 0.0  # per-episode constant velocity error, N(0, std) per axis
    # noise per axis of the velocity error: white per decision, or (velocity_error_tau_s > 0)
    # a first-order Gauss–Markov process with this stationary std
    velocity_noise_std_m_s: float = 0.0
    # the left axis's noise std is this × velocity_noise_std_m_s: an airframe's estimate can
    # be worse across than along (SIH's lateral accelerometer is 3.4× noisier than its forward)
    velocity_noise_lateral_scale: float = 1.0
    velocity_error_tau_s: float = 0.0  # > 0: the noise's correlation time, else white
    velocity_delay_s: float = 0.0  # the velocity input is this old (whole physics steps)
    heading_error_std_deg: float = 0.0  # per-episode constant heading error e, N(0, std)
    heading_drift_deg_per_sqrt_s: float = 0.0  # random walk of e: its std grows as this × √t
    flown: bool = False  # the vehicle flies the velocity error (PX4 controls its estimate)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "flown":
                if not isinstance(v, bool):
                    raise ValueError(f"estimate.flown must be true or false, not {v!r}")
            elif isinstance(v, bool) or not isinstance(v, (int, float)) \
                    or not math.isfinite(v) or v < 0:
                raise ValueError(f"estimate.{f.name} must be a finite number ≥ 0, not {v!r}")

    @property
    def enabled(self) -> bool:
        """Whether any error is there (``flown`` and the correlation time alone add none)."""
        return any(getattr(self, f.name) != 0 for f in fields(self)
                   if f.name not in ("flown", "velocity_error_tau_s",
                                     "velocity_noise_lateral_scale"))


@dataclass(frozen=True)
class WorldConfig:
    forest: ForestConfig = field(default_factory=ForestConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    drone: DroneConfig = field(default_factory=DroneConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    estimate: EstimateConfig = field(default_factory=EstimateConfig)
    # Physics steps per agent decision. 1 = the paper's 50 Hz control with the scan
    # held between revolutions; 5 = one decision per revolution (what the daemon does).
    action_repeat: int = 1
    # Append the drone's measured body velocity (vx, vy) / max_speed to the observation:
    # on the drone it comes from PX4's estimator (LOCAL_POSITION_NED), in the paper it did
    # not exist — without it a policy cannot tell a fast approach from a slow one.
    observe_velocity: bool = False
    # Training only: give the *critic* the state the scan cannot show — progress along the
    # course, lateral offset (the −0.1·|y| term) and elapsed time — appended after the
    # actor's inputs. The actor never sees them (forestsim.learn.networks masks them out) and the
    # exported policy does not take them: an asymmetric actor-critic.
    critic_state: bool = False
    # Shielded training (Alshiekh et al., "Safe RL via shielding"): every action passes the
    # velocity shield (forestsim.sim.shield) before the vehicle sees it, so the agent learns
    # with the layer it will fly with. Exporting such a run puts the shield in the ONNX
    # graph (and takes it out of the world written into the metadata, so an evaluation of
    # the file does not apply it twice).
    shield: ShieldConfig | None = None
    # Perception's gap closing (flightd.perception.close_gaps), which the exported policy's
    # contract carries to the daemon: gaps narrower than close_gaps_m between two returns at
    # most close_gaps_window_deg apart read as closed; 0 = off (the paper's observation).
    close_gaps_m: float = 0.0
    close_gaps_window_deg: float = CLOSE_GAPS_WINDOW_DEG
    # Fly as the daemon does with its LiDAR velocity trim on (flightd.odometry, the
    # daemon's ``odometry.enabled``): the trim from each two revolutions is added to the
    # command and taken from the velocity input, so a flight controller's estimate error
    # (``estimate``) is corrected as on the drone. Needs observe_velocity. Off: the
    # figures measured before the daemon had it.
    lidar_trim: bool = False

    def __post_init__(self) -> None:
        if self.lidar_trim and not self.observe_velocity:
            raise ValueError("lidar_trim corrects the velocity input: set observe_velocity=true")
        self.velocity_delay_steps  # noqa: B018 - validates the delay
        f = self.forest
        for name, low in (("terrain_grade", 0), ("terrain_undulation_m", 0),
                          ("terrain_wavelength_m", None)):
            v = getattr(f, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) \
                    or not math.isfinite(v) or (v < 0 if low == 0 else v <= 0):
                raise ValueError(f"forest.{name} must be a finite number "
                                 f"{'≥' if low == 0 else '>'} 0, not {v!r}")
        # the tilt and the terrain are seen only through the ground's returns
        PerceptionConfig(close_gaps_m=self.close_gaps_m,  # its checks, once
                         close_gaps_window_deg=self.close_gaps_window_deg)
        if not self.sensor.ground_returns and (self.sensor.tilt_from_acceleration
                                               or f.terrain_grade > 0
                                               or f.terrain_undulation_m > 0):
            raise ValueError("sensor.tilt_from_acceleration and forest.terrain_* act "
                             "through the ground's returns: set sensor.ground_returns=true")

    @property
    def velocity_delay_steps(self) -> int:
        """``estimate.velocity_delay_s`` in physics steps."""
        delay, dt = self.estimate.velocity_delay_s, self.drone.dt_s
        k = round(delay / dt)
        if abs(k * dt - delay) > 1e-9:
            raise ValueError(f"estimate.velocity_delay_s = {delay} is not a whole number of "
                             f"physics steps (drone.dt_s = {dt})")
        return k

    @property
    def steps_per_scan(self) -> int:
        k = round(self.sensor.scan_period_s / self.drone.dt_s)
        if k < 1 or abs(k * self.drone.dt_s - self.sensor.scan_period_s) > 1e-9:
            raise ValueError("scan_period_s must be a whole number of physics steps")
        return k

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> WorldConfig:
        known_top = [f.name for f in fields(cls)]
        for k in d:
            if k not in known_top:
                raise ValueError(f"unknown world key {k} (known: {', '.join(known_top)})")

        def sub(klass, key):
            vals = dict(d.get(key) or {})
            known = {f.name for f in fields(klass)}
            for k, v in vals.items():
                if k not in known:
                    raise ValueError(f"unknown world key {key}.{k} "
                                     f"(known: {', '.join(sorted(known))})")
                if isinstance(v, list):
                    vals[k] = tuple(v)
            return klass(**vals)

        return cls(
            forest=sub(ForestConfig, "forest"),
            sensor=sub(SensorConfig, "sensor"),
            drone=sub(DroneConfig, "drone"),
            task=sub(TaskConfig, "task"),
            estimate=estimate_from_dict(d.get("estimate")),
            action_repeat=int(d.get("action_repeat", 1)),
            observe_velocity=bool(d.get("observe_velocity", False)),
            critic_state=bool(d.get("critic_state", False)),
            shield=None if d.get("shield") is None else ShieldConfig(**d["shield"]),
            close_gaps_m=float(d.get("close_gaps_m", 0.0)),
            close_gaps_window_deg=float(d.get("close_gaps_window_deg", CLOSE_GAPS_WINDOW_DEG)),
            lidar_trim=bool(d.get("lidar_trim", False)),
        )

    def with_(self, **sections: Any) -> WorldConfig:
        """Replace fields inside sections: ``cfg.with_(task={"goal_x_m": 48})``, or a whole
        section: ``cfg.with_(estimate=px4_estimate())``."""
        kw: dict[str, Any] = {}
        for name, changes in sections.items():
            if name in ("action_repeat", "observe_velocity", "critic_state", "shield",
                        "close_gaps_m", "close_gaps_window_deg", "lidar_trim") \
                    or isinstance(changes, type(getattr(self, name))):
                kw[name] = changes
            else:
                kw[name] = replace(getattr(self, name), **changes)
        return replace(self, **kw)


def realistic_sensor() -> SensorConfig:
    """The sensor realism used for training and the shipped policy's evaluation:
    RPLIDAR-like noise, dropouts, jitter, per-revolution timing and mounting error."""
    return SensorConfig(
        noise_std_m=0.02,
        dropout_prob=0.02,
        angle_jitter_deg=0.3,
        random_phase=True,
        per_rev_timing=True,
        mount_yaw_error_deg=1.0,
    )


# PX4's estimate errors against SIH's truth in PX4 SITL (SIH quadrotor, EKF2). "matched"
# (EKF2's inertial noise matched to SIH's): fitted per axis of the command frame by
# tools/fit_px4_estimate.py to forest flights of benchmarks/bench_px4_closed_loop.py — the
# error across is 2.3× that along (SIH's lateral accelerometer noise is 3.4× its forward),
# correlated over 1.2 s, with no bias beyond what that noise puts into a flight's mean; the
# 40 ms delay is assumed. "stock": per-flight medians of earlier flights, isotropic, the
# 2 s correlation time assumed.
PX4_ESTIMATE = {
    "matched": EstimateConfig(velocity_bias_std_m_s=0.0, velocity_noise_std_m_s=0.061,
                              velocity_noise_lateral_scale=2.34, velocity_error_tau_s=1.22,
                              velocity_delay_s=0.04, heading_error_std_deg=4.5, flown=True),
    "stock": EstimateConfig(velocity_bias_std_m_s=0.2, velocity_noise_std_m_s=0.12,
                            velocity_delay_s=0.04, heading_error_std_deg=8.0,
                            velocity_error_tau_s=2.0, flown=True),
}


# Other position sources, assumed from their datasheets and typical EKF tuning (not fitted):
OTHER_ESTIMATES = {
    # visual-inertial odometry (Intel RealSense T265, the paper's drone): low velocity noise
    # with a short correlation, ~20 ms latency, no absolute heading: a slow drift
    "vio": EstimateConfig(velocity_bias_std_m_s=0.02, velocity_noise_std_m_s=0.03,
                          velocity_error_tau_s=0.5, velocity_delay_s=0.02,
                          heading_error_std_deg=0.5, heading_drift_deg_per_sqrt_s=0.1,
                          flown=True),
    # a GPS-aided EKF: ~0.1 m/s velocity noise correlated over ~1.5 s (the receiver's
    # filter), ~160 ms latency, a few degrees of heading error from the magnetometer
    "gps": EstimateConfig(velocity_bias_std_m_s=0.05, velocity_noise_std_m_s=0.1,
                          velocity_error_tau_s=1.5, velocity_delay_s=0.16,
                          heading_error_std_deg=3.0, flown=True),
}


def px4_estimate(matched: bool = True) -> EstimateConfig:
    """PX4's state-estimate errors as measured (see :data:`PX4_ESTIMATE`): ``matched`` =
    EKF2 noise parameters matched to the simulator, else stock EKF2."""
    return PX4_ESTIMATE["matched" if matched else "stock"]


def estimate_from_dict(d: dict[str, Any] | None) -> EstimateConfig:
    """The ``estimate`` section of a world dict. ``"preset": "px4_matched"`` (or
    ``"px4_stock"``, ``"vio"``, ``"gps"``) starts from :data:`PX4_ESTIMATE` or
    :data:`OTHER_ESTIMATES`; the section's other keys override it — so
    ``--world estimate.preset=px4_stock`` reaches the CLI's world overrides."""
    vals = dict(d or {})
    preset = vals.pop("preset", None)
    presets = {**{f"px4_{k}": v for k, v in PX4_ESTIMATE.items()}, **OTHER_ESTIMATES}
    if preset is not None and preset not in presets:
        raise ValueError(f"unknown estimate.preset {preset!r} (known: {sorted(presets)})")
    base = presets[preset] if preset is not None else EstimateConfig()
    known = {f.name for f in fields(EstimateConfig)}
    for k in vals:
        if k not in known:
            raise ValueError(f"unknown world key estimate.{k} (known: {sorted(known)} "
                             "and preset)")
    return replace(base, **vals)
