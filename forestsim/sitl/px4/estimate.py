"""The virtual PX4's state estimate, where it differs from the truth: the velocity error and
heading error of :class:`forestsim.sim.config.EstimateConfig`, as the simulator draws them
(``forestsim.sim.kernel``), for a vehicle driven by wall-clock steps of any length.

PX4 reports its estimate (telemetry) and flies it: a body-frame setpoint is turned into
north/east with the *estimated* heading, and the velocity controller drives the *estimated*
velocity to the setpoint, so the truth settles at the setpoint less the error. The LiDAR and
the referee see the truth. The error, in the command frame (estimated heading; forward, left):
a per-flight constant bias plus, with ``velocity_error_tau_s`` > 0, a first-order Gauss–Markov
noise (std ``velocity_noise_std_m_s`` forward, × ``velocity_noise_lateral_scale`` left), else
white noise per step; the heading error is constant per flight (plus its random walk).
``velocity_delay_s`` is not modelled here: the virtual link has its own latency.
"""

from __future__ import annotations

import math

import numpy as np

from flightd.frames import body_flu_to_ned_velocity
from forestsim.sim.config import EstimateConfig


class FlownEstimate:
    """The estimate errors of one flight; :meth:`step` advances them by ``dt`` seconds."""

    def __init__(self, cfg: EstimateConfig, seed: int = 0) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        z = self.rng.standard_normal(3)
        self.bias = (cfg.velocity_bias_std_m_s * z[0], cfg.velocity_bias_std_m_s * z[1])
        self.std = (cfg.velocity_noise_std_m_s,
                    cfg.velocity_noise_std_m_s * cfg.velocity_noise_lateral_scale)
        self.markov = cfg.velocity_error_tau_s > 0
        g = self.rng.standard_normal(2) if self.markov else np.zeros(2)
        self.noise = (self.std[0] * g[0], self.std[1] * g[1])  # stationary start
        # estimated − true heading, counter-clockwise, radians
        self.heading_err = math.radians(cfg.heading_error_std_deg * z[2])

    def step(self, dt: float) -> None:
        if dt <= 0:
            return
        c = self.cfg
        g = self.rng.standard_normal(3)
        if self.markov:
            phi = math.exp(-dt / c.velocity_error_tau_s)
            k = math.sqrt(1.0 - phi * phi)
            self.noise = (phi * self.noise[0] + k * self.std[0] * g[0],
                          phi * self.noise[1] + k * self.std[1] * g[1])
        elif self.std[0] > 0 or self.std[1] > 0:
            self.noise = (self.std[0] * g[0], self.std[1] * g[1])
        if c.heading_drift_deg_per_sqrt_s > 0:
            self.heading_err += math.radians(c.heading_drift_deg_per_sqrt_s * math.sqrt(dt) * g[2])

    def velocity_error_ned(self, est_yaw: float) -> tuple[float, float]:
        """The velocity error (estimate − truth) in north/east, the command frame's error
        turned with the estimated heading ``est_yaw`` (radians clockwise from north)."""
        return body_flu_to_ned_velocity(self.bias[0] + self.noise[0],
                                        self.bias[1] + self.noise[1], math.degrees(est_yaw))


__all__ = ["FlownEstimate"]
