"""GAE with learned reward and cost critics: the pure function against a direct recursion, its
lambda = 1 limit, and CAPO with ``estimator="gae"`` on the multi-step press CMDP."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from capo_rl.modules import GaussianPolicy
from capo_rl.objectives import CAPOLoss, PGLoss
from capo_rl.objectives.functional import generalized_advantage, reward_to_go
from tests.objectives.press_bandit import HORIZON, LIMIT, SIGMA, press_episodes

BATCH = 256  # episodes per update
EPISODE_LIMIT = LIMIT * (HORIZON - 0.5)  # as in test_multistep: half the episodes are one step shorter


def numpy_gae(reward, value, next_value, terminated, mask, gamma, lmbda):
    """The textbook backward recursion, one trajectory and one step at a time."""
    I, T = reward.shape
    adv = np.zeros((I, T))
    for i in range(I):
        running = 0.0
        for t in reversed(range(T)):
            if not mask[i, t]:
                running = 0.0
                continue
            last = t + 1 == T or not mask[i, t + 1]
            bootstrap = 0.0 if terminated[i, t] else next_value[i, t]
            delta = reward[i, t] + gamma * bootstrap - value[i, t]
            running = delta + (0.0 if terminated[i, t] or last else gamma * lmbda * running)
            adv[i, t] = running
    return adv


def test_gae_matches_a_direct_recursion():
    gen = torch.Generator().manual_seed(0)
    I, T = 6, 7
    reward, value, next_value = (torch.randn(I, T, generator=gen, dtype=torch.float64) for _ in range(3))
    mask = torch.ones(I, T, dtype=torch.bool)
    mask[1, 4:] = False  # a short trajectory that terminates
    mask[2, 5:] = False  # a short trajectory truncated by a time limit: bootstraps
    mask[4, 2:] = False
    terminated = torch.zeros(I, T, dtype=torch.bool)
    terminated[1, 3] = True
    terminated[0, T - 1] = True
    terminated[3, 2] = True  # an (odd) mid-row termination: the recursion must stop there too
    for gamma, lmbda in [(0.9, 0.95), (1.0, 0.5), (0.99, 0.0), (0.8, 1.0)]:
        got = generalized_advantage(reward, value, next_value, terminated, mask, gamma, lmbda)
        want = numpy_gae(*(x.numpy() for x in (reward, value, next_value, terminated, mask)), gamma, lmbda)
        np.testing.assert_allclose(got.numpy(), want, rtol=1e-12, atol=1e-12)
    # truncation bootstraps: row 2's last valid step carries gamma * V(s_{t+1})
    got = generalized_advantage(reward, value, next_value, terminated, mask, 0.9, 0.95)
    assert torch.isclose(got[2, 4], reward[2, 4] + 0.9 * next_value[2, 4] - value[2, 4])
    assert torch.isclose(got[1, 3], reward[1, 3] - value[1, 3])


@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_lambda_one_with_zero_values_is_reward_to_go(gamma):
    """Convention: GAE is discounted from t, ``reward_to_go`` from the episode start (a gamma^t factor)."""
    gen = torch.Generator().manual_seed(1)
    reward = torch.randn(5, 6, generator=gen, dtype=torch.float64)
    mask = torch.ones(5, 6, dtype=torch.bool)
    mask[::2, 4:] = False
    terminal = mask & ~torch.cat([mask[:, 1:], torch.zeros_like(mask[:, :1])], dim=1)
    zeros = torch.zeros_like(reward)
    gae = generalized_advantage(reward, zeros, zeros, terminal, mask, gamma, 1.0)
    discount = gamma ** torch.arange(6, dtype=torch.float64)
    torch.testing.assert_close(gae * discount, reward_to_go(reward, mask, gamma) * mask)


def critic(out_key: str) -> TensorDictModule:
    """A linear critic on the normalized time, initialized at zero."""
    net = nn.Linear(1, 1)
    nn.init.zeros_(net.weight)
    nn.init.zeros_(net.bias)
    return TensorDictModule(net, in_keys=["observation"], out_keys=[out_key])


def episodes_with_flags(policy: GaussianPolicy, n: int) -> TensorDict:
    """``press_episodes`` plus the next observation and the termination flag (each episode's end)."""
    td = press_episodes(policy, n)
    mask = td["collector", "mask"]
    td["next", "observation"] = td["observation"] + 1.0 / HORIZON
    td["next", "terminated"] = (mask & ~torch.cat([mask[:, 1:], torch.zeros_like(mask[:, :1])], 1)).unsqueeze(-1)
    return td


def test_gae_needs_both_critics():
    policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=(), init_mean=0.5, init_std=SIGMA, learn_std=False)
    with pytest.raises(ValueError, match="value_network"):
        CAPOLoss(policy, cost_limit=1.0, estimator="gae", value_network=critic("state_value"))


def test_fit_values_is_explicit_and_reduces_the_critic_error():
    torch.manual_seed(0)
    policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=(), init_mean=0.5, init_std=SIGMA, learn_std=False)
    loss = PGLoss(policy, gamma=1.0, estimator="gae", value_network=critic("state_value"),
                  cost_value_network=critic("state_cost_value"))
    td = episodes_with_flags(policy, BATCH)
    before = [p.detach().clone() for p in loss.value_network.parameters()]
    loss(td)  # forward: no critic change
    assert all(torch.equal(a, b) for a, b in zip(before, loss.value_network.parameters(), strict=True))
    first = loss.fit_values(td)
    for _ in range(20):
        last = loss.fit_values(td)
    assert last["value_loss"] < first["value_loss"]
    assert last["cost_value_loss"].item() < first["cost_value_loss"].item()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_capo_with_gae_reaches_the_constrained_optimum(seed):
    torch.manual_seed(seed)
    policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=(), init_mean=0.5, init_std=SIGMA, learn_std=False)
    loss = CAPOLoss(policy, cost_limit=EPISODE_LIMIT, schedule="converged", gamma=1.0, estimator="gae",
                    baseline=True, value_network=critic("state_value"), cost_value_network=critic("state_cost_value"))
    obs = torch.arange(HORIZON, dtype=torch.float32).unsqueeze(-1) / HORIZON
    history = []
    for _ in range(40):
        loss.step(episodes_with_flags(policy, BATCH))
        history.append(policy.mean_of(obs).mean().item())  # the mean press over an episode
    tail = np.array(history[-10:])
    assert abs(tail.mean() - LIMIT) <= 0.05 * LIMIT, history[-10:]
    assert tail.max() <= 1.05 * LIMIT
