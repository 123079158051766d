"""A behaviour-cloning anchor for PPO fine-tuning: ``anchor_coef`` in TrainConfig.

Why: PPO started from a DAgger student first fits its fresh critic, and the noisy advantages
of that phase pull the actor away from what the student knew — measured, a student went from
77 % to 51 % when fine-tuned plainly. The anchor adds, to every PPO minibatch's loss,
``coef × mean ‖μ(s) − μ₀(s)‖²``: the squared distance between the actor's mean action and the
starting actor's on the minibatch's own states, so PPO may move the policy only where the
reward pays for it more than the anchor costs.

SB3's PPO has no hook for an extra loss term, so the anchor sees each minibatch's states as
PPO evaluates them (``policy.evaluate_actions``) and adds its gradient just before the
optimiser's step — after SB3's gradient-norm clip, so the clip bounds PPO's part alone.
"""

from __future__ import annotations

import copy
from typing import Any


def reference_actor(policy: Any, spec: str) -> Any:
    """A frozen copy of the SB3 ``policy`` holding the actor of ``spec`` (init_from: a run's
    .zip, or ``P.onnx#MEMBER``)."""
    from stable_baselines3 import PPO

    from forestsim.learn.warmstart import is_onnx_spec, load_onnx_actor

    ref = copy.deepcopy(policy)
    if is_onnx_spec(spec):
        load_onnx_actor(ref, spec)
    else:
        ref.load_state_dict(PPO.load(spec, device="cpu").policy.state_dict())
    for p in ref.parameters():
        p.requires_grad_(False)
    return ref.eval()


class ActorAnchor:
    """Attach to an SB3 ActorCriticPolicy (once): its PPO updates are pulled towards
    ``reference``'s actor."""

    def __init__(self, policy: Any, reference: Any, coef: float) -> None:
        import torch

        if coef <= 0:
            raise ValueError(f"anchor_coef must be > 0, got {coef}")
        self.coef = float(coef)
        self.reference = reference
        self._obs: Any = None
        evaluate = policy.evaluate_actions
        step = policy.optimizer.step

        def evaluate_actions(obs, actions, *a, **kw):
            self._obs = obs
            return evaluate(obs, actions, *a, **kw)

        def anchored_step(*a, **kw):
            if self._obs is not None and torch.is_grad_enabled():
                loss = self.loss(policy, self._obs)
                loss.backward()
                self._obs = None
            return step(*a, **kw)

        policy.evaluate_actions = evaluate_actions
        policy.optimizer.step = anchored_step

    def loss(self, policy: Any, obs: Any) -> Any:
        """``coef × mean ‖μ(obs) − μ₀(obs)‖²`` (differentiable in ``policy``)."""
        import torch

        mean = policy.get_distribution(obs).distribution.mean
        with torch.no_grad():
            ref = self.reference.get_distribution(obs).distribution.mean
        return self.coef * ((mean - ref) ** 2).sum(dim=-1).mean()
