"""The vectorized collector: the batch torchrl's collector would give, N envs equal to N single rollouts, and a
resume after a kill mid-iteration that reproduces the uninterrupted run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector

from capo_rl.algos import trainer
from capo_rl.algos.config import config_for
from capo_rl.algos.env_factory import make_env, make_vector_envs, prepare_gym_env
from capo_rl.algos.trainer import read_rows, train
from capo_rl.algos.vector_collector import VectorCollector, env_state, set_env_state
from capo_rl.modules import GaussianPolicy

HOPPER = "capo_rl/SafetyHopperVelocity-v1"
"""Terminates early (it falls) under a poor policy, so episodes end at different steps in different envs."""


class _Elementwise(torch.nn.Module):
    """A deterministic policy of elementwise operations only, so that a batched call gives the same bits as single
    calls (a matrix product's rounding depends on the batch shape)."""

    def __init__(self, action_dim: int):
        super().__init__()
        self.action_dim = action_dim

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return 0.9 * torch.sin(3.0 * obs[..., : self.action_dim] + 1.0)


def _deterministic_policy(action_dim: int) -> TensorDictModule:
    return TensorDictModule(_Elementwise(action_dim), in_keys=["observation"], out_keys=["action"])


def _single_rollout(env_id: str, seed: int, policy: TensorDictModule, steps: int, max_episode_steps: int):
    """The independent oracle: one plain Gymnasium loop, resetting at every episode end."""
    env, _ = prepare_gym_env(env_id, max_episode_steps)
    obs, _ = env.reset(seed=seed)
    rows = []
    with torch.no_grad():
        for _ in range(steps):
            action = policy.module(torch.from_numpy(obs)).numpy()
            nxt, reward, term, trunc, info = env.step(action)
            rows.append((obs, action, nxt, np.float32(reward), float(info["cost"][0]), term, trunc))
            obs = env.reset()[0] if term or trunc else nxt
    return rows


def test_a_batched_rollout_equals_n_single_rollouts_step_for_step():
    policy = _deterministic_policy(3)
    n, steps = 3, 120
    envs, _, _ = make_vector_envs(HOPPER, n, max_episode_steps=50)
    batch = VectorCollector(envs, policy, n * steps, seed=10).collect()
    ended = 0
    for i in range(n):
        oracle = _single_rollout(HOPPER, 10 + i, policy, steps, 50)
        obs, action, nxt, reward, cost, term, trunc = (np.array(column) for column in zip(*oracle, strict=True))
        np.testing.assert_array_equal(batch["observation"][i].numpy(), obs)
        np.testing.assert_array_equal(batch["action"][i].numpy(), action)
        np.testing.assert_array_equal(batch["next", "observation"][i].numpy(), nxt)
        np.testing.assert_array_equal(batch["next", "reward"][i, :, 0].numpy(), reward)
        np.testing.assert_array_equal(batch["next", "cost"][i, :, 0].numpy(), cost)
        np.testing.assert_array_equal(batch["next", "terminated"][i, :, 0].numpy(), term)
        np.testing.assert_array_equal(batch["next", "truncated"][i, :, 0].numpy(), trunc)
        ended += int((term | trunc).sum())
        # a new episode id right after each end, none elsewhere
        ids = batch["collector", "traj_ids"][i].numpy()
        np.testing.assert_array_equal(ids[1:] != ids[:-1], (term | trunc)[:-1])
    assert ended >= 2 * n  # the envs ended episodes at different steps (terminations and time limits)
    assert len(set(batch["collector", "traj_ids"].reshape(-1).tolist())) == n + ended - int(
        (batch["next", "done"][:, -1, 0]).sum())


def test_one_env_gives_torchrls_batch_key_for_key_and_value_for_value():
    """N = 1 against torchrl's ``Collector`` over the ``GymWrapper`` env, both sampling from the same Gaussian
    policy under the same torch seed: the same keys and the same numbers (episode ends and resets included)."""
    env, _ = make_env("capo_rl/PendulumCost-v0", max_episode_steps=30)
    actor = GaussianPolicy(3, 1, hidden=(8,))
    env.set_seed(5)
    collector = Collector(env, actor, frames_per_batch=70, total_frames=70, max_frames_per_traj=0,
                          auto_register_policy_transforms=False)
    torch.manual_seed(0)  # after building torchrl's collector, which draws random numbers
    reference = next(iter(collector))
    envs, _, _ = make_vector_envs("capo_rl/PendulumCost-v0", 1, max_episode_steps=30)
    envs[0].reset(seed=5)  # what torchrl's set_seed does; its collector then resets once more, without a seed
    torch.manual_seed(0)
    ours = VectorCollector(envs, actor, 70, seed=None).collect()[0]
    assert set(ours.keys(True, True)) == set(reference.keys(True, True))
    for key in reference.keys(True, True):
        torch.testing.assert_close(ours.get(key), reference.get(key), rtol=0, atol=0, msg=lambda m, key=key: f"{key}: {m}")
    assert bool(reference["next", "truncated"].any())


def test_env_snapshots_continue_exactly():
    env, _ = prepare_gym_env(HOPPER, 40)
    env.reset(seed=1)
    for _ in range(25):
        env.step(np.full(3, 0.3, dtype=np.float32))
    saved = env_state(env)
    assert saved["kind"] == "mujoco" and saved["elapsed_steps"] == 25
    run = [env.step(np.full(3, -0.2, dtype=np.float32)) for _ in range(15)]  # ends at the time limit (40)
    env.reset(seed=99)
    set_env_state(env, saved)
    again = [env.step(np.full(3, -0.2, dtype=np.float32)) for _ in range(15)]
    for a, b in zip(run, again, strict=True):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:4] == b[1:4]
    assert again[-1][3]  # the restored time-limit counter truncated at the same step
    # the reset noise continues too: the env's random generator was restored
    first, second = env.reset()[0], (set_env_state(env, saved), env.reset()[0])[1]
    np.testing.assert_array_equal(first, second)


