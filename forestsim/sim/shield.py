"""A velocity shield exported inside the policy: never approach a trunk faster than the
drone can stop.

Why: the learned students pass trunks with thin margins (median smallest clearance about
0.1 m over 1000 forests), so small differences in the vehicle's response turn near misses
into collisions — the main loss in software-in-the-loop flights. The shield is the same
idea as PX4's *Collision Prevention* (``CP_DIST``), done where our LiDAR is: for every
beam it caps the commanded velocity component towards that beam's range so that braking
at ``decel`` stops ``standoff`` short of the bark, after a reaction distance of the
*measured* approach speed × ``reaction_s`` (the vehicle's lag and the stack's latency).
Components across or away from a trunk are untouched, so the drone slides past instead of
stalling.

It uses only the observation (ranges and, when the contract has it, the measured body
velocity), runs in the exported ONNX graph after the learned actor, and is therefore what
``forestsim evaluate`` measures and what the drone flies. :func:`shield_numpy` is the
reference the graph is tested against.

Per beam j (unit vector u_j, range r_j < ``reach``), with v the command and w the measured
velocity (m/s)::

    allow_j = sqrt(2·decel·max(0, r_j − standoff − reaction_s·max(0, w·u_j)) + ε²) − ε
    excess_j = max(0, v·u_j − allow_j)

and ``iterations`` times the worst beam's excess is removed along u_j. Removing
``e ≤ v·u_j`` along u_j never lengthens v, so the result stays inside the action box.

``repel_gain_per_s`` > 0 (off by default) makes the allowance negative inside the standoff,
``allow_j = −repel·(standoff − r_j)``: there the shield *backs away* from the bark instead of
only refusing to approach. Why: a real autopilot flies its *estimated* velocity to the
setpoint, so an estimate off by 0.1 m/s is a 0.1 m/s drift that no command shows — measured
on PX4 SITL, it carried the drone into trunks the policy had stopped approaching. The range
is measured, so the repulsion corrects what the estimate cannot see. The result is clipped
to the action box.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

# sqrt(2·a·x + ε²) − ε instead of sqrt(2·a·x): 0 at x = 0 like it, within 0.01 m/s of it
# everywhere, but with a bounded slope, so float32 rounding in the actor's output cannot be
# amplified without bound near the standoff distance
_EPS = 0.01


@dataclass(frozen=True)
class ShieldConfig:
    decel_m_s2: float = 0.5
    standoff_m: float = 0.3  # body centre to bark: the 0.2 m body + 0.1 m
    reaction_s: float = 0.6
    reach_m: float = 5.0  # beams farther than this are ignored
    iterations: int = 4
    repel_gain_per_s: float = 0.0  # inside the standoff: back away at gain × depth (m/s)

    def to_dict(self) -> dict:
        return asdict(self)


def beam_units(n_beams: int) -> np.ndarray:
    """(n_beams, 2) body-FLU unit vectors of the beam centres (CCW from forward)."""
    th = np.arange(n_beams) * (2.0 * np.pi / n_beams)
    return np.stack([np.cos(th), np.sin(th)], axis=1)


def shield_numpy(obs: np.ndarray, action: np.ndarray, cfg: ShieldConfig, n_beams: int,
                 half_range_m: float, scale_m_s: float, has_velocity: bool) -> np.ndarray:
    """Reference implementation: observations (B, n_obs), actions (B, 2) in [−1, 1]."""
    obs = np.asarray(obs, dtype=np.float64)
    U = beam_units(n_beams)
    r = obs[:, :n_beams] * half_range_m + half_range_m
    w = obs[:, n_beams:n_beams + 2] * scale_m_s if has_velocity else np.zeros((len(obs), 2))
    v = np.asarray(action, dtype=np.float64) * scale_m_s
    react = np.maximum(0.0, w @ U.T) * cfg.reaction_s
    allow = np.sqrt(2.0 * cfg.decel_m_s2 * np.maximum(0.0, r - cfg.standoff_m - react)
                    + _EPS * _EPS) - _EPS
    if cfg.repel_gain_per_s > 0:
        allow = np.where(r < cfg.standoff_m, -cfg.repel_gain_per_s * (cfg.standoff_m - r), allow)
    allow = np.where(r < cfg.reach_m, allow, 1e6)
    rows = np.arange(len(v))
    for _ in range(cfg.iterations):
        excess = np.maximum(0.0, v @ U.T - allow)
        j = np.argmax(excess, axis=1)
        v = v - excess[rows, j][:, None] * U[j]
    if cfg.repel_gain_per_s > 0:
        return np.clip(v / scale_m_s, -1.0, 1.0)
    return v / scale_m_s


def shield_module(actor, cfg: ShieldConfig, n_beams: int, half_range_m: float,
                  scale_m_s: float, has_velocity: bool):
    """``actor`` (obs → action in [−1, 1]) followed by the shield, as one torch module.
    ``actor`` None: the module takes ``(obs, action)`` and shields that action."""
    import torch

    class Shielded(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.actor = actor
            # float64 inside: the worst beam is an argmax, and float32 rounding differences
            # between torch and onnxruntime would otherwise pick different beams at near ties
            self.register_buffer("U", torch.tensor(beam_units(n_beams), dtype=torch.float64))

        def forward(self, obs: torch.Tensor, action: torch.Tensor | None = None
                    ) -> torch.Tensor:
            a = (self.actor(obs) if self.actor is not None else action).double()
            obs = obs.double()
            r = obs[:, :n_beams] * half_range_m + half_range_m
            v = a * scale_m_s
            if has_velocity:
                w = obs[:, n_beams:n_beams + 2] * scale_m_s
                react = torch.relu(w @ self.U.T) * cfg.reaction_s
            else:
                react = torch.zeros_like(r)
            allow = torch.sqrt(2.0 * cfg.decel_m_s2 * torch.relu(r - cfg.standoff_m - react)
                               + _EPS * _EPS) - _EPS
            if cfg.repel_gain_per_s > 0:
                allow = torch.where(r < cfg.standoff_m,
                                    -cfg.repel_gain_per_s * (cfg.standoff_m - r), allow)
            allow = torch.where(r < cfg.reach_m, allow, torch.full_like(allow, 1e6))
            for _ in range(cfg.iterations):
                excess = torch.relu(v @ self.U.T - allow)
                e, j = torch.max(excess, dim=1)
                v = v - e[:, None] * self.U[j]
            return torch.clamp(v / scale_m_s, -1.0, 1.0).float()

    return Shielded().eval()
