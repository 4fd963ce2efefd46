"""Learned reward and cost critics through torchrl's value estimators (GAE, TD(lambda), TD(0)): each
against a direct recursion, GAE's lambda = 1 limit, and CAPO with ``estimator="gae"`` on the
multi-step press CMDP."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.objectives import ValueEstimators

from capo_rl.modules import GaussianPolicy
from capo_rl.objectives import CAPOLoss, PGLoss
from capo_rl.objectives.functional import reward_to_go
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


def numpy_td_lambda(reward, value, next_value, terminated, mask, gamma, lmbda):
    """The lambda-return ``G_t = r_t + gamma ((1 - lambda) V(s_{t+1}) + lambda G_{t+1})`` minus ``V(s_t)``;
    ``G_t = r_t + gamma V(s_{t+1})`` at a trajectory's end (0 in place of ``V`` at a termination)."""
    I, T = reward.shape
    adv = np.zeros((I, T))
    for i in range(I):
        ret = 0.0
        for t in reversed(range(T)):
            if not mask[i, t]:
                continue
            last = t + 1 == T or not mask[i, t + 1]
            if terminated[i, t]:
                ret = reward[i, t]
            elif last:
                ret = reward[i, t] + gamma * next_value[i, t]
            else:
                ret = reward[i, t] + gamma * ((1 - lmbda) * next_value[i, t] + lmbda * ret)
            adv[i, t] = ret - value[i, t]
    return adv


def numpy_td0(reward, value, next_value, terminated, mask, gamma, lmbda):
    """The one-step TD error ``r_t + gamma V(s_{t+1}) - V(s_t)`` (0 in place of ``V`` at a termination)."""
    return (reward + gamma * np.where(terminated, 0.0, next_value) - value) * mask


def identity_critic(out_key: str) -> TensorDictModule:
    """A 'critic' that returns the batch's entry ``v``: any values, to test the estimators against oracles."""
    return TensorDictModule(nn.Identity(), in_keys=["v"], out_keys=[out_key])


def loss_advantages(value_type, reward, value, next_value, terminated, mask, gamma, lmbda):
    """The reward and the cost advantages that a loss computes (torchrl's estimator) for these values."""
    policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=())
    hyper = {} if value_type is ValueEstimators.TD0 else {"lmbda": lmbda}
    loss = PGLoss(policy, gamma=gamma).make_value_estimator(
        value_type, value_network=identity_critic("state_value"), cost_value_network=identity_critic("state_cost_value"),
        **hyper)
    I, T = reward.shape
    td = TensorDict({"v": value.unsqueeze(-1), "collector": {"mask": mask},
                     "next": {"v": next_value.unsqueeze(-1), "reward": reward.unsqueeze(-1),
                              "cost": -reward.unsqueeze(-1), "terminated": terminated.unsqueeze(-1)}}, batch_size=[I, T])
    weights = loss._weights(reward, mask, td), loss._weights(-reward, mask, td, 0)
    return loss, weights


ORACLES = [(ValueEstimators.GAE, numpy_gae), (ValueEstimators.TDLambda, numpy_td_lambda), (ValueEstimators.TD0, numpy_td0)]


@pytest.mark.parametrize(("value_type", "oracle"), ORACLES, ids=[v.name for v, _ in ORACLES])
def test_torchrl_estimators_match_direct_recursions(value_type, oracle):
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
        loss, (got, got_cost) = loss_advantages(value_type, reward, value, next_value, terminated, mask, gamma, lmbda)
        assert loss.estimator == {"GAE": "gae", "TDLambda": "td_lambda", "TD0": "td0"}[value_type.name]
        want = oracle(*(x.numpy() for x in (reward, value, next_value, terminated, mask)), gamma, lmbda)
        # torchrl computes in float32: agreement to its rounding (a wrong recursion is off by O(0.1))
        np.testing.assert_allclose(got.numpy(), want * mask.numpy(), rtol=1e-5, atol=2e-6)
        want_cost = oracle(*(x.numpy() for x in (-reward, value, next_value, terminated, mask)), gamma, lmbda)
        np.testing.assert_allclose(got_cost.numpy(), want_cost * mask.numpy(), rtol=1e-5, atol=2e-6)
    # truncation bootstraps: row 2's last valid step carries gamma * V(s_{t+1}); a termination does not
    _, (got, _) = loss_advantages(value_type, reward, value, next_value, terminated, mask, 0.9, 0.95)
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
    _, (gae, _) = loss_advantages(ValueEstimators.GAE, reward, zeros, zeros, terminal, mask, gamma, 1.0)
    discount = gamma ** torch.arange(6, dtype=torch.float64)
    torch.testing.assert_close(gae * discount, reward_to_go(reward, mask, gamma) * mask)


def test_make_value_estimator_refuses_what_it_cannot_build():
    policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=())
    loss = PGLoss(policy)
    with pytest.raises(NotImplementedError, match="value_type=ValueEstimators.TD1 is not supported by PGLoss"):
        loss.make_value_estimator(ValueEstimators.TD1)
    with pytest.raises(ValueError, match="needs value_network and cost_value_network"):
        loss.make_value_estimator(ValueEstimators.GAE, value_network=identity_critic("state_value"))
    with pytest.raises(ValueError, match="lmbda=0.5 is not a parameter of TD0"):
        loss.make_value_estimator(ValueEstimators.TD0, value_network=identity_critic("state_value"),
                                  cost_value_network=identity_critic("state_cost_value"), lmbda=0.5)
    assert loss.estimator == "return"  # nothing was half-built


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


def _one_update(algo: str, shared: bool, monkeypatch) -> tuple[list[str], torch.Tensor]:
    """The estimates an update of ``algo`` makes (their kinds, in order) and the parameters after it."""
    from capo_rl.objectives import CPOLoss
    from capo_rl.objectives.base import PolicyGradientLoss

    torch.manual_seed(3)
    policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=(4,), init_mean=0.5, init_std=SIGMA, learn_std=True)
    kind = CPOLoss if algo == "cpo" else CAPOLoss
    loss = kind(policy, cost_limit=EPISODE_LIMIT, gamma=1.0, estimator="gae", value_network=critic("state_value"),
                cost_value_network=critic("state_cost_value"))
    td = episodes_with_flags(policy, 32)
    calls: list[str] = []
    estimate = PolicyGradientLoss._estimator_input
    monkeypatch.setattr(PolicyGradientLoss, "_estimator_input",
                        lambda self, *a, **k: calls.append(a[-1]) or estimate(self, *a, **k))
    if not shared:
        monkeypatch.setattr(PolicyGradientLoss, "one_estimate_per_batch", lambda self: contextlib.nullcontext())
    loss.step(td)
    monkeypatch.undo()
    return calls, torch.cat([p.detach().reshape(-1) for p in loss.parameters()])


@pytest.mark.parametrize("algo", ["cpo", "capo"])
def test_an_update_estimates_each_signal_once_and_takes_the_same_step(algo, monkeypatch):
    """Inside ``one_estimate_per_batch`` the gradients, the line search and the critics' targets share one estimate
    per signal: CPO's update made six and CAPO's four; the parameters after the update are the same bit for bit."""
    shared_calls, shared_params = _one_update(algo, True, monkeypatch)
    plain_calls, plain_params = _one_update(algo, False, monkeypatch)
    assert sorted(shared_calls) == ["cost", "reward"]
    assert len(plain_calls) == (6 if algo == "cpo" else 4)
    assert torch.equal(shared_params, plain_params)
