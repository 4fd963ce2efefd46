"""The ultrasound world through TorchRL, Gymnasium and dm_control composer: specs, episodes, seeding."""

from __future__ import annotations

import functools

import gymnasium
import numpy as np
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

import capo_rl.envs  # noqa: F401  (registers the Gymnasium ids)
from capo_rl.envs.composer_env import make_composer_env
from capo_rl.envs.task import TaskConfig
from capo_rl.envs.torchrl_env import SpineUltrasoundEnv

SMALL = (32, 32)


@pytest.fixture(scope="module")
def env():
    return SpineUltrasoundEnv(location="lumbar_2", episode_frames=4, image_shape=SMALL)


def test_torchrl_specs_pass_check_env_specs(env):
    check_env_specs(env, seed=0)


def test_torchrl_rollout_has_the_documented_keys_and_units(env):
    env.set_seed(0)
    td = env.rollout(10, policy=lambda td: td.set("action", torch.tensor([3.0])))
    assert td.batch_size == torch.Size([4])  # stops at the time limit
    for key in ("image", "force", "force_magnitude", "indentation", "probe_pose", "location", "cost"):
        assert ("next", key) in td.keys(True), key
    assert td["next", "image"].shape == (4, 1, *SMALL)
    assert td["next", "truncated"][-1] and not td["next", "terminated"].any()
    assert td["next", "done"][-1]
    # 3 N set-point: the measured force climbs from 0.5 N towards it; indentation is tens of mm (195 N/m)
    f = td["next", "force_magnitude"][:, 0]
    assert 0.5 < f[-1] < 3.5 and bool((f[1:] >= f[:-1] - 0.3).all())
    assert 0.005 < td["next", "indentation"][-1, 0] < 0.03
    assert ((td["next", "reward"] >= 0) & (td["next", "reward"] <= 1)).all()
    assert (td["next", "cost"] == 0).all()


def test_torchrl_seeding_is_deterministic():
    a = SpineUltrasoundEnv(location="thoracic_1", episode_frames=3, image_shape=SMALL)
    b = SpineUltrasoundEnv(location="thoracic_1", episode_frames=3, image_shape=SMALL)
    outs = []
    for e in (a, b):
        e.set_seed(7)
        outs.append(e.rollout(3, policy=lambda td: td.set("action", torch.tensor([4.0]))))
    torch.testing.assert_close(outs[0]["next", "image"], outs[1]["next", "image"], rtol=0, atol=0)
    torch.testing.assert_close(outs[0]["next", "force"], outs[1]["next", "force"], rtol=0, atol=0)


def test_violation_cost_counts_frames_above_the_force_limit():
    env = SpineUltrasoundEnv(location="thoracic_3", episode_frames=30, image_shape=SMALL, force_limit=4.0)
    td = env.rollout(30, policy=lambda td: td.set("action", torch.tensor([8.0])))
    cost = td["next", "cost"][:, 0]
    above = td["next", "force_magnitude"][:, 0] > 4.0
    assert cost[-1] == 1.0 and cost[0] == 0.0
    assert bool((cost[above] == 1.0).all())  # the frame-end force above the limit always costs


def test_parallel_env_and_collector_run_it():
    make = functools.partial(SpineUltrasoundEnv, location="lumbar_1", episode_frames=3, image_shape=SMALL)
    penv = ParallelEnv(2, make, mp_start_method="fork")
    try:
        penv.set_seed(0)
        td = penv.rollout(3, policy=lambda td: td.set("action", torch.full((2, 1), 2.0)))
        assert td.batch_size == torch.Size([2, 3])
        collector = Collector(penv, policy=None, frames_per_batch=6, total_frames=12)
        batches = [b for b in collector]
        collector.shutdown()
        assert len(batches) == 2 and batches[0].numel() == 6
        assert ("next", "cost") in batches[0].keys(True)
    finally:
        if not penv.is_closed:
            penv.close()


def test_gymnasium_ids_follow_safety_gymnasium_conventions():
    env = gymnasium.make("capo_rl/SpineKeyLocation-v0", location="thoracic_2", phantom_seed=5, image_shape=SMALL,
                         max_episode_steps=3)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    steps = 0
    while True:
        obs, reward, terminated, truncated, info = env.step(np.array([2.0], dtype=np.float32))
        steps += 1
        assert {"cost", "force", "indentation"} <= set(info)
        assert isinstance(info["cost"], float) and info["force"] > 0 and info["indentation"] > 0
        if terminated or truncated:
            break
    assert steps == 3 and truncated and not terminated
    assert env.render() is None or env.render().dtype == np.uint8
    with pytest.raises(ValueError, match="location='neck'"):
        gymnasium.make("capo_rl/SpineKeyLocation-v0", location="neck")


def test_gymnasium_scan_terminates_at_the_end_of_the_back():
    env = gymnasium.make("capo_rl/SpineScan-v0", image_shape=SMALL, scan_start=0.10, scan_end=0.103)
    env.reset(seed=0)
    n, terminated = 0, False
    while not terminated:
        _, _, terminated, truncated, info = env.step(np.array([3.0], dtype=np.float32))
        n += 1
        assert not truncated
    assert n == pytest.approx(0.003 / 0.003 / 0.04, abs=1)  # 3 mm at 3 mm/s, 25 frames/s


def test_scan_records_frames_and_poses():
    from capo_rl.envs.task import SpineTask

    task = SpineTask(TaskConfig(task="scan", scan_start=0.2, scan_end=0.2012, record_scan=True, image_shape=SMALL))
    task.reset(seed=0)
    done = False
    while not done:
        *_, done, _, _ = task.step(2.0)
    rec = task.scan_record()
    assert rec["image"].shape[1:] == SMALL and rec["image"].shape[0] == rec["probe_position"].shape[0] >= 10
    assert np.all(np.diff(rec["location"]) > 0)  # moving cranially


def test_composer_environment_steps_with_the_same_simulator():
    env = make_composer_env(TaskConfig(location="lumbar_3", episode_frames=3, image_shape=SMALL))
    ts = env.reset()
    steps = 0
    while not ts.last():
        ts = env.step(np.array([3.0]))
        steps += 1
        assert 0.0 <= ts.reward <= 1.0
    assert steps == 3
    assert ts.observation["image"].shape == (1, *SMALL)
    assert 0.5 < ts.observation["measured_force"][2] < 3.5


def test_detector_reward_transform_scores_a_parallel_batch_in_one_pass():
    from torchrl.envs import TransformedEnv

    from capo_rl.envs.scoring import DetectorScorer
    from capo_rl.envs.torchrl_env import DetectorReward

    make = functools.partial(SpineUltrasoundEnv, location="thoracic_1", episode_frames=3, scorer="analytic")
    penv = TransformedEnv(ParallelEnv(2, make, mp_start_method="fork"), DetectorReward())
    try:
        penv.set_seed(0)
        td = penv.rollout(3, policy=lambda td: td.set("action", torch.full((2, 1), 4.0)))
    finally:
        penv.close()
    images = td["next", "image"].reshape(-1, *td["next", "image"].shape[-2:]).numpy()
    expected, _ = DetectorScorer().locate(images)
    np.testing.assert_allclose(td["next", "reward"].reshape(-1).numpy(), expected, atol=1e-6)
    check_env_specs(TransformedEnv(make(), DetectorReward()), seed=0)
