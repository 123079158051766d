"""Feature extractors for the policy and value networks.

``"mlp"`` (the paper's): the observation goes straight into the MLPs.
``"cnn"``: a small circular 1-D convolution over the beams first. Why: a tree at 30°
and a tree at 40° should mean nearly the same thing, and a convolution shares its
weights across bearings, where an MLP must learn every bearing separately. The scan
wraps at 360°, so padding is circular. Any extra inputs after the beams (the measured
velocity) bypass the convolution and join the flattened features.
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


class AsymmetricActorCriticPolicy(ActorCriticPolicy):
    def __init__(self, *args, n_privileged: int = 3, **kwargs) -> None:
        self.n_privileged = n_privileged
        kwargs["share_features_extractor"] = False
        super().__init__(*args, **kwargs)

    def _build(self, lr_schedule) -> None:
        # swap in the masked actor view before the networks and the optimiser are built
        self.features_extractor = ActorMask(self.observation_space, self.n_privileged)
        self.pi_features_extractor = self.features_extractor
        self.vf_features_extractor = FlattenExtractor(self.observation_space)
        super()._build(lr_schedule)

    def _get_constructor_parameters(self) -> dict:
        data = super()._get_constructor_parameters()
        data["n_privileged"] = self.n_privileged
        return data
