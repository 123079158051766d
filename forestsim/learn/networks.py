"""Feature extractors for the policy and value networks.

``"mlp"`` (the paper's): the observation goes straight into the MLPs.
``"cnn"``: a small circular 1-D convolution over the beams first. Why: a tree at 30°
and a tree at 40° should mean nearly the same thing, and a convolution shares its
weights across bearings, where an MLP must learn every bearing separately. The scan
wraps at 360°, so padding is circular. Any extra inputs after the beams (the measured
velocity) bypass the convolution and join the flattened features.
``"proximity"``: the observation as it is, plus each beam's proximity
``max(0, 1 − r / reach)`` (r in metres, from the observation itself). Why: in the contract's
``(r − 8) / 8`` a trunk at 0.6 m and one at 2 m differ by 0.18 of the input's span of 2,
while the open beams at +1 dominate every first-layer sum; as proximity they differ by 0.35
of 1, and open beams read 0. The transform is a fixed part of the network, so an exported
policy still takes the contract's observation.
"""

from __future__ import annotations

import gymnasium as gym
import torch
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from torch import nn


class CircularConv1d(nn.Module):
    def __init__(self, c_in: int, c_out: int, k: int, stride: int) -> None:
        super().__init__()
        self.pad = k // 2
        self.conv = nn.Conv1d(c_in, c_out, k, stride=stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        p = self.pad
        x = torch.cat([x[..., -p:], x, x[..., :p]], dim=-1) if p else x
        return self.conv(x)


class ScanCNN(BaseFeaturesExtractor):
    def __init__(self, observation_space: gym.spaces.Box, n_beams: int = 360,
                 pool: int = 4, channels: tuple[int, ...] = (16, 16),
                 features_dim: int = 128) -> None:
        super().__init__(observation_space, features_dim)
        self.n_beams = n_beams
        self.n_extra = int(observation_space.shape[0]) - n_beams
        # min-pool neighbouring beams first (the nearest return of each sector is what
        # matters for avoidance), as a max-pool of the negated scan
        self.pool = pool
        layers: list[nn.Module] = []
        c_prev, length = 1, n_beams // pool
        for i, c in enumerate(channels):
            k = 7 if i == 0 else 5
            layers += [CircularConv1d(c_prev, c, k, stride=2), nn.ReLU()]
            length = (length + 2 * (k // 2) - k) // 2 + 1
            c_prev = c
        self.conv = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.Linear(c_prev * length + self.n_extra, features_dim),
                                  nn.ReLU())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        scan = obs[:, : self.n_beams].unsqueeze(1)
        if self.pool > 1:
            scan = -nn.functional.max_pool1d(-scan, self.pool)
        z = self.conv(scan).flatten(1)
        if self.n_extra:
            z = torch.cat([z, obs[:, self.n_beams:]], dim=1)
        return self.head(z)


class ActorMask(BaseFeaturesExtractor):
    """The actor's view: the observation with the critic-only inputs (the last
    ``n_privileged``) set to zero, so the actor cannot depend on them."""

    def __init__(self, observation_space: gym.spaces.Box, n_privileged: int) -> None:
        n = int(observation_space.shape[0])
        super().__init__(observation_space, n)
        mask = torch.ones(n)
        mask[n - n_privileged:] = 0.0
        self.register_buffer("mask", mask)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return obs.flatten(1) * self.mask


class Proximity(BaseFeaturesExtractor):
    """The observation (its last ``n_privileged`` inputs zeroed, as :class:`ActorMask`
    does) followed by the first ``n_beams`` inputs as proximities ``max(0, 1 − r / reach_m)``,
    ``r = (x + 1) · half_range_m`` the beam's range in metres."""

    def __init__(self, observation_space: gym.spaces.Box, n_beams: int = 360,
                 half_range_m: float = 8.0, reach_m: float = 4.0,
                 n_privileged: int = 0) -> None:
        n = int(observation_space.shape[0])
        super().__init__(observation_space, n + n_beams)
        if not 0.0 < reach_m <= 2.0 * half_range_m:
            raise ValueError(f"proximity reach must be in (0, {2 * half_range_m:g}] m, "
                             f"not {reach_m!r}")
        self.n_beams = n_beams
        # r / reach = (x + 1) · h / reach: one scale and one offset on the input
        self.scale = half_range_m / reach_m
        mask = torch.ones(n)
        if n_privileged:
            mask[n - n_privileged:] = 0.0
        self.register_buffer("mask", mask)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.flatten(1) * self.mask
        near = torch.clamp(1.0 - (x[:, : self.n_beams] + 1.0) * self.scale, min=0.0)
        return torch.cat([x, near], dim=1)


def bound_mean(policy: ActorCriticPolicy) -> None:
    """The Gaussian's mean through tanh, so it stays inside the action box. Why: unbounded,
    PPO's mean runs past the box (measured: median forward command 1.4, a quarter above
    2.0, where the vehicle flies 1.0), every sample there is clipped to the same command, and
    the gradient that would slow the drone down is gone. The Linear stays inside, so the
    optimiser already holds its parameters; an export takes ``action_net`` whole."""
    policy.action_net = nn.Sequential(policy.action_net, nn.Tanh())


class BoundedMeanPolicy(ActorCriticPolicy):
    """SB3's MLP policy with :func:`bound_mean`."""

    def _build(self, lr_schedule) -> None:
        super()._build(lr_schedule)
        bound_mean(self)


class AsymmetricActorCriticPolicy(ActorCriticPolicy):
    """The critic sees the whole observation, the actor all but the last ``n_privileged``
    inputs; with ``proximity`` (the :class:`Proximity` keyword arguments but
    ``n_privileged``) both see the beams' proximities as well; ``bounded_mean``:
    :func:`bound_mean`."""

    def __init__(self, *args, n_privileged: int = 3, proximity: dict | None = None,
                 bounded_mean: bool = False, **kwargs) -> None:
        self.n_privileged = n_privileged
        self.proximity = proximity
        self.bounded_mean = bounded_mean
        kwargs["share_features_extractor"] = False
        super().__init__(*args, **kwargs)

    def _build(self, lr_schedule) -> None:
        # swap in the masked actor view before the networks and the optimiser are built
        if self.proximity is not None:
            self.features_extractor = Proximity(self.observation_space, **self.proximity,
                                                n_privileged=self.n_privileged)
            self.vf_features_extractor = Proximity(self.observation_space, **self.proximity)
        else:
            self.features_extractor = ActorMask(self.observation_space, self.n_privileged)
            self.vf_features_extractor = FlattenExtractor(self.observation_space)
        self.pi_features_extractor = self.features_extractor
        self.features_dim = self.features_extractor.features_dim
        super()._build(lr_schedule)
        if self.bounded_mean:
            bound_mean(self)

    def _get_constructor_parameters(self) -> dict:
        data = super()._get_constructor_parameters()
        data["n_privileged"] = self.n_privileged
        data["proximity"] = self.proximity
        data["bounded_mean"] = self.bounded_mean
        return data
