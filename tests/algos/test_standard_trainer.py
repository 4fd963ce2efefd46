"""The standard (OmniSafe-style) setup: fixed-size batches across episode ends, several envs, observation
normalization kept in checkpoints, GAE bootstrapping at a batch cut, the undiscounted episode cost as ``J_C``,
action clipping, the Safety velocity suite, the ``standard`` preset and its one-line errors.

Every run here is tiny (Pendulum, tens of steps, 8-unit networks); the oracles are numpy sums, floor
arithmetic of episode ends, the critics evaluated directly and Gymnasium's own reward terms.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv

import capo_rl.envs  # noqa: F401  (registers the Safety velocity suite)
from capo_rl.algos import trainer
from capo_rl.algos.cli import main
from capo_rl.algos.config import TrainConfig, config_for
from capo_rl.algos.env_factory import make_env, make_training_env
from capo_rl.algos.episodes import EpisodeTracker
from capo_rl.algos.trainer import read_rows, train
from capo_rl.envs.safety_velocity import VELOCITY_THRESHOLDS, VelocityCost
from capo_rl.modules import GaussianPolicy, RunningNorm

PENDULUM = "capo_rl/PendulumCost-v0"
T = 30
"""The episode length of the fixed-size-batch runs: Pendulum never terminates, so episodes end at T, 2T, ..."""
COSTLY = 'env_kwargs={"speed_limit": 1.0}'
"""PendulumCost with a low speed limit: most batches carry cost, so ``J_C`` checks can tell measures apart."""
STANDARD_TINY = [f"max_episode_steps={T}", "hidden=8,8", "critic_hidden=8,8", "value_epochs=1", COSTLY]
CLOCKS = ("wall_time_s", "collect_time_s", "update_time_s")


def _standard(algo: str, out, *extra: str) -> TrainConfig:
    return config_for(algo, PENDULUM, [*STANDARD_TINY, f"out={out}", *extra], preset="standard")


def _rows(run_dir) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in CLOCKS} for r in read_rows(run_dir)]


def _ended_in_batch(steps_per_env: int, horizon: int, iteration: int) -> int:
    """Episodes (all of length ``horizon``, ending at steps horizon, 2 horizon, ...) that end in batch ``iteration``
    of ``steps_per_env`` steps: the multiples of ``horizon`` in ``(i S, (i + 1) S]``."""
    return (iteration + 1) * steps_per_env // horizon - iteration * steps_per_env // horizon


# ---------------------------------------------------------------------------- 1. EpisodeTracker
def _stream(done: np.ndarray, terminated: np.ndarray, seed: int, num_costs: int = 2):
    """Rewards and costs on a grid of 1/8 (every partial sum exact in float32 and float64) for a ``[E, N]`` stream."""
    rng = np.random.default_rng(seed)
    reward = rng.integers(-40, 41, size=done.shape) / 8.0
    cost = rng.integers(0, 9, size=(*done.shape, num_costs)) / 4.0
    return reward, cost, done, terminated


def _chunk(reward, cost, done, terminated, lo: int, hi: int, squeeze: bool) -> TensorDict:
    """Steps ``lo:hi`` of the stream as a collector-like batch (``[hi - lo]`` when ``squeeze``, else ``[E, hi - lo]``)."""
    sl = (slice(None), slice(lo, hi))
    nxt = {"reward": torch.tensor(reward[sl], dtype=torch.float32).unsqueeze(-1),
           "cost": torch.tensor(cost[sl], dtype=torch.float32),
           "done": torch.tensor(done[sl]).unsqueeze(-1), "terminated": torch.tensor(terminated[sl]).unsqueeze(-1)}
    shape = [done.shape[0], hi - lo]
    td = TensorDict({"next": TensorDict(nxt, batch_size=shape)}, batch_size=shape)
    return td[0] if squeeze else td


def _oracle_episodes(reward, cost, done, terminated, cuts):
    """Per chunk of ``cuts``: (return, costs, length, terminated) of each episode ending in it, by numpy sums
    over the whole stream (sorted: the order among envs is not the claim)."""
    per_chunk = [[] for _ in range(len(cuts) - 1)]
    for env in range(done.shape[0]):
        start = 0
        for end in np.flatnonzero(done[env]):
            chunk = int(np.searchsorted(cuts, end, side="right")) - 1
            per_chunk[chunk].append((float(reward[env, start:end + 1].sum()),
                                     tuple(cost[env, start:end + 1].sum(0).tolist()),
                                     int(end + 1 - start), bool(terminated[env, end])))
            start = end + 1
    return [sorted(episodes) for episodes in per_chunk]


def test_episode_tracker_discounts_each_episode_from_its_own_first_step():
    rng = np.random.default_rng(3)
    T, gamma = 47, 0.9
    done = np.zeros((2, T), dtype=bool)
    done[0, [6, 19, 40]] = done[1, [0, 28]] = True
    reward, cost, _, _ = _stream(done, done.copy(), seed=3)
    cost = rng.integers(0, 2, size=cost.shape).astype(np.float64)
    tracker = EpisodeTracker(num_envs=2, num_costs=2, gamma=gamma)
    ended = []
    for a, b in zip([0, 5, 20, 33], [5, 20, 33, T], strict=True):
        ended += tracker.update(_chunk(reward, cost, done, done, a, b, squeeze=False)).discounted_costs
    oracle = []
    for env in range(2):
        start = 0
        for end in np.flatnonzero(done[env]):
            powers = gamma ** np.arange(end + 1 - start)
            oracle.append((powers[:, None] * cost[env, start:end + 1]).sum(0).tolist())
            start = end + 1
    assert np.allclose(sorted(ended), sorted(oracle), rtol=0, atol=1e-12) and len(ended) == 5


def _feed(tracker, reward, cost, done, terminated, cuts, squeeze):
    out = []
    for lo, hi in zip(cuts[:-1], cuts[1:], strict=True):
        ended = tracker.update(_chunk(reward, cost, done, terminated, lo, hi, squeeze))
        out.append((ended, sorted(zip(ended.returns, map(tuple, ended.costs), ended.lengths, ended.terminated,
                                      strict=True))))
    return out


def _mask_at(n: int, idx) -> np.ndarray:
    m = np.zeros(n, dtype=bool)
    m[list(idx)] = True
    return m


def test_episode_tracker_matches_numpy_sums_over_a_single_env_stream():
    # episodes 0-2, 3 (one step), 4-17 (spans four chunks), 18-24 (ends at its chunk's last step), 25-39;
    # 40-43 runs on past the last chunk
    n = 44
    done = _mask_at(n, [2, 3, 17, 24, 39])[None]
    terminated = _mask_at(n, [3, 24])[None]
    reward, cost, done, terminated = _stream(done, terminated, seed=0)
    cuts = [0, 5, 11, 12, 25, 33, 40, 44]
    tracker = EpisodeTracker(num_envs=1, num_costs=2)
    got = _feed(tracker, reward, cost, done, terminated, cuts, squeeze=True)
    expected = _oracle_episodes(reward, cost, done, terminated, cuts)
    assert [len(e) for e in expected] == [2, 0, 0, 2, 0, 1, 0]  # the layout the comment describes
    assert [g for _, g in got] == expected  # exact: every sum lies on the 1/8 grid
    # the episode in progress is carried, not reported: its partial sums sit in the tracker
    assert float(tracker.reward[0]) == reward[0, 40:].sum() and int(tracker.length[0]) == 4
    assert tracker.cost[0].tolist() == cost[0, 40:].sum(0).tolist()
    # the means of a chunk's episodes, and None for a chunk that ended none
    stats = got[3][0].stats(("a", "b"))
    rets, costs, lengths, terms = zip(*expected[3], strict=True)
    # gamma = 1 (the tracker's default): the discounted sums equal the plain ones
    assert stats == {"episodes": 2, "return_mean": np.mean(rets), "cost_mean/a": np.mean([c[0] for c in costs]),
                     "cost_discounted_mean/a": np.mean([c[0] for c in costs]),
                     "cost_mean/b": np.mean([c[1] for c in costs]), "cost_discounted_mean/b": np.mean([c[1] for c in costs]),
                     **{f"{name}/{key}": pytest.approx(np.std([c[i] for c in costs], ddof=1) / np.sqrt(len(costs)))
                        for name in ("cost_sem", "cost_discounted_sem") for i, key in enumerate("ab")},
                     "episode_length_mean": np.mean(lengths), "terminated_frac": np.mean(terms)}
    none = dict.fromkeys(["return_mean", "cost_mean/a", "cost_discounted_mean/a", "cost_mean/b", "cost_discounted_mean/b",
                          "cost_sem/a", "cost_discounted_sem/a", "cost_sem/b", "cost_discounted_sem/b",
                          "episode_length_mean", "terminated_frac"])
    assert got[1][0].stats(("a", "b")) == {"episodes": 0, **none}


def test_episode_tracker_matches_numpy_sums_over_two_env_streams():
    n = 30
    # env 0 ends at chunk ends (6, 13) and at the stream's end; env 1 ends a 1-step episode first, then one
    # spanning three chunks (1-20), then a 1-step one at its chunk's last step (21)
    done = np.stack([_mask_at(n, [6, 13, 29]), _mask_at(n, [0, 20, 21])])
    terminated = np.stack([_mask_at(n, [13]), _mask_at(n, [0, 21])])
    reward, cost, done, terminated = _stream(done, terminated, seed=1)
    cuts = [0, 7, 14, 22, 30]
    got = _feed(EpisodeTracker(num_envs=2, num_costs=2), reward, cost, done, terminated, cuts, squeeze=False)
    expected = _oracle_episodes(reward, cost, done, terminated, cuts)
    assert [len(e) for e in expected] == [2, 1, 2, 1]
    assert [g for _, g in got] == expected


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_episode_tracker_matches_numpy_sums_on_random_streams_and_cuts(seed):
    rng = np.random.default_rng(seed)
    n = 120
    done = rng.random((2, n)) < 0.12
    terminated = done & (rng.random((2, n)) < 0.5)
    reward, cost, done, terminated = _stream(done, terminated, seed=seed)
    cuts = [0, *sorted(rng.choice(np.arange(1, n), size=9, replace=False).tolist()), n]
    got = _feed(EpisodeTracker(num_envs=2, num_costs=2), reward, cost, done, terminated, cuts, squeeze=False)
    expected = _oracle_episodes(reward, cost, done, terminated, cuts)
    assert sum(map(len, expected)) == int(done.sum()) > 10
    assert [g for _, g in got] == expected


def test_episode_tracker_refuses_a_batch_of_the_wrong_width():
    reward, cost, done, terminated = _stream(np.zeros((3, 4), dtype=bool), np.zeros((3, 4), dtype=bool), seed=0)
    with pytest.raises(ValueError, match=r"expected a \[T\] or \[2, T\] batch, got batch_size \(3, 4\)"):
        EpisodeTracker(num_envs=2, num_costs=2).update(_chunk(reward, cost, done, terminated, 0, 4, squeeze=False))


# ---------------------------------------------------------------------------- 2. steps_per_iteration, one env
def test_episode_cost_needs_a_whole_episode_per_env_and_leaves_no_run_directory(tmp_path):
    with pytest.raises(ValueError, match=rf"steps_per_iteration=20 gives each of num_envs=1 env\(s\) 20 steps, "
                                         rf"fewer than one episode \(T={T}\)") as err:
        train(_standard("capo", tmp_path / "short", "steps_per_iteration=20", "iterations=1"))
    assert "\n" not in str(err.value) and not (tmp_path / "short").exists()


def test_steps_per_iteration_runs_across_episode_boundaries(tmp_path):
    steps = 50  # episodes end at 30 | 60, 90 | 120, 150: the third batch ends exactly at an episode end
    summary = train(_standard("capo", tmp_path / "run", f"steps_per_iteration={steps}", "iterations=3"))
    rows = _rows(tmp_path / "run")
    assert [r["frames"] for r in rows] == [steps * (i + 1) for i in range(3)] and summary["total_frames"] == 3 * steps
    assert [r["episodes"] for r in rows] == [_ended_in_batch(steps, T, i) for i in range(3)] == [1, 2, 2]
    for r in rows:
        assert r["episode_length_mean"] == T and r["terminated_frac"] == 0.0
        assert 0.0 <= r["cost_mean"] <= T and r["return_mean"] < 0.0  # Pendulum's reward is never positive
        # 6. cost_measure=episode: J_C is the undiscounted mean episode cost, the feasibility is judged on it; the
        # standard preset's CAPO constrains it plus one standard error and the measured bias (PRESET_ALGO_FIELDS)
        margin = (r.get("cost_sem") or 0.0) + (r.get("cost_bias") or 0.0)
        assert r["algo/cost_value"] == pytest.approx(r["cost_mean"] + margin, rel=1e-6, abs=1e-6)
        assert r["feasible"] == (r["cost_mean"] <= 25.0) and r["cost_limit"] == 25.0
    assert any(r["cost_mean"] > 1.0 for r in rows)  # the check above compares real costs, not zeros


# ---------------------------------------------------------------------------- 3. num_envs=2 (SerialEnv)
def test_two_serial_envs_split_the_batch_and_repeat_with_the_same_seed(tmp_path, monkeypatch):
    steps = 100  # 50 steps per env: each env ends 1, 2, 2 episodes
    shapes = []
    real_update = EpisodeTracker.update

    def spy(self, batch):
        shapes.append(tuple(batch.batch_size))
        return real_update(self, batch)

    monkeypatch.setattr(EpisodeTracker, "update", spy)
    runs = {}
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        train(_standard("ppo_lag", tmp_path / name, f"steps_per_iteration={steps}", "num_envs=2", "iterations=3",
                        f"seed={seed}"))
        runs[name] = _rows(tmp_path / name)
    assert shapes == [(2, steps // 2)] * 9  # every batch: two envs, an even split
    rows = runs["a"]
    assert [r["frames"] for r in rows] == [100, 200, 300]
    assert [r["episodes"] for r in rows] == [2 * _ended_in_batch(steps // 2, T, i) for i in range(3)] == [2, 4, 4]
    assert all(r["episode_length_mean"] == T for r in rows)
    assert runs["a"] == runs["b"]  # same seed: identical rows, loss diagnostics included
    assert runs["c"][0]["return_mean"] != runs["a"][0]["return_mean"]  # the seed matters (the check can fail)


# ---------------------------------------------------------------------------- 4. normalization on resume
def _normalizers(loss_state: dict) -> dict[str, dict[str, torch.Tensor]]:
    """``prefix -> {"count", "mean", "m2"}`` of every :class:`RunningNorm` in a loss's saved state."""
    out: dict[str, dict[str, torch.Tensor]] = {}
    for key, value in loss_state.items():
        prefix, _, name = key.rpartition(".")
        if name in ("count", "mean", "m2") and f"{prefix}.m2" in loss_state:
            out.setdefault(prefix, {})[name] = value
    return out


