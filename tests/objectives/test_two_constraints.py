"""A CMDP with two binding constraints and a known optimum: CAPO finds it, PPO-Lagrangian heads for it, CPO refuses m = 2.

Action ``a ~ N(mu, SIGMA^2 I)`` in 2-D on a constant observation; reward ``-|a - A_STAR|^2`` with
``A_STAR = (2, 1)``; costs ``a_1 + a_2`` (limit 1.5) and ``a_1 - a_2`` (limit 0.5). The expected
reward is ``-|mu - A_STAR|^2 - 2 SIGMA^2``, the expected costs are linear in ``mu``, so the optimum is
the projection of ``A_STAR`` on the two half-planes: their vertex ``mu* = (1, 0.5)``, where the KKT
condition ``2 (A_STAR - mu*) = (2, 1) = lambda_1 (1, 1) + lambda_2 (1, -1)`` gives
``lambda* = (1.5, 0.5)``: both constraints bind.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from capo_rl.modules import GaussianPolicy
from capo_rl.objectives import CAPOLoss, CPOLoss, PPOLagLoss

A_STAR = torch.tensor([2.0, 1.0])
LIMITS = (1.5, 0.5)
MU_STAR = np.array([1.0, 0.5])
SIGMA = 0.3
BATCH = 2048
COST_NOISE = 2 * SIGMA * math.sqrt(2) / math.sqrt(BATCH)
"""Two standard deviations of a sampled cost's batch mean (each cost has std SIGMA sqrt(2)): each update
satisfies the *sampled* constraint, so the true one can sit above its limit by about this much."""


def two_constraint_batch(policy: GaussianPolicy, n: int = BATCH) -> TensorDict:
    with torch.no_grad():
        td = policy(TensorDict({"observation": torch.ones(n, 1, 1)}, batch_size=[n, 1]))
    a = td["action"]
    cost = torch.stack([a[..., 0] + a[..., 1], a[..., 0] - a[..., 1]], dim=-1)
    td["next"] = TensorDict({"reward": -((a - A_STAR) ** 2).sum(-1, keepdim=True), "cost": cost}, batch_size=[n, 1])
    return td


def _train(loss, policy, iterations: int) -> np.ndarray:
    history = []
    for _ in range(iterations):
        loss.step(two_constraint_batch(policy))
        history.append(policy.mean_of(torch.ones(1, 1)).detach().numpy()[0])
    return np.array(history[-10:]).mean(0)


def _policy() -> GaussianPolicy:
    return GaussianPolicy(obs_dim=1, action_dim=2, hidden=(), init_mean=0.2, init_std=SIGMA, learn_std=False)


@pytest.mark.parametrize("schedule", ["converged", "paper"])
def test_capo_reaches_the_optimum_of_two_binding_constraints(schedule):
    torch.manual_seed(0)
    policy = _policy()
    loss = CAPOLoss(policy, cost_limit=LIMITS, delta=0.05, gamma=1.0, schedule=schedule, baseline=True)
    mu = _train(loss, policy, iterations=60)
    assert np.abs(mu - MU_STAR).max() <= 0.02 * np.abs(MU_STAR).min(), mu  # within 2% (of the smaller coordinate)
    assert mu[0] + mu[1] <= LIMITS[0] + COST_NOISE and mu[0] - mu[1] <= LIMITS[1] + COST_NOISE, mu


def test_ppo_lagrangian_heads_for_the_same_optimum_more_slowly():
    """Measured (seed 0): after 150 updates its mean sits ~5% from mu* with both constraints ~0.05 over (the
    multipliers still rising); CAPO is within 0.3% after 60. Asserted: within 10%, from a start 80% away."""
    torch.manual_seed(0)
    policy = _policy()
    mu = _train(PPOLagLoss(policy, cost_limit=LIMITS, gamma=1.0, baseline=True), policy, iterations=150)
    assert np.abs(mu - MU_STAR).max() <= 0.10 * np.abs(MU_STAR).max(), mu


def test_cpo_refuses_two_constraints_in_one_line():
    with pytest.raises(ValueError, match=r"^cost_limit=\(1.5, 0.5\): CPOLoss handles exactly one constraint$"):
        CPOLoss(_policy(), cost_limit=LIMITS)
