"""PPO-Lagrangian against oracles: purity, the multiplier's projected ascent, a hand-computed clipped
objective and the press bandit (reward -(a - 2)^2, cost a, limit 1: constrained optimum mu = 1)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from capo_rl.objectives.functional import flat_params
from capo_rl.objectives.ppo_lag import MULTIPLIER_INIT, MULTIPLIER_LR, PPOLagLoss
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
    loss = PPOLagLoss(press_policy(), cost_limit=LIMIT, multiplier_optimizer="SGD", multiplier_lr=0.5,
                      multiplier_init=0.1)
    assert loss.update_multiplier(1.4).item() == pytest.approx(0.1 + 0.5 * 0.4)
    assert loss.update_multiplier(torch.tensor([1.4])).item() == pytest.approx(0.1 + 2 * 0.5 * 0.4)
    assert loss.update_multiplier(0.8).item() == pytest.approx(0.5 - 0.5 * 0.2)  # falls
    assert loss.update_multiplier(-5.0).item() == 0.0  # projected onto lambda >= 0
    assert loss.update_multiplier(0.5).item() == 0.0  # stays there while feasible
    # step() moves it first, with the batch's cost: the press policy at mu = 1.5 violates the limit, and
    # Adam's first step (OmniSafe's optimizer) is the rate itself
    torch.manual_seed(1)
    policy = press_policy(1.5)
    loss = PPOLagLoss(policy, cost_limit=LIMIT, gamma=1.0)
    info = loss.step(press_batch(policy, 256))
    assert info["solver_status"] in ("SOLVED", "EARLY_STOP")
    assert float(info["cost_value"]) > LIMIT
    assert float(info["lambda"]) == pytest.approx(MULTIPLIER_INIT + MULTIPLIER_LR, rel=1e-6)
    assert {"lambda", "cost_value", "approx_kl", "clip_fraction", "kl", "epochs"} <= set(info.keys())


def numpy_adam(values, grads, lr, betas=(0.9, 0.999), eps=1e-8):
    """Kingma and Ba (2015), Algorithm 1, then the projection onto lambda >= 0 after every step."""
    m = v = 0.0
    x, out = values, []
    for t, g in enumerate(grads, start=1):
        m = betas[0] * m + (1 - betas[0]) * g
        v = betas[1] * v + (1 - betas[1]) * g * g
        x = max(0.0, x - lr * (m / (1 - betas[0] ** t)) / (math.sqrt(v / (1 - betas[1] ** t)) + eps))
        out.append(x)
    return out


def test_the_multiplier_follows_adam_on_the_lagrangian_as_omnisafe_sets_it_up():
    """OmniSafe 0.5 (``common/lagrange.py``): Adam at 0.035 from 0.001 on ``-lambda (J_C - d)``, then clamp at 0."""
    loss = PPOLagLoss(press_policy(), cost_limit=LIMIT)
    costs = [3.0, 2.5, 1.2, 0.4, 0.2, 0.1, 0.0, 0.0, 5.0]
    got = [loss.update_multiplier(c).item() for c in costs]
    want = numpy_adam(MULTIPLIER_INIT, [-(c - LIMIT) for c in costs], MULTIPLIER_LR)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    assert min(got) >= 0.0


def test_several_constraints_have_one_multiplier_each():
    loss = PPOLagLoss(press_policy(), cost_limit=[1.0, 2.0], multiplier_optimizer="SGD", multiplier_lr=1.0,
                      multiplier_init=0.0)
    assert loss.update_multiplier([1.5, 1.0]).tolist() == [0.5, 0.0]


def reference_update(policy, td, lam, eps, epochs, minibatch, target_kl, max_norm, lr):
    """OmniSafe's PPO update written out by hand on a one-step batch: shuffled minibatches of the clipped
    surrogate, gradient clipping, Adam, and the KL early stop after each epoch. Returns the epochs run."""
    obs, act = td["observation"].reshape(-1, 1), td["action"].reshape(-1, 1)
    reward, cost = td["next", "reward"].reshape(-1), td["next", "cost"].reshape(-1)
    A = ((reward - reward.mean()) - lam * (cost - cost.mean())) / (1 + lam)
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=lr)
    mean = policy.module[0].module.mean  # the linear mean mu(s), with its graph
    with torch.no_grad():
        old = torch.distributions.Normal(mean(obs).reshape(-1), SIGMA)
        old_logp = old.log_prob(act.reshape(-1))
    for epoch in range(1, epochs + 1):
        for idx in torch.randperm(len(A)).split(minibatch):
            mu = mean(obs[idx]).reshape(-1)
            ratio = torch.exp(torch.distributions.Normal(mu, SIGMA).log_prob(act.reshape(-1)[idx]) - old_logp[idx])
            loss = -torch.min(ratio * A[idx], ratio.clamp(1 - eps, 1 + eps) * A[idx]).mean()
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, max_norm)
            opt.step()
        with torch.no_grad():
            mu = policy.mean_of(obs).reshape(-1)
            kl = ((mu - old.loc) ** 2 / (2 * SIGMA**2)).mean()  # KL of two Gaussians with one sigma
        if kl > target_kl:
            return epoch
    return epochs


@pytest.mark.parametrize("target_kl", [1e-4, 0.02])
def test_step_is_omnisafes_minibatched_update_with_its_kl_early_stop(target_kl):
    torch.manual_seed(5)
    policy, reference = press_policy(0.5), press_policy(0.5)
    td = press_batch(policy, 200)
    options = dict(clip_epsilon=0.2, epochs=6, minibatch=64, target_kl=target_kl, max_grad_norm=0.5, lr=0.01)
    loss = PPOLagLoss(policy, cost_limit=10.0, multiplier_optimizer="SGD", multiplier_init=0.3, gamma=1.0,
                      baseline=True, **options)
    lam = 0.3 + loss.multiplier_lr * (float(td["next", "cost"].mean()) - 10.0)  # the multiplier moves first
    lam = max(lam, 0.0)
    torch.manual_seed(9)
    info = loss.step(td)
    torch.manual_seed(9)
    epochs = reference_update(reference, td, lam, options["clip_epsilon"], options["epochs"], options["minibatch"],
                              target_kl, options["max_grad_norm"], options["lr"])
    assert int(info["epochs"]) == epochs and int(info["minibatch_steps"]) == 4 * epochs  # 200 steps: 64, 64, 64, 8
    assert info["solver_status"] == ("EARLY_STOP" if epochs < options["epochs"] else "SOLVED")
    trained = [p for p in reference.parameters() if p.requires_grad]
    torch.testing.assert_close(flat_params(loss.params_list), flat_params(trained), rtol=1e-5, atol=1e-6)
    if target_kl == 1e-4:  # the small target stops after the first epoch, past the target
        assert epochs == 1 and float(info["kl"]) > target_kl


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


@pytest.mark.parametrize("scale_cost", [True, False], ids=["cost_standardized", "cost_centred"])
def test_standardized_advantages_centre_the_costs_as_omnisafe_does(scale_cost):
    """OmniSafe 0.5's buffer standardizes the reward advantages and only centres the cost ones."""
    policy = press_policy(0.5)
    lam, eps = 0.5, 0.2
    loss = PPOLagLoss(policy, cost_limit=LIMIT, clip_epsilon=eps, multiplier_init=lam, gamma=1.0,
                      estimator="reward_to_go", standardize_advantages=True, surrogate_mean="step",
                      scale_cost_advantages=scale_cost)
    a = np.array([0.2, 0.9, 1.6, 0.4, 1.1])
    offset = np.array([0.0, 0.5, -0.3, 0.1, 0.05])  # log pi_old - log pi_new
    reward, cost = -(a - A_STAR) ** 2, 3.0 * a
    n = len(a)
    td = TensorDict({"observation": torch.ones(n, 1, 1), "action": torch.tensor(a, dtype=torch.float32).reshape(n, 1, 1),
                     "action_log_prob": torch.tensor(_normal_log_prob(a, 0.5, SIGMA) + offset,
                                                     dtype=torch.float32).reshape(n, 1),
                     "next": TensorDict({"reward": torch.tensor(reward, dtype=torch.float32).reshape(n, 1, 1),
                                         "cost": torch.tensor(cost, dtype=torch.float32).reshape(n, 1, 1)},
                                        batch_size=[n, 1])}, batch_size=[n, 1])
    A_r = (reward - reward.mean()) / reward.std()
    A_c = (cost - cost.mean()) / (cost.std() if scale_cost else 1.0)
    A = (A_r - lam * A_c) / (1 + lam)
    ratio = np.exp(-offset)
    surrogate = np.minimum(ratio * A, np.clip(ratio, 1 - eps, 1 + eps) * A)
    np.testing.assert_allclose(loss(td)["loss_objective"].item(), -surrogate.mean(), rtol=1e-4, atol=1e-6)


