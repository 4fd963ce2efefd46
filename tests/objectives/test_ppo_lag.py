"""PPO-Lagrangian against oracles: purity, the multiplier's projected ascent, a hand-computed clipped
objective and the press bandit (reward -(a - 2)^2, cost a, limit 1: constrained optimum mu = 1)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from capo_rl.objectives.functional import flat_params
from capo_rl.objectives.ppo_lag import PPOLagLoss
from tests.objectives.press_bandit import A_STAR, LIMIT, SIGMA, mean_action, press_batch, press_policy


def test_forward_is_pure():
    torch.manual_seed(0)
    policy = press_policy()
    loss = PPOLagLoss(policy, cost_limit=LIMIT, multiplier_init=0.7)
    td = press_batch(policy, 32)
    params, lam = flat_params(loss.params_list).clone(), loss.multiplier.clone()
    out = loss(td)
    out["loss_objective"].backward()  # even a backward through it changes nothing: no optimizer step
    assert torch.equal(params, flat_params(loss.params_list))
    assert torch.equal(lam, loss.multiplier)
    assert not loss.optimizer.state  # Adam has not stepped
    assert set(loss.out_keys) <= set(out.keys())
    assert torch.allclose(out["lambda"], torch.tensor([0.7]))


def test_multiplier_rises_over_the_limit_and_falls_to_zero_under_it():
    loss = PPOLagLoss(press_policy(), cost_limit=LIMIT, multiplier_lr=0.5, multiplier_init=0.1)
    assert loss.update_multiplier(1.4).item() == pytest.approx(0.1 + 0.5 * 0.4)
    assert loss.update_multiplier(torch.tensor([1.4])).item() == pytest.approx(0.1 + 2 * 0.5 * 0.4)
    assert loss.update_multiplier(0.8).item() == pytest.approx(0.5 - 0.5 * 0.2)  # falls
    assert loss.update_multiplier(-5.0).item() == 0.0  # projected onto lambda >= 0
    assert loss.update_multiplier(0.5).item() == 0.0  # stays there while feasible
    # step() updates it with the batch's cost: the press policy at mu = 1.5 violates the limit
    torch.manual_seed(1)
    policy = press_policy(1.5)
    loss = PPOLagLoss(policy, cost_limit=LIMIT, gamma=1.0)
    info = loss.step(press_batch(policy, 256))
    assert info["solver_status"] == "SOLVED"
    J_C = float(info["cost_value"])
    assert J_C > LIMIT and float(info["lambda"]) == pytest.approx(loss.multiplier_lr * (J_C - LIMIT), rel=1e-5)
    assert {"lambda", "cost_value", "approx_kl", "clip_fraction"} <= set(info.keys())


def test_several_constraints_have_one_multiplier_each():
    loss = PPOLagLoss(press_policy(), cost_limit=[1.0, 2.0], multiplier_lr=1.0)
    assert loss.update_multiplier([1.5, 1.0]).tolist() == [0.5, 0.0]


def _normal_log_prob(a: np.ndarray, mu: float, sigma: float) -> np.ndarray:
    return -((a - mu) ** 2) / (2 * sigma**2) - math.log(sigma) - 0.5 * math.log(2 * math.pi)


@pytest.mark.parametrize("stored", [True, False], ids=["stored_log_prob", "recomputed_log_prob"])
def test_clipped_objective_equals_a_hand_computation(stored):
    policy = press_policy(0.5)
    lam, eps = 0.5, 0.2
    loss = PPOLagLoss(policy, cost_limit=LIMIT, clip_epsilon=eps, multiplier_init=lam, gamma=1.0, baseline=True)
    a = np.array([0.2, 0.9, 1.6, 0.4])
    offset = np.array([0.0, 0.5, -0.3, 0.1]) if stored else np.zeros(4)  # log pi_old - log pi_new
    logp = _normal_log_prob(a, 0.5, SIGMA)
    reward, cost = -(a - A_STAR) ** 2, a
    n = len(a)
    td = TensorDict({"observation": torch.ones(n, 1, 1), "action": torch.tensor(a, dtype=torch.float32).reshape(n, 1, 1),
                     "next": TensorDict({"reward": torch.tensor(reward, dtype=torch.float32).reshape(n, 1, 1),
                                         "cost": torch.tensor(cost, dtype=torch.float32).reshape(n, 1, 1)},
                                        batch_size=[n, 1])}, batch_size=[n, 1])
    if stored:
        td["action_log_prob"] = torch.tensor(logp + offset, dtype=torch.float32).reshape(n, 1)
    # by hand: baseline advantages, the OmniSafe combination, the clipped surrogate
    A = ((reward - reward.mean()) - lam * (cost - cost.mean())) / (1 + lam)
    ratio = np.exp(-offset)
    surrogate = np.minimum(ratio * A, np.clip(ratio, 1 - eps, 1 + eps) * A)
    out = loss(td)
    np.testing.assert_allclose(out["loss_objective"].item(), -surrogate.mean(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(out["approx_kl"]), ((ratio - 1) - np.log(ratio)).mean(), rtol=1e-4, atol=1e-6)
    assert float(out["clip_fraction"]) == pytest.approx((np.abs(ratio - 1) > eps).mean())
    assert float(out["cost_value"]) == pytest.approx(cost.mean(), rel=1e-6)


def test_masked_steps_do_not_count():
    """A [2, 2] batch whose second trajectory has one valid step: the mean runs over the 3 valid steps."""
    policy = press_policy(0.5)
    loss = PPOLagLoss(policy, cost_limit=LIMIT, gamma=1.0, estimator="reward_to_go")
    td = TensorDict({"observation": torch.ones(2, 2, 1), "action": torch.tensor([[[0.2], [0.9]], [[1.6], [50.0]]]),
                     "next": TensorDict({"reward": torch.tensor([[[1.0], [2.0]], [[3.0], [1e6]]]),
                                         "cost": torch.zeros(2, 2, 1)}, batch_size=[2, 2]),
                     "collector": TensorDict({"mask": torch.tensor([[True, True], [True, False]])}, batch_size=[2, 2])},
                    batch_size=[2, 2])
    # no stored log-prob: ratio = 1, loss = -mean of the reward-to-go over valid steps = -(3 + 2 + 3) / 3
    assert loss(td)["loss_objective"].item() == pytest.approx(-8.0 / 3.0)


def test_set_keys_renames_the_behaviour_log_prob():
    torch.manual_seed(3)
    policy = press_policy()
    loss = PPOLagLoss(policy, cost_limit=LIMIT)
    td = press_batch(policy, 16)
    td["old_lp"] = td["action_log_prob"] - 0.1  # ratio = e^0.1 everywhere
    loss.set_keys(sample_log_prob="old_lp")
    out = loss(td)
    assert float(out["approx_kl"]) == pytest.approx(math.exp(0.1) - 1 - 0.1, rel=1e-4)


def test_bad_settings_raise():
    policy = press_policy()
    for kwargs, match in [({"clip_epsilon": 0}, "clip_epsilon=0"), ({"epochs": 0}, "epochs=0"),
                          ({"lr": -1.0}, "lr=-1.0"), ({"multiplier_lr": float("nan")}, "multiplier_lr=nan"),
                          ({"multiplier_init": -0.5}, "multiplier_init=-0.5"), ({"estimator": "gae"}, "estimator='gae'"),
                          ({"cost_limit": float("inf")}, "cost_limit=inf")]:
        with pytest.raises(ValueError, match=match):
            PPOLagLoss(policy, **{"cost_limit": LIMIT, **kwargs})
    loss = PPOLagLoss(policy, cost_limit=LIMIT)
    with pytest.raises(ValueError, match="cost_value"):
        loss.update_multiplier([1.0, 2.0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ppo_lag_learns_the_constrained_optimum_of_the_press_bandit(seed):
    torch.manual_seed(seed)
    policy = press_policy()
    loss = PPOLagLoss(policy, cost_limit=LIMIT, gamma=1.0, baseline=True)  # the default rates
    history = []
    for _ in range(150):  # one damped overshoot of the multiplier, then it settles (see MULTIPLIER_LR)
        info = loss.step(press_batch(policy, 256))
        assert info["solver_status"] == "SOLVED"
        history.append(mean_action(policy))
    tail = np.array(history[-10:])
    assert abs(tail.mean() - LIMIT) <= 0.05 * LIMIT, history[-10:]  # within 5% of mu* = 1
    assert tail.max() <= LIMIT * 1.05, history[-10:]
    assert float(loss.multiplier) == pytest.approx(2.0, abs=0.3)  # lambda* = d(reward)/d(cost) at mu = 1