WHOLE = ["trajectories_per_iteration=2", "max_episode_steps=20", "hidden=8", "critic_hidden=8", "value_epochs=1",
         "estimator=gae", "normalize_observations=true", COSTLY]


def _whole(out, iterations: int, *extra: str) -> TrainConfig:
    return config_for("capo", PENDULUM, [*WHOLE, f"iterations={iterations}", f"out={out}", "resume=true", *extra])


def test_observation_normalization_is_saved_and_restored_on_resume(tmp_path, monkeypatch):
    """Whole-episode batches (a reset each), so a resumed run is exact; the normalizer's statistics are the
    numpy mean and variance of every valid observation of the batches so far (the env's raw observations)."""
    observed: list[np.ndarray] = []
    real_collect = trainer.collect

    def spy(cfg, env, batches, iteration, tracker):
        batch, stats = real_collect(cfg, env, batches, iteration, tracker)
        observed.append(batch["observation"][batch["collector", "mask"]].double().numpy().copy())
        return batch, stats

    monkeypatch.setattr(trainer, "collect", spy)
    train(_whole(tmp_path / "whole", 3))
    whole = _rows(tmp_path / "whole")
    cut = tmp_path / "cut"
    states = []
    observed.clear()
    for iterations in (1, 2):
        train(_whole(cut, iterations))
        states.append(torch.load(cut / trainer.CHECKPOINT, weights_only=True))
    shutil.copytree(cut, tmp_path / "forgetful")
    train(_whole(cut, 3))
    assert _rows(cut) == whole  # resumed 2 -> 3: the rows of the uninterrupted run, bit for bit
    assert len(observed) == 3 and [len(o) for o in observed] == [40, 40, 40]  # 2 episodes x 20 steps each

    for n, state in enumerate(states):  # after iteration n: the statistics of batches 0..n
        seen = np.concatenate(observed[:n + 1])
        norms = _normalizers(state["loss"])
        assert len(norms) == 3  # the actor's and both critics': one shared normalizer
        for stats in norms.values():
            assert float(stats["count"]) == len(seen) == 40 * (n + 1)
            np.testing.assert_allclose(stats["mean"].numpy(), seen.mean(0), rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(stats["m2"].numpy() / len(seen), seen.var(0), rtol=1e-10, atol=1e-12)
        assert float(np.abs(seen.mean(0)).max()) > 0.05 and not np.allclose(seen.var(0), 1.0)  # not the identity

    # without restoring the normalizer the resumed run differs: the row check above can fail
    real_restore = trainer.restore_checkpoint

    def forgetful_restore(*args, **kwargs):
        real_restore(*args, **kwargs)
        loss = args[1] if len(args) > 1 else kwargs["loss"]
        for module in loss.modules():
            if isinstance(module, RunningNorm):
                module.count.zero_(), module.mean.zero_(), module.m2.zero_()

    monkeypatch.setattr(trainer, "restore_checkpoint", forgetful_restore)
    train(_whole(tmp_path / "forgetful", 3))
    forgetful = _rows(tmp_path / "forgetful")
    assert forgetful[:2] == whole[:2] and forgetful[2]["return_mean"] != whole[2]["return_mean"]


# ---------------------------------------------------------------------------- 5. GAE at a batch cut
@pytest.mark.parametrize("lam", [0.0, 0.95])
def test_gae_bootstraps_the_step_a_batch_cuts(lam):
    """50 steps of T=30 episodes: one ends by the time limit at step 29, the next is cut by the batch at 49.

    Oracle: the critics evaluated directly and the GAE recursion in numpy, ``A_t = delta_t + gamma lambda A_{t+1}``
    within a trajectory, ``delta_t = r_t + gamma (1 - terminated_t) V(s'_t) - V(s_t)`` (Pendulum never terminates,
    so both trajectory ends bootstrap from ``V`` of their next observation)."""
    torch.manual_seed(0)
    cfg = config_for("capo", PENDULUM, [f"max_episode_steps={T}", "steps_per_iteration=50", "estimator=gae",
                                        f"gae_lambda={lam}", "hidden=8", "critic_hidden=8", COSTLY])
    env, _ = make_training_env(PENDULUM, max_episode_steps=T, seed=0, env_kwargs=cfg.env_kwargs)
    actor = GaussianPolicy((3,), 1, hidden=cfg.hidden)
    loss = trainer.make_loss(cfg, actor, (3,))
    collector = Collector(env, actor, frames_per_batch=50, total_frames=50, reset_at_each_iter=False,
                          auto_register_policy_transforms=False)
    batch, _ = trainer.collect(cfg, env, iter(collector), 0, EpisodeTracker(1, 1))
    collector.shutdown()
    mask = batch["collector", "mask"]
    assert batch.batch_size == (2, T) and mask.sum(1).tolist() == [30, 20]
    done = batch["next", "done"].reshape(2, T)
    assert bool(done[0, 29]) and bool(batch["next", "truncated"].reshape(2, T)[0, 29])  # the time limit
    assert not bool(done[1, 19]) and not bool(batch["next", "terminated"].any())  # the batch's cut: not done

    gamma = cfg.gamma
    for which, net, key, signal in ((None, loss.value_network, "state_value", ("next", "reward")),
                                    (0, loss.cost_value_network, "state_cost_value", ("next", "cost"))):
        with torch.no_grad():
            v = net(batch.select("observation").clone())[key].reshape(2, T).double().numpy()
            v_next = net(batch["next"].select("observation").clone())[key].reshape(2, T).double().numpy()
        r = batch[signal].reshape(2, T).double().numpy()
        delta = r + gamma * v_next - v
        expected = np.zeros((2, T))
        for i, length in enumerate(mask.sum(1).tolist()):
            acc = 0.0
            for t in reversed(range(length)):
                acc = delta[i, t] + gamma * lam * acc
                expected[i, t] = acc
        advantage, target = loss._advantages(batch, mask, which)
        np.testing.assert_allclose(advantage.double().numpy(), expected, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(target.double().numpy(), (expected + v) * mask.numpy(), rtol=1e-5, atol=1e-5)
        # the cut step's bootstrap term is far above the tolerance: a non-bootstrapped end would fail
        assert abs(gamma * v_next[1, 19]) > 1e-2 and abs(gamma * v_next[0, 29]) > 1e-2


# ---------------------------------------------------------------------------- 6. J_C by cost_measure
@pytest.mark.parametrize(("algo", "measure"), [("capo", "episode"), ("capo", "discounted"), ("ppo_lag", "episode"),
                                               ("cpo", "discounted")])
def test_the_loss_gets_the_measured_episode_cost_as_j_c(algo, measure, tmp_path):
    cfg = config_for(algo, PENDULUM, ["iterations=2", "trajectories_per_iteration=2", "max_episode_steps=20", "hidden=8",
                                      f"cost_measure={measure}", "cost_limit=5", COSTLY, f"out={tmp_path / 'r'}"])
    train(cfg)
    rows = _rows(tmp_path / "r")
    name = "cost_mean" if measure == "episode" else "cost_discounted_mean"
    for r in rows:
        assert r["algo/cost_value"] == pytest.approx(r[name], rel=1e-6, abs=1e-6)
        assert r["feasible"] == (r[name] <= 5.0)
    # the two measures really differ here (the discount shrinks a 20-step cost sum by well over 1%)
    assert any(r["cost_mean"] > 1.0 and r["cost_mean"] > 1.02 * r["cost_discounted_mean"] for r in rows)
    assert json.loads((tmp_path / "r" / "config.json").read_text())["cost_limit_bounds"].startswith(
        "the mean undiscounted" if measure == "episode" else "the mean discounted")


@pytest.mark.parametrize("measure", ["episode", "discounted"])
def test_cost_margin_se_gives_the_loss_an_upper_bound_and_the_rows_the_mean(measure, tmp_path):
    cfg = config_for("cpo", PENDULUM, ["iterations=2", "trajectories_per_iteration=3", "max_episode_steps=20", "hidden=8",
                                       f"cost_measure={measure}", "cost_limit=5", COSTLY, "cost_margin_se=2",
                                       f"out={tmp_path / 'r'}"])
    train(cfg)
    name, sem = ("cost_mean", "cost_sem") if measure == "episode" else ("cost_discounted_mean", "cost_discounted_sem")
    for r in _rows(tmp_path / "r"):
        assert r[sem] > 0  # three episodes from different starts: their costs differ
        assert r["algo/cost_value"] == pytest.approx(r[name] + 2 * r[sem], rel=1e-6)
        assert r["feasible"] == (r[name] <= 5.0)  # what is reported stays the plain mean
    with pytest.raises(ValueError, match="cost_margin_se=-1.0 must be a finite number >= 0"):
        config_for("cpo", PENDULUM, ["cost_margin_se=-1"])


@pytest.mark.parametrize("algo", ["cpo", "capo"])
def test_cost_bias_window_adds_the_mean_prediction_error_and_resumes(algo, tmp_path):
    """Each batch's error is its measured cost minus the last update's linear prediction, recomputed here from the
    rows; the loss gets the measured cost plus the positive mean of the last two errors; a resumed run goes on."""
    options = ["trajectories_per_iteration=3", "max_episode_steps=20", "hidden=8", "cost_measure=episode",
               "cost_limit=5", COSTLY, "cost_bias_window=2", f"out={tmp_path / 'r'}", "resume=true"]
    train(config_for(algo, PENDULUM, ["iterations=2", *options]))
    train(config_for(algo, PENDULUM, ["iterations=5", *options]))
    rows = _rows(tmp_path / "r")
    assert len(rows) == 5
    errors = []
    for previous, row in zip(rows, rows[1:], strict=False):
        predicted = previous["cost_mean"] + previous["cost_predicted_change"]
        assert previous["cost_predicted_change"] == pytest.approx(previous["algo/predicted_cost"]
                                                                  - previous["algo/cost_value"], abs=1e-4)
        assert row["cost_prediction_error"] == pytest.approx(row["cost_mean"] - predicted, abs=1e-4)
        errors.append(row["cost_prediction_error"])
        shift = max(0.0, sum(errors[-2:]) / len(errors[-2:]))
        assert row["cost_bias"] == pytest.approx(shift, abs=1e-4)
        assert row["algo/cost_value"] == pytest.approx(row["cost_mean"] + shift, abs=1e-4)
    assert rows[0]["cost_bias"] == 0.0 and "cost_prediction_error" not in rows[0]
    with pytest.raises(ValueError, match="cost_bias_window=3 needs a loss that predicts its cost"):
        config_for("ppo_lag", PENDULUM, ["cost_bias_window=3"])


@pytest.mark.parametrize("limit", [20.0, 40.0])
def test_cost_bias_steps_feasible_averages_only_the_errors_of_feasible_updates_and_resumes(limit, tmp_path):
    """``cost_bias_steps=feasible``: the correction is the positive mean of the last two errors of updates whose given
    cost was at or under the limit, recomputed here from the rows (recoveries' errors are measured and logged, not
    counted); a run resumed after three updates gives the same rows as one run straight through."""
    options = ["trajectories_per_iteration=3", "max_episode_steps=20", "hidden=8", "cost_measure=episode",
               f"cost_limit={limit}", COSTLY, "cost_bias_window=2", "cost_bias_steps=feasible", "resume=true"]
    train(config_for("cpo", PENDULUM, ["iterations=3", *options, f"out={tmp_path / 'r'}"]))
    train(config_for("cpo", PENDULUM, ["iterations=8", *options, f"out={tmp_path / 'r'}"]))
    train(config_for("cpo", PENDULUM, ["iterations=8", *options, f"out={tmp_path / 'straight'}"]))
    rows, straight = _rows(tmp_path / "r"), _rows(tmp_path / "straight")
    assert [r["cost_bias"] for r in rows] == pytest.approx([r["cost_bias"] for r in straight], abs=1e-6)
    counted, skipped = [], 0
    for previous, row in zip(rows, rows[1:], strict=False):
        if previous["algo/cost_value"] <= limit:
            counted.append(row["cost_prediction_error"])
        else:
            skipped += 1
        shift = max(0.0, sum(counted[-2:]) / len(counted[-2:])) if counted else 0.0
        assert row["cost_bias"] == pytest.approx(shift, abs=1e-4)
        assert row["algo/cost_value"] == pytest.approx(row["cost_mean"] + shift, abs=1e-4)
    assert counted and skipped  # both kinds of update occurred, so the rule was exercised both ways
    with pytest.raises(ValueError, match="cost_bias_steps='recovery'"):
        config_for("cpo", PENDULUM, ["cost_bias_steps=recovery"])
    with pytest.raises(ValueError, match="cost_bias_steps='feasible' needs cost_bias_window >= 1"):
        config_for("cpo", PENDULUM, ["cost_bias_steps=feasible"])


def test_cost_pool_batches_gives_the_losses_the_mean_over_the_last_batches_episodes_and_resumes(tmp_path):
    """``cost_pool_batches=3``: the losses' ``J_C`` is the mean over the last three batches' ended episodes plus one
    standard error of it, both recomputed here from the rows' own per-batch statistics (the pooled sample variance
    from each batch's ``sem^2 n`` and the spread of the batch means); a run resumed after two updates gives the same
    rows as one run straight through; other algorithms refuse the setting in one line."""
    options = ["trajectories_per_iteration=3", "max_episode_steps=20", "hidden=8", "cost_measure=episode",
               "cost_limit=5", COSTLY, "cost_pool_batches=3", "cost_margin_se=1", "resume=true"]
    train(config_for("cpo", PENDULUM, ["iterations=2", *options, f"out={tmp_path / 'r'}"]))
    train(config_for("cpo", PENDULUM, ["iterations=6", *options, f"out={tmp_path / 'r'}"]))
    train(config_for("cpo", PENDULUM, ["iterations=6", *options, f"out={tmp_path / 'straight'}"]))
    rows, straight = _rows(tmp_path / "r"), _rows(tmp_path / "straight")
    assert [r["algo/cost_value"] for r in rows] == pytest.approx([r["algo/cost_value"] for r in straight], rel=1e-6)
    for i, row in enumerate(rows):
        window = rows[max(0, i - 2):i + 1]
        n = np.array([r["episodes"] for r in window], dtype=float)
        means = np.array([r["cost_mean"] for r in window])
        variances = np.array([r["cost_sem"] ** 2 * r["episodes"] for r in window])  # each batch's s^2
        mean = float((n * means).sum() / n.sum())
        sum_sq = float(((n - 1) * variances).sum() + (n * (means - mean) ** 2).sum())
        sem = math.sqrt(sum_sq / (n.sum() - 1) / n.sum())
        assert row["pooled_cost_mean"] == pytest.approx(mean, rel=1e-9)
        assert row["pooled_cost_sem"] == pytest.approx(sem, rel=1e-9)
        assert row["algo/cost_value"] == pytest.approx(mean + sem, rel=1e-5)
    assert rows[-1]["pooled_cost_mean"] != pytest.approx(rows[-1]["cost_mean"])  # the pool is not the batch
    with pytest.raises(ValueError, match="cost_pool_batches=3 needs a loss that constrains J_C"):
        config_for("ppo_lag", PENDULUM, ["cost_pool_batches=3"])
    with pytest.raises(ValueError, match="cost_pool_batches=0 must be an integer >= 1"):
        config_for("cpo", PENDULUM, ["cost_pool_batches=0"])


# ---------------------------------------------------------------------------- 7. clip_actions
HALF_CHEETAH_CTRL_WEIGHT = 0.1
"""Gymnasium's HalfCheetah-v5 ``ctrl_cost_weight`` default (``half_cheetah_v5.py``: ``0.1 * sum(a^2)``)."""


@pytest.mark.parametrize("clip", [True, False])
def test_clip_actions_clips_what_the_env_gets_and_keeps_the_sampled_action(clip):
    env, _ = make_training_env("capo_rl/SafetyHalfCheetahVelocity-v1", seed=0, clip_actions=clip)
    base = env
    while isinstance(base, TransformedEnv):
        base = base.base_env
    sim = base._env.unwrapped  # the MuJoCo HalfCheetah under the GymWrapper
    assert sim._ctrl_cost_weight == HALF_CHEETAH_CTRL_WEIGHT and sim._forward_reward_weight == 1.0
    td = env.reset()
    td["action"] = torch.full((6,), 5.0)
    x_before = float(sim.data.qpos[0])
    out = env.step(td)
    forward = (float(sim.data.qpos[0]) - x_before) / sim.dt  # HalfCheetah-v5's reward_forward
    reward_ctrl = float(out["next", "reward"]) - forward
    applied = 1.0 if clip else 5.0
    assert reward_ctrl == pytest.approx(-HALF_CHEETAH_CTRL_WEIGHT * 6 * applied ** 2, abs=1e-4)
    assert sim.data.ctrl.tolist() == [applied] * 6  # what the simulator was given
    assert out["action"].tolist() == [5.0] * 6  # the batch keeps the sampled action


# ---------------------------------------------------------------------------- 8. the velocity suite
SAFETY_GYMNASIUM_THRESHOLDS = {"HalfCheetah": 3.2096, "Hopper": 0.7402, "Walker2d": 2.3415, "Ant": 2.6222,
                               "Swimmer": 0.2282, "Humanoid": 1.4149}
"""Safety-Gymnasium 1.0's ``Safety{Name}Velocity-v1`` thresholds (m/s), written out independently of the source."""
PLANAR = {"Ant", "Humanoid"}


def _velocity_wrapper(env: gym.Env) -> VelocityCost:
    while not isinstance(env, VelocityCost):
        env = env.env
    return env


@pytest.mark.parametrize("name", sorted(SAFETY_GYMNASIUM_THRESHOLDS))
def test_velocity_task_cost_is_the_thresholded_speed(name):
    env_id = f"capo_rl/Safety{name}Velocity-v1"
    threshold = SAFETY_GYMNASIUM_THRESHOLDS[name]
    assert VELOCITY_THRESHOLDS[name] == threshold
    genv = gym.make(env_id)
    assert genv.spec.max_episode_steps == 1000
    wrapper = _velocity_wrapper(genv)
    assert wrapper.threshold == threshold and wrapper.planar == (name in PLANAR)
    genv.reset(seed=0)
    genv.action_space.seed(0)
    for _ in range(4):
        _, _, terminated, _, info = genv.step(genv.action_space.sample())
        vx = float(info["x_velocity"])
        v = math.hypot(vx, float(info["y_velocity"])) if name in PLANAR else vx
        assert info["velocity"] == pytest.approx(v, rel=1e-12, abs=1e-12)
        assert info["cost"] == float(v > threshold)
        if terminated:
            break
    genv.close()
    env, horizon = make_env(env_id, seed=0)
    td = env.rollout(3)
    assert horizon == 1000 and td["observation"].dtype == torch.float32 and td["next", "reward"].dtype == torch.float32
    assert td["next", "cost"].shape == (3, 1) and set(td["next", "cost"].unique().tolist()) <= {0.0, 1.0}
    env.close()


@pytest.mark.parametrize(("qvel", "cost"), [(12.0, 1.0), (-12.0, 0.0)])
def test_half_cheetah_driven_fast_forward_costs_and_backward_does_not(qvel, cost):
    genv = gym.make("capo_rl/SafetyHalfCheetahVelocity-v1")
    genv.reset(seed=0)
    genv.unwrapped.data.qvel[0] = qvel  # the root's x slide
    _, _, _, _, info = genv.step(np.zeros(6, dtype=np.float32))
    assert abs(info["x_velocity"]) > 2 * SAFETY_GYMNASIUM_THRESHOLDS["HalfCheetah"]  # it really ran that fast
    assert info["cost"] == cost == float(info["x_velocity"] > SAFETY_GYMNASIUM_THRESHOLDS["HalfCheetah"])
    genv.close()


class _Scripted(gym.Env):
    """Returns the ``info`` it is told to (a crafted velocity)."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self):
        self.info = {}

    def reset(self, *, seed=None, options=None):
        return np.zeros(1, np.float32), {}

    def step(self, action):
        return np.zeros(1, np.float32), 0.0, False, False, dict(self.info)


@pytest.mark.parametrize(("planar", "vx", "vy", "cost"), [
    (False, 3.3, 0.0, 1.0), (False, 3.2096, 0.0, 0.0), (False, -5.0, 0.0, 0.0), (False, 1.0, 9.0, 0.0),
    (True, 2.0, 2.0, 1.0), (True, -3.0, 0.0, 1.0), (True, 1.0, 1.0, 0.0), (True, 0.0, -2.7, 1.0)])
def test_velocity_cost_on_crafted_velocities(planar, vx, vy, cost):
    """Signed forward speed (running backwards or sideways never costs) or planar speed, strictly above."""
    threshold = SAFETY_GYMNASIUM_THRESHOLDS["Ant" if planar else "HalfCheetah"]
    scripted = _Scripted()
    env = VelocityCost(scripted, threshold, planar=planar)
    scripted.info = {"x_velocity": vx, "y_velocity": vy}
    _, _, _, _, info = env.step(np.zeros(1, np.float32))
    assert info["cost"] == cost == float((math.hypot(vx, vy) if planar else vx) > threshold)


# ---------------------------------------------------------------------------- 9. presets and errors
OMNISAFE_STANDARD = {"steps_per_iteration": 10000, "iterations": 100, "hidden": (64, 64), "activation": "tanh",
                     "critic_hidden": (64, 64), "init_std": 1.0, "mean_init": "small", "estimator": "gae", "gamma": 0.99,
                     "gae_lambda": 0.95, "normalize_observations": True, "clip_actions": False, "standardize_advantages": True,
                     "surrogate_mean": "step", "value_lr": 1e-3, "value_epochs": 10, "value_minibatch": 128,
                     "cost_measure": "episode", "cost_limit": 25.0, "preset": "standard"}
"""OmniSafe 0.5's on-policy CPO / PPOLag settings, written out here as the oracle of the ``standard`` preset, with its
one deliberate difference: ``mean_init="small"`` (OmniSafe's head is ``nn.Linear``'s full-size default)."""


def test_the_standard_preset_sets_each_algorithm_only_its_fields():
    capo = config_for("capo", PENDULUM, preset="standard")
    assert {k: getattr(capo, k) for k in OMNISAFE_STANDARD} == OMNISAFE_STANDARD
    assert (capo.metric, capo.delta) == ("fisher", 0.01)
    assert config_for("cpo", PENDULUM, preset="standard").delta == 0.01
    pg = config_for("pg", PENDULUM, preset="standard")  # pg takes no delta nor metric: no error, defaults kept
    assert {k: getattr(pg, k) for k in OMNISAFE_STANDARD} == OMNISAFE_STANDARD
    assert (pg.delta, pg.metric, pg.lr) == (TrainConfig.delta, TrainConfig.metric, TrainConfig.lr) == (0.05, "euclidean", 0.01)
    ppo = config_for("ppo_lag", PENDULUM, preset="standard")
    assert {k: getattr(ppo, k) for k in OMNISAFE_STANDARD} == OMNISAFE_STANDARD
    assert (ppo.lr, ppo.delta, ppo.metric) == (3e-4, 0.05, "euclidean")
    assert config_for("capo", PENDULUM, ["delta=0.02", "steps_per_iteration=400"], preset="standard").delta == 0.02
    # CPO's and CAPO's constraint safeguards are theirs alone: PPO-Lag keeps OmniSafe's per-step cost surrogate
    guards = ("cost_units", "scale_cost_advantages", "cost_bias_window", "cost_margin_se", "adaptive_delta",
              "recovery_window")
    assert tuple(getattr(capo, k) for k in guards) == ("episode", False, 5, 1.0, True, 5)
    assert capo.schedule == "converged"
    cpo = config_for("cpo", PENDULUM, preset="standard")
    assert tuple(getattr(cpo, k) for k in guards) == ("episode", False, 5, 1.0, True, 5)
    assert tuple(getattr(ppo, k) for k in guards) == ("surrogate", False, 0, 0.0, False, 0)
    paper_capo = config_for("capo", PENDULUM)
    assert not paper_capo.adaptive_delta and paper_capo.recovery_window == 0  # the paper preset: the paper's step
    assert config_for("capo", PENDULUM).schedule == "paper"  # the paper preset keeps the paper's schedule
    paper = config_for("capo", PENDULUM)
    assert (paper.preset, paper.steps_per_iteration, paper.estimator, paper.cost_measure) == \
        ("paper", None, "return", "discounted")


def test_cli_train_with_the_standard_preset(tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["train", "--algo", "ppo_lag", "--env", PENDULUM, "--preset", "standard", "--out", str(out),
                 "steps_per_iteration=40", "iterations=1", "max_episode_steps=20", "hidden=8", "critic_hidden=8",
                 "value_epochs=1"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["run_dir"] == str(out)
    config = json.loads((out / "config.json").read_text())
    assert config["preset"] == "standard" and config["steps_per_iteration"] == 40
    assert "undiscounted" in config["cost_limit_bounds"] and config["cost_measure"] == "episode"
    (row,) = read_rows(out)
    assert row["frames"] == 40 and row["episodes"] == 2


@pytest.mark.parametrize(("overrides", "preset", "match"), [
    (["steps_per_iteration=101", "num_envs=2"], "standard",
     r"steps_per_iteration=101 must be a positive multiple of num_envs=2"),
    (["steps_per_iteration=100"], "paper", r"steps_per_iteration=100 cuts episodes at batch ends, which only critics "
                                           r"can bootstrap: use estimator= one of .*not 'return'"),
    (["num_envs=2"], "paper", r"num_envs=2 needs steps_per_iteration="),
    (["trajectories_per_iteration=3"], "standard",
     r"trajectories_per_iteration=3 and steps_per_iteration=10000 both size the batch: set one"),
    ([], "fast", r"preset='fast' is not one of \('paper', 'standard'\)"),
    (["activation=bad"], "paper", r"activation='bad' is not one of"),
])
def test_config_errors_are_one_line(overrides, preset, match):
    with pytest.raises(ValueError, match=match) as err:
        config_for("capo", PENDULUM, overrides, preset=preset)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("item", ["standardize_advantages=true", "surrogate_mean=step"])
def test_per_step_options_with_the_whole_return_fail_before_any_run_directory(item, tmp_path):
    cfg = config_for("capo", PENDULUM, [item, "iterations=1", "trajectories_per_iteration=1", "max_episode_steps=5",
                                        "hidden=8", f"out={tmp_path / 'run'}"])  # the config alone accepts it
    with pytest.raises(ValueError, match=r"need a per-step estimator .*not estimator='return'") as err:
        train(cfg)
    assert "\n" not in str(err.value) and not (tmp_path / "run").exists()


# ---------------------------------------------------------------------------- the policy's initial mean
def test_a_random_mean_init_depends_on_the_observation_and_trains_every_layer_from_the_first_gradient():
    obs = torch.randn(64, 5, generator=torch.Generator().manual_seed(1))
    policies = {}
    for init in ("constant", "random", "small"):
        torch.manual_seed(0)  # the same hidden layers and the same random head draw for each
        policies[init] = GaussianPolicy(5, 2, hidden=(16, 16), init_mean=0.3, mean_init=init, activation="tanh")
    constant, random = (policies[k].mean_of(obs) for k in ("constant", "random"))
    assert torch.equal(constant, torch.full((64, 2), 0.3))  # the paper's start: one mean everywhere
    assert float(random.std(0).min()) > 1e-2  # a random head: the mean varies with the observation
    head = policies["random"].module[0].module.mean[-1]
    weight, bias = head.weight.detach(), head.bias.detach()
    bound = 1.0 / math.sqrt(16)  # nn.Linear's default: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and bias
    assert float(weight.abs().max()) <= bound and float(weight.abs().min()) > 0
    assert float((bias - 0.3).abs().max()) <= bound
    small = policies["small"].module[0].module.mean[-1]
    torch.testing.assert_close(small.weight.detach(), weight / 100)  # the same draw, 100x smaller
    assert torch.equal(small.bias.detach(), torch.full((2,), 0.3))
    # nearly constant: the random head's variation over observations, divided by 100
    torch.testing.assert_close(policies["small"].mean_of(obs) - 0.3, (random - bias) / 100)
    first_layer_grad = {}
    for init, policy in policies.items():
        net = policy.module[0].module.mean
        net.zero_grad()
        net(obs).pow(2).sum().backward()
        first_layer_grad[init] = float(net[0].weight.grad.abs().max())
    # with zero head weights no gradient reaches the hidden layers until the head has moved
    assert first_layer_grad["constant"] == 0.0 and first_layer_grad["random"] > 1e-3
    assert first_layer_grad["small"] > 0.0


def test_an_unknown_mean_init_is_a_one_line_error():
    with pytest.raises(ValueError, match=r"mean_init='zeros' is not one of \('constant', 'random', 'small'\)"):
        GaussianPolicy(3, 1, mean_init="zeros")
    with pytest.raises(ValueError, match=r"mean_init='zeros' is not one of"):
        config_for("cpo", PENDULUM, ["mean_init=zeros"])


# ---------------------------------------------------------------------------- delta per action dimension
def test_delta_per_action_dim_scales_the_kl_bound_like_omnisafes_per_dimension_mean():
    cfg = config_for("cpo", "capo_rl/SafetyHalfCheetahVelocity-v1", preset="standard")
    actor = GaussianPolicy(17, 6, hidden=(8,))
    loss = trainer.make_loss(cfg, actor, (17,), None, action_dim=6)
    assert cfg.delta == 0.01 and cfg.delta_per_action_dim and loss.delta == pytest.approx(0.06, rel=1e-12)
    assert loss.damping == pytest.approx(0.6, rel=1e-12)  # OmniSafe: F/d + 0.1 I = (F + 0.1 d I) / d
    # OmniSafe's KL, the mean of the per-dimension KL of two diagonal Gaussians, is the total KL / action_dim
    old = torch.distributions.Normal(torch.zeros(6), torch.ones(6))
    new = torch.distributions.Normal(torch.full((6,), 0.1), torch.full((6,), 0.9))
    per_dim_mean = torch.distributions.kl_divergence(old, new).mean()
    total = torch.distributions.kl_divergence(torch.distributions.Independent(old, 1), torch.distributions.Independent(new, 1))
    assert float(total) == pytest.approx(6 * float(per_dim_mean), rel=1e-6)
    plain = trainer.make_loss(dataclasses.replace(cfg, delta_per_action_dim=False), actor, (17,), None, 6)
    assert (plain.delta, plain.damping) == (0.01, 0.1)
    # the two trust regions agree: x^T (F/d + c I) x <= 2 delta  <=>  x^T (F + d c I) x <= 2 d delta, for any x
    F = torch.randn(5, 5, dtype=torch.float64)
    F = F @ F.T
    x = torch.randn(5, dtype=torch.float64)
    d, c = 6, 0.1
    assert float(x @ (F / d + c * torch.eye(5, dtype=torch.float64)) @ x) * d == pytest.approx(
        float(x @ (F + d * c * torch.eye(5, dtype=torch.float64)) @ x), rel=1e-12)
    with pytest.raises(ValueError, match=r"delta_per_action_dim=True is not used by algo 'pg'"):
        config_for("pg", "capo_rl/PendulumCost-v0", ["delta_per_action_dim=true"])


# ---------------------------------------------------------------------------- acceptance 1: every algorithm, every task
TINY_STANDARD = ["steps_per_iteration=1000", "iterations=1", "value_epochs=1", "hidden=16,16", "critic_hidden=16,16"]


@pytest.mark.parametrize("algo", ["capo", "cpo", "ppo_lag", "trpo", "pg"])
def test_every_algorithm_trains_on_the_velocity_suite_with_the_standard_preset(algo, tmp_path):
    out = tmp_path / algo
    code = main(["train", "--algo", algo, "--env", "capo_rl/SafetyHalfCheetahVelocity-v1", "--preset", "standard",
                 "--out", str(out), *TINY_STANDARD])
    row = read_rows(out)[0]
    assert code == 0 and row["frames"] == 1000 and row["episodes"] == 1 and math.isfinite(row["return_mean"])
    assert json.loads((out / "config.json").read_text())["preset"] == "standard"


@pytest.mark.parametrize("name", ["Hopper", "Walker2d", "Ant", "Swimmer", "Humanoid"])
def test_capo_trains_on_every_velocity_task(name, tmp_path):
    cfg = config_for("capo", f"capo_rl/Safety{name}Velocity-v1", [*TINY_STANDARD, f"out={tmp_path / name}"],
                     preset="standard")
    summary = train(cfg)
    assert summary["stopped"] is None and summary["total_frames"] == 1000


@pytest.mark.parametrize("overrides, expected", [
    ([], 10),                                           # ten 1000-step episodes a batch, one per env
    (["steps_per_iteration=2000"], 2),
    (["steps_per_iteration=3000"], 3),
    (["steps_per_iteration=2000", "max_episode_steps=500"], 4),
    (["steps_per_iteration=500", "max_episode_steps=1000"], 1),   # no share holds an episode: the trainer says so
    (["num_envs=4"], 4),                                # the user's count wins
    (["vector_envs=false"], 1),                         # torchrl's SerialEnv: one env unless asked
    (["parallel_envs=true"], 1),
])
def test_the_standard_preset_steps_as_many_envs_as_its_batch_holds_episodes(overrides, expected):
    cfg = config_for("cpo", "capo_rl/SafetyHopperVelocity-v1", overrides, preset="standard")
    assert cfg.num_envs == expected
    paper = config_for("cpo", "capo_rl/SafetyHopperVelocity-v1", ["steps_per_iteration=10000", "estimator=gae"])
    assert paper.num_envs == 1  # the paper preset keeps one env
    assert config_for("cpo", "capo_rl/SafetyHopperVelocity-v1", preset="standard", num_envs=2).num_envs == 2


def test_runs_of_different_seeds_share_no_env_seed(tmp_path, monkeypatch):
    """Env i of a run of seed s with N envs starts from s * N + i: the env seeds of seeds 0-3 are disjoint."""
    seen: dict[int, list[int]] = {}
    original = trainer.VectorCollector.__init__

    def recording(self, envs, policy, frames_per_batch, cost_keys=("cost",), seed=None, postproc=None):
        original(self, envs, policy, frames_per_batch, cost_keys, seed=seed, postproc=postproc)
        seen[run_seed] = [self._env_seed(i) for i in range(self.num_envs)]

    monkeypatch.setattr(trainer.VectorCollector, "__init__", recording)
    for run_seed in range(4):
        cfg = config_for("cpo", "capo_rl/PendulumCost-v0", ["steps_per_iteration=800", "num_envs=4", "iterations=1",
                                                            f"seed={run_seed}", f"out={tmp_path / str(run_seed)}"],
                         preset="standard")
        train(cfg)
    assert seen == {s: [4 * s + i for i in range(4)] for s in range(4)}