def test_masked_steps_do_not_count():
    """A [2, 2] batch whose second trajectory has one valid step: the mean runs over the 3 valid steps."""
    policy = press_policy(0.5)
    loss = PPOLagLoss(policy, cost_limit=LIMIT, gamma=1.0, estimator="reward_to_go", multiplier_init=0.0)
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


def test_linear_lr_decay_is_omnisafes_linear_lr_schedule_and_resumes():
    """Three updates with ``lr_decay="linear"`` against one Adam under ``torch.optim.lr_scheduler.LinearLR`` (OmniSafe's
    ``linear_lr_decay``: start factor 1, end factor 0, stepped after each update); then a fresh loss loaded from the
    state dict after two updates takes the third at the same rate."""
    lr, updates, eps = 0.05, 3, 0.2
    torch.manual_seed(3)
    policy, reference = press_policy(0.5), press_policy(0.5)
    options = dict(clip_epsilon=eps, epochs=1, minibatch=1000, target_kl=None, max_grad_norm=None, lr=lr, gamma=1.0,
                   baseline=True, multiplier_optimizer="SGD", multiplier_init=0.0)
    loss = PPOLagLoss(policy, cost_limit=100.0, lr_decay="linear", lr_decay_updates=updates, **options)
    params = [p for p in reference.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=lr)
    schedule = torch.optim.lr_scheduler.LinearLR(opt, start_factor=1.0, end_factor=0.0, total_iters=updates)
    batches, rates = [], []
    for _ in range(updates):
        td = press_batch(policy, 300)
        batches.append(td.clone())
        rates.append(float(loss.step(td)["lr"]))
        # the reference: the cost is far under the limit, so lambda stays 0 and A is the centred reward
        A = td["next", "reward"].reshape(-1) - td["next", "reward"].mean()
        old_logp = td["action_log_prob"].reshape(-1)
        mu = reference.module[0].module.mean(td["observation"].reshape(-1, 1)).reshape(-1)  # mu(s), with its graph
        ratio = torch.exp(torch.distributions.Normal(mu, SIGMA).log_prob(td["action"].reshape(-1)) - old_logp)
        surrogate = -torch.min(ratio * A, ratio.clamp(1 - eps, 1 + eps) * A).mean()
        opt.zero_grad()
        surrogate.backward()
        opt.step()
        schedule.step()
        torch.testing.assert_close(flat_params(loss.params_list), flat_params(params), rtol=1e-5, atol=1e-7)
    assert rates == pytest.approx([lr, lr * 2 / 3, lr / 3])
    assert loss.current_lr() == 0.0  # the run's updates are spent
    # resume: a loss rebuilt from the state after two updates takes the third at lr / 3
    torch.manual_seed(3)
    first, resumed = press_policy(0.5), press_policy(0.5)
    loss_a = PPOLagLoss(first, cost_limit=100.0, lr_decay="linear", lr_decay_updates=updates, **options)
    for td in batches[:2]:
        loss_a.step(td.clone())
    loss_b = PPOLagLoss(resumed, cost_limit=100.0, lr_decay="linear", lr_decay_updates=updates, **options)
    loss_b.load_state_dict(loss_a.state_dict())
    assert int(loss_b.updates_done) == 2 and loss_b.current_lr() == pytest.approx(lr / 3)


def test_bad_settings_raise():
    policy = press_policy()
    for kwargs, match in [({"clip_epsilon": 0}, "clip_epsilon=0"), ({"epochs": 0}, "epochs=0"),
                          ({"lr": -1.0}, "lr=-1.0"), ({"multiplier_lr": float("nan")}, "multiplier_lr=nan"),
                          ({"multiplier_init": -0.5}, "multiplier_init=-0.5"), ({"estimator": "gae"}, "estimator='gae'"),
                          ({"cost_limit": float("inf")}, "cost_limit=inf"), ({"lr_decay": "cosine"}, "lr_decay='cosine'"),
                          ({"lr_decay": "linear"}, "lr_decay_updates=None")]:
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
        assert info["solver_status"] in ("SOLVED", "EARLY_STOP")
        history.append(mean_action(policy))
    tail = np.array(history[-10:])
    assert abs(tail.mean() - LIMIT) <= 0.05 * LIMIT, history[-10:]  # within 5% of mu* = 1
    assert tail.max() <= LIMIT * 1.05, history[-10:]
    assert float(loss.multiplier) == pytest.approx(2.0, abs=0.3)  # lambda* = d(reward)/d(cost) at mu = 1
