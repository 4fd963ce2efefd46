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
from capo_rl.envs.task import TaskConfig, make_composer_env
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
    from capo_rl.envs.task import TaskRunner

    task = TaskRunner(TaskConfig(task="scan", scan_start=0.2, scan_end=0.2012, record_scan=True, image_shape=SMALL))
    task.reset(seed=0)
    done = False
    while not done:
        *_, done, _, _ = task.step(2.0)
    rec = task.scan_record()
    assert rec["image"].shape[1:] == SMALL and rec["image"].shape[0] == rec["probe_position"].shape[0] >= 10
    assert np.all(np.diff(rec["location"]) > 0)  # moving cranially


SETPOINTS_N = (1.0, 8.0, 8.0, 8.0, 8.0, 1.0, 1.0)
"""A set-point sequence whose measured force (the shield ramps the set-point) passes the 2.5 N limit of the parity test."""
PARITY_LIMIT_N = 2.5


def _composer_sequence(config: TaskConfig, noise_seed: int) -> dict[str, np.ndarray]:
    env = make_composer_env(config)
    env.task.set_episode_seed(noise_seed)
    env.reset()
    rows = []
    for f in SETPOINTS_N:
        ts = env.step(np.array([f]))
        assert ts.reward == env.task.get_reward(env.physics)
        assert float(ts.observation["cost"][0]) == env.task.get_cost(env.physics)
        rows.append((ts.observation["force"], ts.observation["probe_pose"], ts.reward, ts.observation["cost"][0]))
    assert ts.last() and ts.discount == 1.0  # the episode length: a truncation
    return _stack(rows)


def _stack(rows) -> dict[str, np.ndarray]:
    force, pose, reward, cost = zip(*rows, strict=True)
    return {"force": np.stack(force), "pose": np.stack(pose), "reward": np.array(reward, np.float32),
            "cost": np.array(cost, np.float32)}


def test_composer_torchrl_and_gymnasium_envs_give_identical_sequences():
    config = TaskConfig(location="thoracic_1", episode_frames=len(SETPOINTS_N), image_shape=SMALL, force_limit=PARITY_LIMIT_N,
                        scorer="analytic")
    gym_env = gymnasium.make("capo_rl/SpineKeyLocation-v0", max_episode_steps=len(SETPOINTS_N), location="thoracic_1",
                             image_shape=SMALL, force_limit=PARITY_LIMIT_N, scorer="analytic")
    gym_env.reset(seed=3)
    rows = []
    for f in SETPOINTS_N:
        obs, reward, terminated, truncated, info = gym_env.step(np.array([f], dtype=np.float32))
        rows.append((obs["force"], obs["probe_pose"], reward, info["cost"]))
    assert truncated and not terminated
    from_gym = _stack(rows)
    # the Gymnasium env draws the episode's noise seed from its seeded np_random; give the others that seed
    noise_seed = int(gymnasium.utils.seeding.np_random(3)[0].integers(2 ** 31))
    from_composer = _composer_sequence(config, noise_seed)
    torchrl_env = SpineUltrasoundEnv(config)
    torchrl_env.set_seed(noise_seed)
    actions = iter(SETPOINTS_N)
    td = torchrl_env.rollout(len(SETPOINTS_N), policy=lambda td: td.set("action", torch.tensor([next(actions)])))
    from_torchrl = {"force": td["next", "force"].numpy(), "pose": td["next", "probe_pose"].numpy(),
                    "reward": td["next", "reward"][:, 0].numpy(), "cost": td["next", "cost"][:, 0].numpy()}
    assert bool(td["next", "truncated"][-1]) and not td["next", "terminated"].any()
    for key in from_composer:
        np.testing.assert_array_equal(from_gym[key], from_composer[key], err_msg=f"gymnasium vs composer: {key}")
        np.testing.assert_array_equal(from_torchrl[key], from_composer[key], err_msg=f"torchrl vs composer: {key}")
    # the sequence is not trivial: the force follows the set-points across the limit, and the cost sees it
    assert from_composer["cost"].max() == 1.0 and from_composer["cost"][0] == 0.0
    assert from_composer["reward"].max() > 0.0 and from_composer["force"][:, 2].max() > PARITY_LIMIT_N


def test_composer_scan_terminates_at_the_end_with_discount_zero_and_records_every_frame():
    env = make_composer_env(TaskConfig(task="scan", scan_start=0.10, scan_end=0.1012, record_scan=True,
                                       image_shape=SMALL, scorer="analytic"))
    ts = env.reset()
    steps = 0
    while not ts.last():
        ts = env.step(np.array([3.0]))
        steps += 1
    assert ts.discount == 0.0 and steps in (10, 11)  # 1.2 mm at 3 mm/s: 0.4 s = 10 frames of 40 ms (11 if rounding falls short)
    record = env.task.scan_record()
    assert record["image"].shape == (steps, *SMALL)
    np.testing.assert_allclose(record["location"][-1], ts.observation["location"][0], atol=1e-6)
    assert set(ts.observation) == {"image", "force", "force_magnitude", "indentation", "probe_pose", "location",
                                   "peak_force", "violation", "cost"}


def test_composer_env_draws_a_noise_seed_from_its_random_state():
    config = TaskConfig(location="lumbar_3", episode_frames=2, image_shape=SMALL, scorer="analytic")
    images = []
    for random_state in (0, 0, 1):
        env = make_composer_env(config, random_state=random_state)
        env.reset()
        images.append(env.step(np.array([3.0])).observation["image"])
    np.testing.assert_array_equal(images[0], images[1])
    assert not np.array_equal(images[0], images[2])


def test_detector_reward_transform_scores_a_parallel_batch_in_one_pass():
    from torchrl.envs import TransformedEnv

    from capo_rl.envs.imaging.scoring import DetectorScorer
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


def test_a_reset_keeps_the_compiled_model_and_gives_a_fresh_envs_episode():
    """composer does not recompile the MJCF model on reset (``recompile_mjcf_every_episode=False``): the same
    physics object serves every episode, and an episode after earlier ones equals a fresh env's, frame for frame."""
    config = TaskConfig(location="lumbar_2", episode_frames=4, image_shape=SMALL)
    used = make_composer_env(config)
    used.task.set_episode_seed(3)
    used.reset()
    physics = used.physics
    for setpoint in (2.0, 6.0, 9.0):
        used.step(np.array([setpoint]))
    used.task.set_episode_seed(7)
    first = used.reset()
    assert used.physics is physics
    fresh = make_composer_env(config)
    fresh.task.set_episode_seed(7)
    expected = fresh.reset()
    np.testing.assert_array_equal(first.observation["image"], expected.observation["image"])
    for setpoint in (4.0, 8.0, 3.0):
        a, b = used.step(np.array([setpoint])), fresh.step(np.array([setpoint]))
        assert a.reward == b.reward
        for key in ("image", "force", "indentation", "probe_pose"):
            np.testing.assert_array_equal(a.observation[key], b.observation[key], err_msg=key)
