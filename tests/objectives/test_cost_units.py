"""``cost_units="episode"``: the cost surrogate's gradient is the gradient of the mean episode cost (closed form).

The press policy (``a ~ N(mu, SIGMA^2)``, ``mu = w + b`` on the constant observation 1) pays ``cost = a`` at every
step, so an ``L``-step episode costs ``L mu`` on average and its gradient is ``L`` in ``w`` and in ``b``. CPO compares
``b^T x`` with ``c = J_C - d`` in those episode units.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from capo_rl.objectives.cpo import CPOLoss
from capo_rl.objectives.functional import flat_grad
from tests.objectives.press_bandit import press_policy

EPISODE = 4
"""Steps per press episode."""


def press_stream(policy, rows: int, episodes_per_row: int) -> TensorDict:
    """``rows`` streams of ``episodes_per_row`` back-to-back ``EPISODE``-step episodes, each end marked done
    (the layout of a fixed-size-batch collector, whose rows run through several episodes)."""
    steps = EPISODE * episodes_per_row
    with torch.no_grad():
        td = policy(TensorDict({"observation": torch.ones(rows, steps, 1)}, batch_size=[rows, steps]))
    done = torch.zeros(rows, steps, 1, dtype=torch.bool)
    done[:, EPISODE - 1::EPISODE] = True
    a = td["action"]
    td["next"] = TensorDict({"reward": -a**2, "cost": a, "done": done, "terminated": done.clone()},
                            batch_size=[rows, steps])
    return td


def cost_gradient(policy, td, **options) -> torch.Tensor:
    """``p``: the gradient of the loss's cost surrogate over the policy's ``(w, b)``."""
    loss = CPOLoss(policy, cost_limit=1.0, gamma=1.0, estimator="reward_to_go", **options)
    params = [p for p in policy.parameters() if p.requires_grad]
    return flat_grad(loss(td)["cost_surrogate_0"], params)


@pytest.mark.parametrize("episodes_per_row", [1, 3])
def test_episode_units_give_the_gradient_of_the_mean_episode_cost(episodes_per_row):
    torch.manual_seed(0)
    policy = press_policy(0.5)
    td = press_stream(policy, 60000 // episodes_per_row, episodes_per_row)
    p = cost_gradient(policy, td, surrogate_mean="step", cost_units="episode")
    # Monte-Carlo error: an episode's score terms (a_t - mu) / sigma^2 * (cost to go) have a std of about 9.4, so
    # 60000 episodes give a standard error of 0.04 (measured over 10 seeds: mean 3.997, spread 3.94-4.06); the later
    # episodes of a row add zero-mean terms to the earlier ones' costs to go (more noise, no bias): 5 standard errors
    tolerance = 0.2 if episodes_per_row == 1 else 0.4
    assert p.tolist() == pytest.approx([EPISODE, EPISODE], abs=tolerance)
    # the per-step surrogate (OmniSafe's units) is the same gradient divided by the episode length
    per_step = cost_gradient(policy, td, surrogate_mean="step", cost_units="surrogate")
    torch.testing.assert_close(per_step * EPISODE, p, rtol=1e-5, atol=1e-6)


def test_on_whole_episodes_episode_units_are_the_trajectory_surrogate():
    """One episode per row: summing over steps per ended episode is the paper's trajectory mean."""
    torch.manual_seed(1)
    policy = press_policy(0.5)
    td = press_stream(policy, 200, 1)
    episode = cost_gradient(policy, td, surrogate_mean="step", cost_units="episode")
    trajectory = cost_gradient(policy, td, surrogate_mean="trajectory")
    torch.testing.assert_close(episode, trajectory, rtol=1e-5, atol=1e-6)


def test_episode_units_refuse_scaled_cost_advantages_and_the_whole_return():
    policy = press_policy(0.5)
    with pytest.raises(ValueError, match="cost_units='episode' needs"):
        CPOLoss(policy, cost_limit=1.0, estimator="reward_to_go", standardize_advantages=True, cost_units="episode")
    with pytest.raises(ValueError, match="cost_units='episode' needs"):
        CPOLoss(policy, cost_limit=1.0, estimator="return", cost_units="episode")
    with pytest.raises(ValueError, match="cost_units='rate'"):
        CPOLoss(policy, cost_limit=1.0, estimator="reward_to_go", cost_units="rate")