def test_a_collector_refuses_a_batch_that_does_not_split_over_its_envs():
    envs, _, _ = make_vector_envs("capo_rl/PendulumCost-v0", 3)
    with pytest.raises(ValueError, match=r"frames_per_batch=10 must be a positive multiple of num_envs=3"):
        VectorCollector(envs, _deterministic_policy(1), 10)


def _rows(run_dir):
    clocks = ("wall_time_s", "collect_time_s", "update_time_s")
    return [{k: v for k, v in r.items() if k not in clocks} for r in read_rows(run_dir)]


@pytest.mark.parametrize("env_id", ["capo_rl/PendulumCost-v0", HOPPER])
def test_a_run_killed_mid_iteration_resumes_to_the_uninterrupted_rows(env_id, tmp_path, monkeypatch):
    """Fixed-size batches that cut episodes (episodes run on across the kill): killed while collecting the third
    batch, resumed from the second's checkpoint, the rows are those of the uninterrupted run, bit for bit."""
    fields = ["steps_per_iteration=120", "num_envs=2", "max_episode_steps=45", "iterations=4", "hidden=8,8",
              "critic_hidden=8", "value_epochs=2", "resume=true"]
    whole = train(config_for("ppo_lag", env_id, [*fields, f"out={tmp_path / 'whole'}"], preset="standard"))
    real_collect, calls = VectorCollector.collect, []

    def die_on_the_third_batch(self):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real_collect(self)

    monkeypatch.setattr(VectorCollector, "collect", die_on_the_third_batch)
    cut = config_for("ppo_lag", env_id, [*fields, f"out={tmp_path / 'cut'}"], preset="standard")
    with pytest.raises(KeyboardInterrupt):
        train(cut)
    assert len(read_rows(tmp_path / "cut")) == 2
    monkeypatch.setattr(VectorCollector, "collect", real_collect)
    resumed = train(cut)
    assert _rows(tmp_path / "cut") == _rows(tmp_path / "whole")
    assert resumed["final_return"] == whole["final_return"]
    assert sum(r["episodes"] for r in _rows(tmp_path / "whole")) >= 4  # episodes ended, some across batches
    saved = torch.load(tmp_path / "cut" / trainer.CHECKPOINT, weights_only=True)
    assert saved["collection"]["envs"]["next_traj_id"] > 2
    assert json.loads(saved["collection"]["envs"]["envs"][0]["np_random"])["bit_generator"] == "PCG64"


def test_without_a_snapshot_a_resumed_run_reseeds_its_envs(tmp_path):
    """torchrl's collector (``vector_envs=false``) saves no env state: the checkpoint says so with ``None``."""
    fields = ["steps_per_iteration=100", "max_episode_steps=50", "iterations=1", "hidden=8", "critic_hidden=8",
              "value_epochs=1", "vector_envs=false", f"out={tmp_path}"]
    train(config_for("ppo_lag", "capo_rl/PendulumCost-v0", fields, preset="standard"))
    assert torch.load(tmp_path / trainer.CHECKPOINT, weights_only=True)["collection"] is None
