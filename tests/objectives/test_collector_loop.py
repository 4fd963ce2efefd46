"""The losses in a TorchRL user's own loop: a flat [B] batch from a Collector goes straight into ``loss.step``."""

from __future__ import annotations

import copy

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.collectors.utils import split_trajectories

from capo_rl.algos.env_factory import make_env
from capo_rl.modules import GaussianPolicy
from capo_rl.objectives import CAPOLoss, CPOLoss, PGLoss, PPOLagLoss, TRPOLoss

FRAMES = 450
"""Two full 200-step Pendulum episodes and a cut-off third: the flat batch crosses episode boundaries."""


@pytest.fixture(scope="module")
def flat_batch():
    env, _ = make_env("capo_rl/PendulumCost-v0", seed=0)
    torch.manual_seed(0)
    policy = GaussianPolicy(obs_dim=3, action_dim=1, hidden=(16,), init_std=0.5)
    collector = Collector(env, policy, frames_per_batch=FRAMES, total_frames=FRAMES)
    (batch,) = list(collector)
    collector.shutdown()
    return policy, batch


LOSSES = {
    "capo": lambda p: CAPOLoss(p, cost_limit=5.0, schedule="converged"),
    "cpo": lambda p: CPOLoss(p, cost_limit=5.0),
    "trpo": lambda p: TRPOLoss(p),
    "pg": lambda p: PGLoss(p, lr=0.01),
    "ppo_lag": lambda p: PPOLagLoss(p, cost_limit=5.0),
}


@pytest.mark.parametrize("name", sorted(LOSSES))
def test_a_flat_collector_batch_steps_like_its_split_trajectories(name, flat_batch):
    policy, batch = flat_batch
    assert batch.batch_dims == 1 and int(batch["next", "done"].sum()) == 2  # two episode boundaries inside
    results = []
    for data in (batch, split_trajectories(batch, trajectory_key=("collector", "traj_ids"))):
        torch.manual_seed(1)  # PPO-Lag's epochs shuffle nothing, but keep any sampling identical
        actor = copy.deepcopy(policy)
        loss = LOSSES[name](actor)
        info = loss.step(data.clone())
        assert info["solver_status"] != "NUMERICAL_ERROR", info["solver_message"]
        results.append(torch.cat([p.detach().flatten() for p in actor.parameters()]))
    torch.testing.assert_close(results[0], results[1], rtol=0, atol=0)
    assert not torch.equal(results[0], torch.cat([p.detach().flatten() for p in policy.parameters()]))  # it moved


def test_forward_reads_a_flat_batch_too(flat_batch):
    policy, batch = flat_batch
    out = CAPOLoss(copy.deepcopy(policy), cost_limit=5.0)(batch.clone())
    assert {"loss_objective", "loss_cost_0", "return_mean", "cost_value"} <= set(out.keys())


def test_a_batch_of_three_dimensions_is_a_one_line_error(flat_batch):
    policy, batch = flat_batch
    with pytest.raises(ValueError, match=r"expected a \[I, T\] batch of trajectories or a flat \[B\] collector batch"):
        CAPOLoss(copy.deepcopy(policy), cost_limit=5.0).step(batch[:448].reshape(2, 4, 56))


@pytest.mark.parametrize("name", sorted(LOSSES))
def test_out_keys_name_every_entry_forward_writes_and_select_out_keys_keeps_a_subset(name, flat_batch):
    policy, batch = flat_batch
    loss = LOSSES[name](copy.deepcopy(policy))
    out = loss(batch.clone())
    assert sorted(loss.out_keys) == sorted(out.keys())
    loss.select_out_keys("loss_objective", "cost_value")
    assert loss.out_keys == ["loss_objective", "cost_value"]
    assert set(loss(batch.clone()).keys()) == {"loss_objective", "cost_value"}
    loss.reset_out_keys()
    assert sorted(loss.out_keys) == sorted(out.keys())
