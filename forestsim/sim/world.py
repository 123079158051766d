"""A batch of N forest worlds stepped together: numpy arrays, compiled per-world loops.

One ``BatchWorld.step`` advances every world by ``action_repeat`` physics steps of
``dt`` (paper eqs. 1–3), checks collisions on every physics step (swept disc, no
tunnelling), adds the paper's four reward components per physics step, and takes a
LiDAR revolution every ``scan_period_s``. The revolution is produced the way the real
sensor produces it — clockwise sensor angles, metres, 0 for "no return" — and turned
into the observation by ``flightd.perception``, the same code the daemon flies with.
The per-world loops (physics, collisions, rewards, revolutions) are compiled:
:mod:`forestsim.sim.kernel`; this class owns the arrays, resets and the numpy edges.

The drone keeps its heading along +x (the paper's drone does not yaw), so the body
frame (REP 103 FLU) and the world frame coincide; actions are body (vx, vy). With
``cfg.estimate`` on, the flight controller's heading estimate is off by a per-world
``heading_err_deg``: actions are flown rotated by it (with ``estimate.flown`` also less
the velocity error, as PX4 flies its estimate), the LiDAR stays in the true frame, and
the velocity input is the controller's (biased, noisy, delayed) estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from flightd.odometry import OdometryConfig, VelocityTrim, scan_points
from flightd.perception import PerceptionConfig, scan_to_observation
from forestsim.sim import kernel
from forestsim.sim.bin_fill import bin_fill_rows
from forestsim.sim.close_gaps import close_rows
from forestsim.sim.config import WorldConfig
from forestsim.sim.forest import CHAIN_STEP, PAD_XY, GridSpec, generate_forest
from forestsim.sim.kernel import (
    COLLISION,
    K_NEAR,
    K_NEAR_SHAPED,
    OUT_OF_BOUNDS,
    RUNNING,
    SUCCESS,
    TIMEOUT,
)
from forestsim.sim.shield import shield_numpy

# With threads, worlds are handed out a few at a time, not in one equal share per thread: a
# world deep in the forest costs several times one at its start, so equal shares wait on the
# slower.
PARALLEL_CHUNK = 4

OUTCOMES = {RUNNING: "running", SUCCESS: "success", COLLISION: "collision",
            OUT_OF_BOUNDS: "out_of_bounds", TIMEOUT: "timeout"}
__all__ = ["COLLISION", "K_NEAR", "OUTCOMES", "OUT_OF_BOUNDS", "RUNNING", "SUCCESS",
           "TIMEOUT", "BatchWorld", "Revolution"]


@dataclass
class Revolution:
    """One simulated revolution for a subset of worlds (sensor convention)."""

    angle_cw_deg: np.ndarray  # (S, M) reported angles
    distance_m: np.ndarray  # (S, M), 0 = invalid
    # (S, M) uint8 on the RPLIDAR SDK's 0..255 scale, 0 = no return; None without
    # sensor.return_model
    quality: np.ndarray | None = None


class BatchWorld:
    """``n`` worlds stepped together. ``threads=True`` spreads the compiled world loop over
    numba's threads (``NUMBA_NUM_THREADS``); the default is one thread, since a learner
    usually wants the other core."""

    def __init__(self, cfg: WorldConfig, n: int, perception: PerceptionConfig | None = None,
                 threads: bool = False):
        if cfg.drone.max_speed_m_s * cfg.sensor.scan_period_s > 1.0:
            raise ValueError("max_speed × scan_period above 1 m per revolution is not supported")
        self.cfg = cfg
        self.n = n
        self.grid = GridSpec.for_config(cfg)
        s = cfg.sensor
        self.perception = perception or PerceptionConfig(
            n_beams=360, range_min_m=s.range_min_m, range_max_m=s.range_max_m,
            close_gaps_m=cfg.close_gaps_m, close_gaps_window_deg=cfg.close_gaps_window_deg,
        )
        self.sps = cfg.steps_per_scan
        C, T = self.grid.n_cells, cfg.forest.trees_per_cell[1]
        M = s.samples_per_rev
        self.tree_xy = np.full((n, C, T, 2), PAD_XY)
        self.tree_r = np.zeros((n, C, T))
        self.tree_kind = np.zeros((n, C, T), dtype=np.int8)  # forest.TRUNK / BRANCH / SHRUB
        self.pos = np.zeros((n, 2))
        self.vel = np.zeros((n, 2))
        self.vcmd = np.zeros((n, 2))
        self.hist = np.zeros((n, self.sps + 1, 2))  # poses over the current revolution
        self.steps = np.zeros(n, dtype=np.int64)
        K = self._near_len()
        self.near_xy = np.full((n, K, 2), PAD_XY)
        self.near_r = np.zeros((n, K))
        self.mount_err_deg = np.zeros(n)
        self.tau_s = np.full(n, float(cfg.drone.velocity_tau_s))
        self.delay_steps = np.zeros(n, dtype=np.int64)
        self.prev_v_req = np.zeros((n, 2))
        self.obs = np.zeros((n, self.perception.n_beams), dtype=np.float32)
        self.outcome = np.zeros(n, dtype=np.int8)
        self.min_clearance = np.full(n, np.inf)
        self.path_m = np.zeros(n)
        self.crossed_30 = np.zeros(n, dtype=bool)
        # time and path when x first passed the milestone (the paper's 30 m) without a crash
        self.milestone_x_m = 30.0
        self.t30_s = np.full(n, np.nan)
        self.path30_m = np.full(n, np.nan)
        # per-episode stream key of the revolution noise, and revolutions taken so far
        self.noise_key = np.zeros(n, dtype=np.uint64)
        self.rev_count = np.zeros(n, dtype=np.int64)
        self._rev_angle = np.zeros((n, M))
        self._rev_dist = np.zeros((n, M))
        self.accel = np.zeros((n, 2))  # the latest physics step's acceleration (the tilt)
        self.terrain_grad = np.zeros((n, 2))  # the ground's rise per metre along x, y
        self.terrain_wave = np.zeros((n, 3))  # the sinusoid's wave vector (rad/m), phase
        self._rev_quality = np.zeros((n, M), dtype=np.uint8)  # (sensor.return_model)
        # the flight controller's estimate errors (WorldConfig.estimate), per world
        self.heading_err_deg = np.zeros(n)  # estimated − true heading (CCW)
        self.vel_bias = np.zeros((n, 2))
        self.vel_meas = np.zeros((n, 2))  # the velocity input, m/s in the command frame
        self.vel_hist = np.zeros((n, cfg.velocity_delay_steps + 1, 2))
        self.est_key = np.zeros(n, dtype=np.uint64)
        self.vel_err = np.zeros((n, 2))  # the velocity error's correlated noise, m/s
        self._estimate = cfg.estimate.enabled
        self._est: kernel.Estimate | None = None
        self._reward = np.zeros(n)
        self._scanned = np.zeros(n, dtype=bool)
        self.threads = threads
        self._p: kernel.Params | None = None
        self._s: kernel.State | None = None
        p = self._params()  # sample j's nominal body offset from the mount: sign·j·res
        off = np.deg2rad(p.sign * p.res_deg * np.arange(M))
        self._ray_cos, self._ray_sin = np.cos(off), np.sin(off)
        # the daemon's LiDAR velocity trim (WorldConfig.lidar_trim), per world, m/s body FLU
        self.trim = np.zeros((n, 2))
        self._odo = OdometryConfig()
        self._trims = [VelocityTrim(self._odo) for _ in range(n)] if cfg.lidar_trim else []
        self.last_rev: Revolution | None = None  # the latest revolution, for worlds
        self.last_rev_idx = np.zeros(0, dtype=np.int64)  # ... last_rev_idx

    def _params(self) -> kernel.Params:
        """The kernel's scalars (cached; ``milestone_x_m`` may be set after construction)."""
        if self._p is None or self._p.milestone_x != self.milestone_x_m:
            self._p = self._make_params()
        return self._p

    def _make_params(self) -> kernel.Params:
        cfg, s, d, t, g = self.cfg, self.cfg.sensor, self.cfg.drone, self.cfg.task, self.grid
        return kernel.Params(
            dt=float(d.dt_s), max_speed=float(d.max_speed_m_s), max_acc=float(d.max_acc_m_s2),
            drone_radius=float(d.drone_radius_m), px4=d.vehicle == "px4",
            delayed=d.max_action_delay_steps > 0, action_repeat=int(cfg.action_repeat),
            sps=int(self.sps), max_steps=round(t.max_time_s / d.dt_s),
            goal_x=float(t.goal_x_m), milestone_x=float(self.milestone_x_m),
            half_width=float(t.corridor_half_width_m), x_min=float(t.x_min_m),
            near_tree_m=float(t.near_tree_m), r_near=float(t.reward_near_tree),
            near_graded=bool(t.near_tree_graded),
            r_collision=float(t.reward_collision), r_off_centre=float(t.reward_off_centre),
            r_speed=float(t.reward_speed), r_backward=float(t.reward_backward_factor),
            samples=int(s.samples_per_rev), res_deg=360.0 / s.samples_per_rev,
            range_max=float(s.range_max_m), noise_std=float(s.noise_std_m),
            dropout=float(s.dropout_prob), jitter_deg=float(s.angle_jitter_deg),
            random_phase=bool(s.random_phase), per_rev_timing=bool(s.per_rev_timing),
            mount_yaw_deg=float(self.perception.mount_yaw_deg),
            sign=1.0 if self.perception.upside_down else -1.0,
            x0=float(g.x0), y0=float(g.y0), cell=float(g.cell), nx=int(g.nx), ny=int(g.ny),
            ground=bool(s.ground_returns), altitude=float(s.altitude_m),
            tilt=bool(s.tilt_from_acceleration),
            undulation=float(cfg.forest.terrain_undulation_m),
            return_model=bool(s.return_model), range_min=float(s.range_min_m),
            ret_full=float(s.return_range_full_m), ret_at_max=float(s.return_prob_at_max),
            ret_width_deg=float(s.return_width_full_deg),
            ret_width_sin=float(np.sin(np.deg2rad(s.return_width_full_deg) / 2.0)),
            ret_ground_full=float(s.return_ground_full_m),
            near_keep=self._near_keep(),
        )

    def _near_len(self) -> int:
        """The near-tree list's length: K_NEAR, or with the obstacle shapes on room for every
        circle within :meth:`_near_keep` — a shrub's twigs over that disc (one per grid
        square, so at most the squares it touches) and two branches' chains across it."""
        fc = self.cfg.forest
        if not fc.shaped:
            return K_NEAR
        keep = self._near_keep()
        twigs = 0.0
        if fc.shrubs_per_cell[1] > 0:
            side = 1.0 / math.sqrt(fc.shrub_density_per_m2)
            twigs = math.pi * (keep + side * math.sqrt(2.0)) ** 2 / side ** 2
        chains = 2.0 * (2.0 * keep / (CHAIN_STEP * fc.branch_radius_m[0]) + 1.0) \
            if fc.branch_prob > 0 else 0.0
        return max(K_NEAR_SHAPED, K_NEAR + math.ceil(twigs + chains))

    def _near_keep(self) -> float:
        """With the obstacle shapes on, the near-tree list keeps every circle the drone's body
        can reach before the next revolution, and within the near-tree reward's distance of
        it: the speed limit twice over (margin for a flown velocity error) for one scan
        period, plus its radius and ``near_tree_m``. Off: the K_NEAR nearest only."""
        cfg = self.cfg
        if not cfg.forest.shaped:
            return -np.inf
        d, t = cfg.drone, cfg.task
        return float(2.0 * d.max_speed_m_s * cfg.sensor.scan_period_s + d.drone_radius_m
                     + max(t.near_tree_m, 0.0) + 0.01)

    # the arrays the compiled kernel reads and writes in place (State's fields, in order)
    _KERNEL_ARRAYS = ("pos", "vel", "vcmd", "prev_v_req", "hist", "steps", "outcome",
                      "min_clearance", "path_m", "crossed_30", "t30_s", "path30_m", "tau_s",
                      "delay_steps", "near_xy", "near_r", "tree_xy", "tree_r", "mount_err_deg",
                      "noise_key", "rev_count", "_rev_angle", "_rev_dist", "_ray_cos",
                      "_ray_sin", "accel", "terrain_grad",
                      "terrain_wave", "_rev_quality")
    # ... and those of its Estimate (after its scalars), when the estimate errors are on
    _ESTIMATE_ARRAYS = ("heading_err_deg", "vel_bias", "vel_meas", "vel_hist", "est_key",
                        "vel_err")

    def __setattr__(self, name: str, value) -> None:
        # The kernel's State holds these very arrays: rebinding one would leave it stepping
        # the old array. Assign into them instead (``world.pos[i] = ...``).
        if name in BatchWorld._KERNEL_ARRAYS + BatchWorld._ESTIMATE_ARRAYS \
                and name in self.__dict__:
            raise AttributeError(f"BatchWorld.{name} is shared with the compiled step: assign "
                                 f"into it ({name}[...] = ...) instead of rebinding it")
        super().__setattr__(name, value)

    def _state(self) -> kernel.State:
        """The kernel's view of the arrays (built once: they are only ever updated in place)."""
        if self._s is None:
            self._s = self._make_state()
        return self._s

    def _make_state(self) -> kernel.State:
        return kernel.State(*(getattr(self, name) for name in BatchWorld._KERNEL_ARRAYS))

    def _estimate_state(self) -> kernel.Estimate | None:
        """The kernel's view of the estimate errors; ``None`` when they are off."""
        if not self._estimate:
            return None
        if self._est is None:
            e, dt = self.cfg.estimate, self.cfg.drone.dt_s
            markov = e.velocity_error_tau_s > 0 and e.velocity_noise_std_m_s > 0
            phi = float(np.exp(-dt / e.velocity_error_tau_s)) if markov else 0.0
            lat = float(e.velocity_noise_lateral_scale)
            innov = float(e.velocity_noise_std_m_s * np.sqrt(1.0 - phi * phi)) if markov else 0.0
            self._est = kernel.Estimate(
                float(e.velocity_noise_std_m_s), lat * float(e.velocity_noise_std_m_s),
                int(self.cfg.velocity_delay_steps),
                float(e.heading_drift_deg_per_sqrt_s * np.sqrt(dt)),
                bool(e.flown), bool(markov), phi, innov, lat * innov,
                *(getattr(self, name) for name in BatchWorld._ESTIMATE_ARRAYS))
        return self._est

    # ------------------------------------------------------------------ reset
    def reset_env(self, i: int, seed: np.random.SeedSequence | int) -> None:
        self.reset_envs([i], [seed])

    def reset_envs(self, idx, seeds) -> None:
        """New episodes for worlds ``idx`` (one seed each), with their first revolutions."""
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        for i, seed in zip(idx.tolist(), seeds):
            self._reset_state(i, seed)
        if len(idx):
            self._scan(idx)
            if self._estimate:
                kernel.measure_velocities(idx, self._state(), self._estimate_state())
            if self._trims:
                self.trim[idx] = 0.0
                for i in idx.tolist():
                    self._trims[i].reset()
                self._update_trims(idx)

    def _reset_state(self, i: int, seed: np.random.SeedSequence | int) -> None:
        ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        forest_ss, noise_ss = ss.spawn(2)
        forest = generate_forest(self.cfg, np.random.default_rng(forest_ss))
        slots = forest.r.shape[1]
        if slots > self.tree_r.shape[2]:
            self._grow_trees(slots + slots // 4)
        self.tree_xy[i] = PAD_XY
        self.tree_r[i] = 0.0
        self.tree_kind[i] = 0
        self.tree_xy[i, :, :slots] = forest.xy
        self.tree_r[i, :, :slots] = forest.r
        self.tree_kind[i, :, :slots] = forest.kind
        rng = np.random.default_rng(noise_ss)
        self.pos[i] = 0.0
        self.vel[i] = 0.0
        self.vcmd[i] = 0.0
        self.hist[i] = 0.0
        self.steps[i] = 0
        self.outcome[i] = RUNNING
        self.min_clearance[i] = np.inf
        self.path_m[i] = 0.0
        self.crossed_30[i] = False
        self.t30_s[i] = np.nan
        self.path30_m[i] = np.nan
        std = self.cfg.sensor.mount_yaw_error_deg
        self.mount_err_deg[i] = rng.normal(0.0, std) if std > 0 else 0.0
        dc = self.cfg.drone
        if dc.velocity_tau_range_s is not None:
            self.tau_s[i] = rng.uniform(*dc.velocity_tau_range_s)
        if dc.max_action_delay_steps > 0:
            self.delay_steps[i] = rng.integers(0, dc.max_action_delay_steps + 1)
        self.prev_v_req[i] = 0.0
        self.noise_key[i] = rng.integers(0, 2**64, dtype=np.uint64)
        self.rev_count[i] = 0
        self.accel[i] = 0.0  # at rest, level
        fc, key, c = self.cfg.forest, self.noise_key[i], kernel.TERRAIN_DRAW
        # the terrain's directions and phase: the episode's own stream, counter-based
        up = 2.0 * np.pi * kernel.uniform(key, c)
        self.terrain_grad[i] = fc.terrain_grade * np.cos(up), fc.terrain_grade * np.sin(up)
        along = 2.0 * np.pi * kernel.uniform(key, c - 1)
        k = 2.0 * np.pi / fc.terrain_wavelength_m
        self.terrain_wave[i] = (k * np.cos(along), k * np.sin(along),
                                2.0 * np.pi * kernel.uniform(key, c - 2))
        if self._estimate:  # from the episode's own stream, drawn whichever errors are on
            est = self.cfg.estimate
            erng = np.random.default_rng(ss.spawn(1)[0])
            z = erng.standard_normal(3)
            self.vel_bias[i] = est.velocity_bias_std_m_s * z[:2]
            self.heading_err_deg[i] = est.heading_error_std_deg * z[2]
            self.est_key[i] = erng.integers(0, 2**64, dtype=np.uint64)
            kernel.start_velocity_error(i, self._estimate_state())  # at rest

    def _grow_trees(self, T: int) -> None:
        """Room for ``T`` circles per cell (the obstacle shapes need more than the trees per
        cell): the tree arrays are reallocated and the kernel's view rebuilt."""
        n, C, T0 = self.tree_r.shape
        xy = np.full((n, C, T, 2), PAD_XY)
        r = np.zeros((n, C, T))
        kind = np.zeros((n, C, T), dtype=np.int8)
        xy[:, :, :T0], r[:, :, :T0], kind[:, :, :T0] = self.tree_xy, self.tree_r, self.tree_kind
        self.__dict__.update(tree_xy=xy, tree_r=r, tree_kind=kind)
        self._s = None

    def forest_of(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """World ``i``'s obstacle circles: centres (m, 2) and radii (m,)."""
        m = self.tree_r[i] > 0
        return self.tree_xy[i][m], self.tree_r[i][m]

    def kinds_of(self, i: int) -> np.ndarray:
        """The kind of each circle of :meth:`forest_of` (same order): int8 ``forest.TRUNK``,
        ``BRANCH`` or ``SHRUB``."""
        return self.tree_kind[i][self.tree_r[i] > 0]

    def _kernel(self, serial, parallel, *args) -> None:
        """A batch loop of the kernel: ``serial``, or with threads its ``parallel`` build."""
        if not self.threads:
            serial(*args)
            return
        with numba.parallel_chunksize(PARALLEL_CHUNK):
            parallel(*args)

    # ------------------------------------------------------------------ sensing
    def _scan(self, idx: np.ndarray) -> None:
        """Take a revolution for worlds ``idx`` now: refresh their near trees and observation."""
        idx = np.asarray(idx, dtype=np.int64)
        self._kernel(kernel.scan_worlds, kernel.scan_worlds_parallel, idx, self._params(),
                     self._state())
        self._perceive(idx)

    def _perceive(self, idx: np.ndarray) -> None:
        """The revolutions just taken by worlds ``idx`` → their observations (flightd code)."""
        rev = Revolution(self._rev_angle[idx], self._rev_dist[idx],
                         self._rev_quality[idx] if self.cfg.sensor.return_model else None)
        self.last_rev = rev
        self.last_rev_idx = idx
        self.obs[idx] = scan_to_observation(rev.angle_cw_deg, rev.distance_m, self.perception,
                                            close_rows, bin_fill_rows)

    def _update_trims(self, idx: np.ndarray) -> None:
        """Worlds ``idx`` just took a revolution: their trims take it in, with the velocity
        the flight controller reports now, as the daemon's do (flightd.odometry)."""
        pc, dt = self.perception, self.cfg.drone.dt_s
        vel = self.vel_meas if self._estimate else self.vel
        for i in idx.tolist():
            pts = scan_points(self._rev_angle[i], self._rev_dist[i], self._odo,
                              pc.mount_yaw_deg, pc.upside_down, pc.range_min_m)
            self.trim[i] = self._trims[i].update(pts, float(self.steps[i]) * dt,
                                                 (float(vel[i, 0]), float(vel[i, 1])))

    @property
    def obs_size(self) -> int:
        return self.perception.n_beams + (2 if self.cfg.observe_velocity else 0)

    def observation(self) -> np.ndarray:
        """The agent's observation: the latest revolution's (held between revolutions),
        plus the body velocity / max_speed when ``observe_velocity`` — the true one, or
        the flight controller's estimate of it (``vel_meas``) when ``cfg.estimate`` is on."""
        if not self.cfg.observe_velocity:
            return self.obs.copy()
        vel = self.vel_meas if self._estimate else self.vel
        if self._trims:
            vel = vel - self.trim
        v = np.clip(vel / self.cfg.drone.max_speed_m_s, -1.0, 1.0).astype(np.float32)
        return np.concatenate([self.obs, v], axis=1)

    N_CRITIC = 3

    def critic_state(self) -> np.ndarray:
        """Privileged state for an asymmetric critic: x / goal, y / half width, t / max t."""
        t = self.cfg.task
        return np.stack([
            np.clip(self.pos[:, 0] / t.goal_x_m, -1.0, 2.0),
            np.clip(self.pos[:, 1] / t.corridor_half_width_m, -1.5, 1.5),
            self.steps * self.cfg.drone.dt_s / t.max_time_s,
        ], axis=1).astype(np.float32)

    # ------------------------------------------------------------------ dynamics
    def step(self, actions: np.ndarray):
        """Advance all running worlds by ``action_repeat`` physics steps.

        Returns ``(obs, reward, terminated, truncated)``; finished worlds are frozen
        (zero reward) until :meth:`reset_env`.
        """
        cfg, dc = self.cfg, self.cfg.drone
        a = np.ascontiguousarray(np.asarray(actions, dtype=np.float64).reshape(self.n, 2))
        if not np.isfinite(a).all():  # a diverged policy: say so, do not fly NaN
            bad = np.flatnonzero(~np.isfinite(a).all(axis=1)).tolist()
            raise ValueError(f"actions must be finite; worlds {bad[:10]} got NaN or inf")
        if cfg.shield is not None:
            a = shield_numpy(self.observation(), np.clip(a, -1.0, 1.0), cfg.shield,
                             self.perception.n_beams, self.perception.half_range_m,
                             dc.max_speed_m_s, cfg.observe_velocity)
        if self._trims:  # the daemon adds its trim after the policy (and its shield)
            a = np.clip(a, -1.0, 1.0) + self.trim / dc.max_speed_m_s
        # the kernel clips each action to the box, scales it and limits the speed's norm
        self._kernel(kernel.advance, kernel.advance_parallel, self._params(), self._state(), a,
                     self._reward, self._scanned, self._estimate_state())
        due = np.flatnonzero(self._scanned)
        if len(due):
            self._perceive(due)
            if self._trims:
                self._update_trims(due[self.outcome[due] == RUNNING])
        reward = self._reward.copy()
        terminated = (self.outcome != RUNNING) & (self.outcome != TIMEOUT)
        truncated = self.outcome == TIMEOUT
        return self.observation(), reward, terminated, truncated
