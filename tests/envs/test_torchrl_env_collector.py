"""``EpisodeCollector`` gives the batches torchrl's ``Collector`` gives for the ultrasound env, bit for bit."""

from __future__ import annotations

import pytest
import torch
from torchrl.collectors import Collector

from capo_rl.algos.env_factory import make_training_env
from capo_rl.algos.trainer import episode_collector
from capo_rl.envs.torchrl_env import EpisodeCollector
from capo_rl.modules import GaussianPolicy

ENV = "capo_rl.envs.torchrl_env:make_key_location_env"
SMALL = (32, 32)


def _batches(fast: bool, env_kwargs: dict, horizon: int, frames: int, batches: int, init_mean: float,
             clip: bool = True):
    """``batches`` batches (each on its own env seed, as the trainer draws them) and torch's random state after."""
    torch.manual_seed(0)
    env, _ = make_training_env(ENV, 1, False, horizon, seed=3, env_kwargs=env_kwargs, clip_actions=clip)
    actor = GaussianPolicy((1, *env_kwargs.get("image_shape", SMALL)), 1, hidden=(16,), init_mean=init_mean,
                           init_std=1.5, learn_std=False, obs_key="image")
    if fast:
        collector = episode_collector(env, actor, frames)
        assert isinstance(collector, EpisodeCollector)
    else:
        collector = Collector(env, actor, frames_per_batch=frames, total_frames=frames * batches,
                              reset_at_each_iter=True, max_frames_per_traj=0, auto_register_policy_transforms=False)
    stream = iter(collector)
    out = []
    for k in range(batches):
        env.set_seed(3 + 5 * k)
        out.append(next(stream))
    return out, torch.get_rng_state()


def _assert_same(reference, fast) -> None:
    assert set(reference.keys(True, True)) == set(fast.keys(True, True))
    for key in reference.keys(True, True):
        a, b = reference.get(key), fast.get(key)
        assert (a.dtype, a.shape) == (b.dtype, b.shape), key
        assert torch.equal(a.nan_to_num(), b.nan_to_num()) if a.is_floating_point() else torch.equal(a, b), key
        if a.is_floating_point():
            assert torch.equal(a.isnan(), b.isnan()), key


@pytest.mark.parametrize("env_kwargs, horizon, frames, init_mean, clip", [
    # the reproduce sweep's shape: 5 episodes of 20 frames, truncated by the env and the StepCounter alike
    ({"location": "lumbar_2", "episode_frames": 20}, 20, 100, 0.5, True),
    # the StepCounter cuts episodes (5 < 7 frames), the batch ends mid-episode, no action clip
    ({"location": "thoracic_1", "episode_frames": 7}, 5, 23, 0.5, False),
    # shield trips terminate episodes early (a mean above the largest set-point, a hard limit just over it)
    ({"location": "lumbar_1", "episode_frames": 20, "max_setpoint": 6.5, "hard_limit": 6.6}, 20, 60, 8.0, True),
])
def test_batches_equal_torchrls_collector_bit_for_bit(env_kwargs, horizon, frames, init_mean, clip):
    env_kwargs = {"scorer": "deferred", "image_shape": SMALL, **env_kwargs}
    reference, reference_rng = _batches(False, env_kwargs, horizon, frames, 3, init_mean, clip)
    fast, fast_rng = _batches(True, env_kwargs, horizon, frames, 3, init_mean, clip)
    for a, b in zip(reference, fast, strict=True):
        _assert_same(a, b)
    assert torch.equal(reference_rng, fast_rng)  # the same draws: the next update and batch see the same stream
    if env_kwargs.get("hard_limit"):
        assert bool(torch.cat([b["next", "terminated"] for b in reference]).any())  # the case really terminates


def test_other_wrappings_fall_back_to_torchrls_collector():
    env, _ = make_training_env("capo_rl/PendulumCost-v0", 1, False, 5, seed=0)
    actor = GaussianPolicy(3, 1, hidden=(8,))
    assert episode_collector(env, actor, 10) is None  # a Gymnasium env has no episode_collector
    spine, _ = make_training_env(ENV, 2, False, 5, seed=0, env_kwargs={"image_shape": SMALL, "scorer": "deferred"})
    assert episode_collector(spine, GaussianPolicy((1, *SMALL), 1, hidden=(8,), obs_key="image"), 10) is None  # batched
