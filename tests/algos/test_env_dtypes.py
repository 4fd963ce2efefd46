"""Generic Gymnasium envs: float64 observations train as float32, a discrete action space is a one-line error."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from capo_rl.algos.config import config_for
from capo_rl.algos.env_factory import make_env
from capo_rl.algos.trainer import read_rows, train

F64_ID = "capo_rl_tests/Float64Obs-v0"


class Float64Obs(gym.Env):
    """float64 observations and rewards (Gymnasium's MuJoCo envs' dtypes), cost 1 when the action passes 0.5."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.uniform(-1, 1, 3), {}

    def step(self, action):
        obs = self.np_random.uniform(-1, 1, 3)
        return obs, np.float64(-float(action[0]) ** 2), False, False, {"cost": float(action[0] > 0.5)}


if F64_ID not in gym.registry:
    gym.register(F64_ID, entry_point=Float64Obs, max_episode_steps=6)


def test_float64_observations_and_rewards_arrive_as_float32():
    env, horizon = make_env(F64_ID, seed=0)
    td = env.rollout(horizon)
    assert td["observation"].dtype == torch.float32 and td["next", "reward"].dtype == torch.float32
    assert gym.make(F64_ID).observation_space.dtype == np.float64  # the env itself is float64
    assert bool((td["observation"].abs() <= 1).all()) and bool((td["next", "reward"] <= 0).all())  # its values


@pytest.mark.parametrize("algo", ["capo", "cpo", "trpo", "ppo_lag", "pg"])
def test_every_algorithm_trains_on_a_float64_env(algo, tmp_path):
    cfg = config_for(algo, F64_ID, ["iterations=2", "trajectories_per_iteration=2", "hidden=8",
                                    f"out={tmp_path / algo}"])
    train(cfg)
    rows = read_rows(tmp_path / algo)
    assert len(rows) == 2 and all(np.isfinite(r["return_mean"]) for r in rows)


def test_a_discrete_action_space_is_a_one_line_error():
    with pytest.raises(ValueError, match="'CartPole-v1' has a OneHot \\(discrete\\) action space") as err:
        make_env("CartPole-v1")
    assert "\n" not in str(err.value)
