"""The one-step "press" CMDP shared by the objective tests: its constrained optimum is known.

Action ``a ~ N(mu, SIGMA^2)`` (fixed sigma), reward ``-(a - A_STAR)^2`` rises with ``a`` up to
``A_STAR``, cost ``= a`` with limit ``LIMIT``: ``E[cost] = mu <= LIMIT`` makes the constrained
optimum ``mu* = LIMIT = 1`` (multiplier ``lambda* = 2 (A_STAR - LIMIT) = 2``), the unconstrained
one ``mu = A_STAR = 2``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from capo_rl.objectives import GaussianPolicy

A_STAR, LIMIT, SIGMA = 2.0, 1.0, 0.3


def press_batch(policy: GaussianPolicy, n: int) -> TensorDict:
    """``n`` one-step trajectories, ``[n, 1]``, rolled out as a collector would (no grad)."""
    with torch.no_grad():  # writes "action" and "action_log_prob"
        td = policy(TensorDict({"observation": torch.ones(n, 1, 1)}, batch_size=[n, 1]))
    a = td["action"]
    td["next"] = TensorDict({"reward": -(a - A_STAR) ** 2, "cost": a}, batch_size=[n, 1])
    return td


def press_policy(init_mean: float = 0.5) -> GaussianPolicy:
    """A linear-Gaussian policy on the constant observation 1, fixed sigma."""
    return GaussianPolicy(obs_dim=1, action_dim=1, hidden=(), init_mean=init_mean, init_std=SIGMA, learn_std=False)


def mean_action(policy: GaussianPolicy) -> float:
    """The policy mean mu."""
    return policy.mean_of(torch.ones(1, 1)).item()
