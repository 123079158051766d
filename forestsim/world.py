"""A batch of N forest worlds stepped together in numpy.

One ``BatchWorld.step`` advances every world by ``action_repeat`` physics steps of
``dt`` (paper eqs. 1–3), checks collisions on every physics step (swept disc, no
tunnelling), adds the paper's four reward components per physics step, and takes a
LiDAR revolution every ``scan_period_s``. The revolution is produced the way the real
sensor produces it — clockwise sensor angles, metres, 0 for "no return" — and turned
into the observation by ``flightd.perception``, the same code the daemon flies with.

The drone keeps its heading along +x (the paper's drone does not yaw), so the body
frame (REP 103 FLU) and the world frame coincide; actions are body (vx, vy).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightd.frames import lidar_cw_to_body_ccw_deg
from flightd.perception import PerceptionConfig, scan_to_observation
from forestsim.config import WorldConfig
from forestsim.forest import GridSpec, generate_forest
from forestsim.raycast import cast_linear
from forestsim.shield import shield_numpy

RUNNING, SUCCESS, COLLISION, OUT_OF_BOUNDS, TIMEOUT = 0, 1, 2, 3, 4
OUTCOMES = {RUNNING: "running", SUCCESS: "success", COLLISION: "collision",
            OUT_OF_BOUNDS: "out_of_bounds", TIMEOUT: "timeout"}
K_NEAR = 16  # trees kept per world for the per-step collision test


@dataclass
class Revolution:
    """One simulated revolution for a subset of worlds (sensor convention)."""

    angle_cw_deg: np.ndarray  # (S, M) reported angles
    distance_m: np.ndarray  # (S, M), 0 = invalid


class BatchWorld:
    def __init__(self, cfg: WorldConfig, n: int, perception: PerceptionConfig | None = None):
        if cfg.drone.max_speed_m_s * cfg.sensor.scan_period_s > 1.0:
            raise ValueError("max_speed × scan_period above 1 m per revolution is not supported")
        self.cfg = cfg
        self.n = n
        self.grid = GridSpec.for_config(cfg)
        s = cfg.sensor
        self.perception = perception or PerceptionConfig(
            n_beams=360, range_min_m=s.range_min_m, range_max_m=s.range_max_m
        )
        self.sps = cfg.steps_per_scan
        C, T = self.grid.n_cells, cfg.forest.trees_per_cell[1]
        self.tree_xy = np.zeros((n, C, T, 2))
        self.tree_r = np.zeros((n, C, T))
        self.pos = np.zeros((n, 2))
        self.vel = np.zeros((n, 2))
        self.vcmd = np.zeros((n, 2))
        self.hist = np.zeros((n, self.sps + 1, 2))  # poses over the current revolution
        self.steps = np.zeros(n, dtype=np.int64)
        self.near_xy = np.zeros((n, K_NEAR, 2))
        self.near_r = np.zeros((n, K_NEAR))
        self.mount_err_deg = np.zeros(n)
        self.tau_s = np.full(n, cfg.drone.velocity_tau_s)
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
        self.rngs: list[np.random.Generator] = [np.random.default_rng(i) for i in range(n)]
        self.last_rev: Revolution | None = None  # the latest revolution, for worlds
        self.last_rev_idx = np.zeros(0, dtype=np.int64)  # ... last_rev_idx

    # ------------------------------------------------------------------ reset
    def reset_env(self, i: int, seed: np.random.SeedSequence | int) -> None:
        self.reset_envs([i], [seed])

    def reset_envs(self, idx, seeds) -> None:
        """New episodes for worlds ``idx`` (one seed each), their first revolutions taken
        in one batched cast — the same draws, per world, as one ``reset_env`` at a time."""
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        for i, seed in zip(idx.tolist(), seeds):
            self._reset_state(i, seed)
        if len(idx):
            self._scan(idx)

    def _reset_state(self, i: int, seed: np.random.SeedSequence | int) -> None:
        ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        forest_ss, noise_ss = ss.spawn(2)
        forest = generate_forest(self.cfg, np.random.default_rng(forest_ss))
        self.tree_xy[i] = forest.xy
        self.tree_r[i] = forest.r
        self.rngs[i] = np.random.default_rng(noise_ss)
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
        self.mount_err_deg[i] = self.rngs[i].normal(0.0, std) if std > 0 else 0.0
        dc = self.cfg.drone
        if dc.velocity_tau_range_s is not None:
            self.tau_s[i] = self.rngs[i].uniform(*dc.velocity_tau_range_s)
        if dc.max_action_delay_steps > 0:
            self.delay_steps[i] = self.rngs[i].integers(0, dc.max_action_delay_steps + 1)
        self.prev_v_req[i] = 0.0

    def forest_of(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        m = self.tree_r[i] > 0
        return self.tree_xy[i][m], self.tree_r[i][m]

    # ------------------------------------------------------------------ sensing
    def _gather(self, idx: np.ndarray, at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Trees of the 3×3 cells around ``at`` (S, 2) for worlds ``idx``."""
        g = self.grid
        ix, iy = g.cell_of(at[:, 0], at[:, 1])
        d = np.array([-1, 0, 1])
        cx = np.clip(ix[:, None, None] + d[None, :, None], 0, g.nx - 1)
        cy = np.clip(iy[:, None, None] + d[None, None, :], 0, g.ny - 1)
        cells = (cx * g.ny + cy).reshape(len(idx), 9)
        xy = self.tree_xy[idx[:, None], cells].reshape(len(idx), -1, 2)
        r = self.tree_r[idx[:, None], cells].reshape(len(idx), -1)
        return xy, r

    def _scan(self, idx: np.ndarray) -> None:
        """Take a revolution for worlds ``idx``: refresh their observation and near trees."""
        sc = self.cfg.sensor
        S, M = len(idx), sc.samples_per_rev
        res = 360.0 / M
        now = self.hist[idx, -1]
        xy, r = self._gather(idx, now)
        # near trees for the collision test until the next revolution
        clear = np.hypot(xy[..., 0] - now[:, 0:1], xy[..., 1] - now[:, 1:2]) - r
        clear = np.where(r > 0, clear, np.inf)
        k = np.argpartition(clear, K_NEAR - 1, axis=1)[:, :K_NEAR]
        rows = np.arange(S)[:, None]
        self.near_xy[idx] = xy[rows, k]
        self.near_r[idx] = r[rows, k]

        draws = np.stack([self.rngs[i].random(5 * M + 1) for i in idx])
        u = draws[:, : 5 * M].reshape(S, M, 5)  # uniform noise for this revolution
        phase = draws[:, -1] * res if sc.random_phase else np.zeros(S)
        j = np.arange(M)
        true_cw = phase[:, None] + j[None, :] * res
        if sc.angle_jitter_deg > 0:
            true_cw = true_cw + (u[..., 0] - 0.5) * sc.angle_jitter_deg
            reported_cw = true_cw + (u[..., 1] - 0.5) * sc.angle_jitter_deg
        else:
            reported_cw = true_cw
        mount_true = self.perception.mount_yaw_deg + self.mount_err_deg[idx]
        body_deg = lidar_cw_to_body_ccw_deg(
            true_cw, 0.0, self.perception.upside_down
        ) + mount_true[:, None]
        angles = np.deg2rad(body_deg)
        hist = self.hist[idx]
        if sc.per_rev_timing:
            # the revolution sweeps clockwise from 0° over the last scan period
            f = np.clip(np.mod(true_cw, 360.0) / 360.0, 0.0, 1.0) * self.sps
            i0 = np.minimum(np.floor(f).astype(np.int64), self.sps - 1)
            w = (f - i0)[..., None]
            rows_s = np.arange(S)[:, None]
            p0 = hist[rows_s, i0]  # (S, M, 2)
            p1 = hist[rows_s, i0 + 1]
            origins = p0 * (1 - w) + p1 * w
            mid = 0.5 * (hist[:, 0] + hist[:, -1])
            move = 0.5 * np.hypot(*(hist[:, -1] - hist[:, 0]).T) + 1e-6
        else:
            origins, mid, move = None, now, 0.0
        sign = 1.0 if self.perception.upside_down else -1.0

        # nominal: body = mount + sign·cw, cw = phase + j·res; true angles stray at most
        # jitter/2 from nominal
        margin = 0.5 * sc.angle_jitter_deg / res + 1e-9
        rng_m = cast_linear(mid, move, origins, angles, mount_true, phase, sign, res, margin,
                            xy, r, sc.range_max_m)
        dist = np.where(np.isfinite(rng_m), rng_m, 0.0)
        if sc.noise_std_m > 0:
            g = np.sqrt(-2.0 * np.log(np.maximum(u[..., 2], 1e-12))) * np.cos(2 * np.pi * u[..., 3])
            dist = np.where(dist > 0, np.maximum(dist + sc.noise_std_m * g, 0.01), 0.0)
            dist[dist > sc.range_max_m] = 0.0
        if sc.dropout_prob > 0:
            dist = np.where(u[..., 4] < sc.dropout_prob, 0.0, dist)
        reported = np.mod(reported_cw, 360.0)
        self.last_rev = Revolution(reported, dist)
        self.last_rev_idx = idx
        self.obs[idx] = scan_to_observation(reported, dist, self.perception)

    @property
    def obs_size(self) -> int:
        return self.perception.n_beams + (2 if self.cfg.observe_velocity else 0)

    def observation(self) -> np.ndarray:
        """The agent's observation: the latest revolution's (held between revolutions),
        plus the current body velocity / max_speed when ``observe_velocity``."""
        if not self.cfg.observe_velocity:
            return self.obs.copy()
        v = np.clip(self.vel / self.cfg.drone.max_speed_m_s, -1.0, 1.0).astype(np.float32)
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
        cfg, dc, tc = self.cfg, self.cfg.drone, self.cfg.task
        a = np.clip(np.asarray(actions, dtype=np.float64).reshape(self.n, 2), -1.0, 1.0)
        if cfg.shield is not None:
            a = shield_numpy(self.observation(), a, cfg.shield, self.perception.n_beams,
                             self.perception.half_range_m, dc.max_speed_m_s,
                             cfg.observe_velocity)
        v_req = a * dc.max_speed_m_s
        nrm = np.hypot(v_req[:, 0], v_req[:, 1])
        over = nrm > dc.max_speed_m_s
        v_req[over] *= (dc.max_speed_m_s / nrm[over])[:, None]
        reward = np.zeros(self.n)
        dt = dc.dt_s
        with np.errstate(divide="ignore", over="ignore"):
            alpha = np.where(self.tau_s > 0, 1.0 - np.exp(-dt / np.maximum(self.tau_s, 1e-9)),
                             1.0)[:, None]
        max_steps = round(tc.max_time_s / dt)
        delayed = dc.max_action_delay_steps > 0
        px4 = dc.vehicle == "px4"
        step_dv = dc.max_acc_m_s2 * dt * cfg.action_repeat  # per decision
        for k in range(cfg.action_repeat):
            act = self.outcome == RUNNING
            if not act.any():
                break
            if px4:
                # the daemon rate-limits the command once, when the decision takes effect;
                # PX4 then tracks it with its lag and no further limit
                now_on = act & (np.minimum(self.delay_steps, cfg.action_repeat - 1) == k)
                if now_on.any():
                    d = v_req - self.vcmd
                    dn = np.hypot(d[:, 0], d[:, 1])
                    sc = np.minimum(1.0, step_dv / np.maximum(dn, 1e-12))
                    self.vcmd = np.where(now_on[:, None], self.vcmd + d * sc[:, None],
                                         self.vcmd)
                acc = alpha * (self.vcmd - self.vel) / dt
            else:
                target = np.where((self.delay_steps > k)[:, None], self.prev_v_req, v_req) \
                    if delayed else v_req
                self.vcmd = np.where(act[:, None], self.vcmd + alpha * (target - self.vcmd),
                                     self.vcmd)
                acc = (self.vcmd - self.vel) / dt
                an = np.hypot(acc[:, 0], acc[:, 1])
                big = an > dc.max_acc_m_s2
                acc[big] *= (dc.max_acc_m_s2 / an[big])[:, None]
            acc[~act] = 0.0
            v_new = self.vel + acc * dt
            v_new[~act] = self.vel[~act]
            p_new = self.pos + v_new * dt + 0.5 * acc * dt * dt
            p_new[~act] = self.pos[~act]
            # swept collision against the near trees
            seg = p_new - self.pos
            seg2 = np.maximum((seg * seg).sum(1), 1e-18)
            wx = self.near_xy[..., 0] - self.pos[:, 0:1]
            wy = self.near_xy[..., 1] - self.pos[:, 1:2]
            tt = np.clip((wx * seg[:, 0:1] + wy * seg[:, 1:2]) / seg2[:, None], 0.0, 1.0)
            ddx = wx - tt * seg[:, 0:1]
            ddy = wy - tt * seg[:, 1:2]
            hit_d = np.hypot(ddx, ddy) - self.near_r - dc.drone_radius_m
            collided = act & (np.where(self.near_r > 0, hit_d, np.inf).min(1) <= 0.0)
            ex = self.near_xy[..., 0] - p_new[:, 0:1]
            ey = self.near_xy[..., 1] - p_new[:, 1:2]
            clearance = np.where(
                self.near_r > 0, np.hypot(ex, ey) - self.near_r - dc.drone_radius_m, np.inf
            ).min(1)
            self.path_m += np.where(act, np.sqrt(seg2) * (seg2 > 1e-17), 0.0)
            self.pos, self.vel = p_new, v_new
            self.steps[act] += 1
            self.min_clearance = np.where(act, np.minimum(self.min_clearance, clearance),
                                          self.min_clearance)
            # the paper's four reward components, per physics step
            vx = self.vel[:, 0]
            r = tc.reward_speed * vx * np.where(vx < 0, tc.reward_backward_factor, 1.0)
            r = r + tc.reward_off_centre * np.abs(self.pos[:, 1])
            r = r + np.where(clearance < tc.near_tree_m, tc.reward_near_tree, 0.0)
            r = r + np.where(collided, tc.reward_collision, 0.0)
            reward += np.where(act, r, 0.0)
            # termination, most serious first
            x, y = self.pos[:, 0], self.pos[:, 1]
            first30 = act & ~collided & ~self.crossed_30 & (x >= self.milestone_x_m)
            if first30.any():
                self.crossed_30 |= first30
                self.t30_s[first30] = self.steps[first30] * dt
                self.path30_m[first30] = self.path_m[first30]
            oob = (np.abs(y) > tc.corridor_half_width_m) | (x < tc.x_min_m)
            new = np.where(collided, COLLISION,
                  np.where(x >= tc.goal_x_m, SUCCESS,
                  np.where(oob, OUT_OF_BOUNDS,
                  np.where(self.steps >= max_steps, TIMEOUT, RUNNING))))
            self.outcome = np.where(act, new, self.outcome).astype(np.int8)
            # revolution bookkeeping
            self.hist[act] = np.roll(self.hist[act], -1, axis=1)
            self.hist[act, -1] = self.pos[act]
            due = np.nonzero(act & (self.steps % self.sps == 0))[0]
            if len(due):
                self._scan(due)
        self.prev_v_req = v_req
        terminated = (self.outcome != RUNNING) & (self.outcome != TIMEOUT)
        truncated = self.outcome == TIMEOUT
        return self.observation(), reward, terminated, truncated
