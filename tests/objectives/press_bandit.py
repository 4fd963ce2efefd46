"""The one-step "press" CMDP shared by the objective tests: its constrained optimum is known.

Action ``a ~ N(mu, SIGMA^2)`` (fixed sigma), reward ``-(a - A_STAR)^2`` rises with ``a`` up to
``A_STAR``, cost ``= a`` with limit ``LIMIT``: ``E[cost] = mu <= LIMIT`` makes the constrained
optimum ``mu* = LIMIT = 1`` (multiplier ``lambda* = 2 (A_STAR - LIMIT) = 2``), the unconstrained
one ``mu = A_STAR = 2``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from capo_rl.modules import GaussianPolicy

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


HORIZON = 5
"""The multi-step variant: T = 5 presses per episode, episode cost limit HORIZON * LIMIT (gamma = 1),
so the constrained optimum is again mu* = LIMIT at every step."""


def press_episodes(policy: GaussianPolicy, n: int, horizon: int = HORIZON) -> TensorDict:
    """``n`` episodes of ``horizon`` presses, ``[n, horizon]``, with a ``("collector", "mask")``.

    The observation is the normalized time ``t / horizon`` (a Markov state); the last steps of every
    other episode are masked out (shorter episodes, as ``split_trajectories`` pads them).
    """
    t = torch.arange(horizon, dtype=torch.float32).expand(n, horizon) / horizon
    with torch.no_grad():
        td = policy(TensorDict({"observation": t.unsqueeze(-1)}, batch_size=[n, horizon]))
    a = td["action"]
    td["next"] = TensorDict({"reward": -(a - A_STAR) ** 2, "cost": a}, batch_size=[n, horizon])
    mask = torch.ones(n, horizon, dtype=torch.bool)
    mask[1::2, horizon - 1:] = False
    td["collector", "mask"] = mask
    return td
