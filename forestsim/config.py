"""Every parameter of the simulated world, in one place, with the paper's values as defaults.

Where forestsim deliberately departs from the original simulator
(vision-agh/python_drone_game_laser_scan, see ``shared/reference/original_sim.md``),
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

from dataclasses import asdict, dataclass, field, replace
from typing import Any

from forestsim.shield import ShieldConfig


@dataclass(frozen=True)
class ForestConfig:
    cell_size_m: float = 16.0
    trees_per_cell: tuple[int, int] = (30, 60)  # inclusive range, drawn per episode
    tree_radius_m: tuple[float, float] = (0.15, 0.55)
    tree_min_gap_m: float = 0.5  # bark to bark
    max_tries: int = 1000  # rejection-sampling candidates per cell
    clear_zone_m: float = 2.5  # no trunk (bark) closer than this to the start point


@dataclass(frozen=True)
class SensorConfig:
    """A simulated RPLIDAR A2 revolution. Realism knobs are off when 0/False."""

    samples_per_rev: int = 360
    range_min_m: float = 0.15
    range_max_m: float = 16.0
    scan_period_s: float = 0.1
    noise_std_m: float = 0.0  # Gaussian range noise
    dropout_prob: float = 0.0  # a sample reports 0 (invalid) at random
    angle_jitter_deg: float = 0.0  # per-sample angle error (uniform ±)
    random_phase: bool = False  # revolution starts at a random sub-sample angle
    per_rev_timing: bool = False  # each sample cast from the pose at its own time
    mount_yaw_error_deg: float = 0.0  # std of a per-episode constant mounting error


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
    reward_collision: float = -1.5
    reward_off_centre: float = -0.1  # × |y|
    reward_speed: float = 0.8  # × vx
    reward_backward_factor: float = 3.0  # vx < 0: 0.8·vx·3


@dataclass(frozen=True)
class WorldConfig:
    forest: ForestConfig = field(default_factory=ForestConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    drone: DroneConfig = field(default_factory=DroneConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    # Physics steps per agent decision. 1 = the paper's 50 Hz control with the scan
    # held between revolutions; 5 = one decision per revolution (what the daemon does).
    action_repeat: int = 1
    # Append the drone's measured body velocity (vx, vy) / max_speed to the observation:
    # on the drone it comes from PX4's estimator (LOCAL_POSITION_NED), in the paper it did
    # not exist — without it a policy cannot tell a fast approach from a slow one.
    observe_velocity: bool = False
    # Training only: give the *critic* the state the scan cannot show — progress along the
    # course, lateral offset (the −0.1·|y| term) and elapsed time — appended after the
    # actor's inputs. The actor never sees them (forestsim.networks masks them out) and the
    # exported policy does not take them: an asymmetric actor-critic.
    critic_state: bool = False
    # Shielded training (Alshiekh et al., "Safe RL via shielding"): every action passes the
    # velocity shield (forestsim.shield) before the vehicle sees it, so the agent learns
    # with the layer it will fly with. Exporting such a run puts the shield in the ONNX
    # graph (and takes it out of the world written into the metadata, so an evaluation of
    # the file does not apply it twice).
    shield: ShieldConfig | None = None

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
        def sub(klass, key):
            vals = dict(d.get(key, {}))
            for k, v in vals.items():
                if isinstance(v, list):
                    vals[k] = tuple(v)
            return klass(**vals)

        return cls(
            forest=sub(ForestConfig, "forest"),
            sensor=sub(SensorConfig, "sensor"),
            drone=sub(DroneConfig, "drone"),
            task=sub(TaskConfig, "task"),
            action_repeat=int(d.get("action_repeat", 1)),
            observe_velocity=bool(d.get("observe_velocity", False)),
            critic_state=bool(d.get("critic_state", False)),
            shield=None if d.get("shield") is None else ShieldConfig(**d["shield"]),
        )

    def with_(self, **sections: Any) -> WorldConfig:
        """Replace fields inside sections: ``cfg.with_(task={"goal_x_m": 48})``."""
        kw: dict[str, Any] = {}
        for name, changes in sections.items():
            if name in ("action_repeat", "observe_velocity", "critic_state", "shield"):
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
