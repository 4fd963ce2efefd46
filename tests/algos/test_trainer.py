"""The trainer, its config, env construction and the ``capo-rl`` CLI, on tiny runs."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import random

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs import EnvBase

from capo_rl.algos import trainer
from capo_rl.algos.cli import main
from capo_rl.algos.config import TrainConfig, apply_overrides, config_for
from capo_rl.algos.env_factory import CostInfoWrapper, make_env
from capo_rl.algos.trainer import take_episodes, train

TINY_ID = "TinyCost-v0"
"""A 1-D task registered by this module, made as ``tests.algos.test_trainer:TinyCost-v0``."""
TINY_HORIZON = 6
TINY_TERMINATE_AT = 1.5
"""TinyCost terminates (a real termination, not a time limit) once ``|x|`` exceeds this."""
TINY = ["iterations=3", "trajectories_per_iteration=2", "max_episode_steps=20", "hidden=16"]
REQUIRED = {"iteration", "frames", "return_mean", "cost_mean", "cost_limit", "wall_time_s", "update_time_s"}


class TinyCostEnv(gym.Env):
    """``x <- x + a``; reward ``-x^2``, cost ``|a|`` in ``info``; terminates when ``|x| > 1.5``."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-0.5, 0.5))
        return np.array([self.x], np.float32), {}

    def step(self, action):
        a = float(np.clip(action, -1.0, 1.0)[0])
        self.x += a
        obs = np.array([self.x], np.float32)
        return obs, -self.x ** 2, abs(self.x) > TINY_TERMINATE_AT, False, {"cost": abs(a)}


if TINY_ID not in gym.registry:
    gym.register(TINY_ID, entry_point=TinyCostEnv, max_episode_steps=TINY_HORIZON)


def _cfg(algo: str, tmp_path, *extra: str) -> TrainConfig:
    return config_for(algo, "capo_rl/PendulumCost-v0", [*TINY, f"out={tmp_path / algo}", *extra])


# ---------------------------------------------------------------------------- config
def test_overrides_parse_with_field_types():
    cfg = apply_overrides(TrainConfig(algo="capo", env="x"),
                          ["seed=3", "gamma=0.9", "baseline=true", "hidden=32,32", "max_episode_steps=none",
                           "loggers=csv,wandb", "hidden=8", "out=runs/a"])
    assert (cfg.seed, cfg.gamma, cfg.baseline, cfg.hidden, cfg.max_episode_steps, cfg.loggers, cfg.out) == \
        (3, 0.9, True, (8,), None, ("csv", "wandb"), "runs/a")
    assert apply_overrides(cfg, ["hidden="]).hidden == ()  # a linear policy


def test_algo_overrides_sit_under_user_overrides():
    assert config_for("ppo_lag", "x").lr != TrainConfig(algo="ppo_lag", env="x").lr
    assert config_for("ppo_lag", "x", ["lr=0.5"]).lr == 0.5


@pytest.mark.parametrize(("item", "match"), [
    ("nope=1", r"unknown config key 'nope'; allowed keys: algo, env, seed"),
    ("seed=1.5", "bad value for seed"),
    ("baseline=maybe", "bad value for baseline"),
    ("schedule=fast", "schedule='fast' is not one of"),
    ("seed", "is not key=value"),
])
def test_bad_overrides_raise_one_line(item, match):
    with pytest.raises(ValueError, match=match) as err:
        apply_overrides(TrainConfig(algo="capo", env="x"), [item])
    assert "\n" not in str(err.value)


# ---------------------------------------------------------------------------- envs
def test_pendulum_cost_env_writes_next_cost():
    env, horizon = make_env("capo_rl/PendulumCost-v0", max_episode_steps=5, seed=0)
    td = env.rollout(5)
    assert horizon == 5 and td["next", "cost"].shape == (5, 1)
    assert set(td["next", "cost"].unique().tolist()) <= {0.0, 1.0}


def tiny_torchrl_env() -> EnvBase:
    """A TorchRL env factory (``module:function``) for :func:`make_env`."""
    return make_env(f"{__name__}:{TINY_ID}")[0]


def test_module_env_id_keeps_early_terminated_episodes_whole():
    env, horizon = make_env(f"{__name__}:{TINY_ID}", seed=0)
    assert horizon == TINY_HORIZON
    push = TensorDictModule(torch.ones_like, in_keys=["observation"], out_keys=["action"])  # a = 1: |x| > 1.5 soon
    collector = Collector(env, push, frames_per_batch=2 * horizon, total_frames=2 * horizon, reset_at_each_iter=True,
                          max_frames_per_traj=horizon, auto_register_policy_transforms=False)
    batch = take_episodes(next(iter(collector)), 2)
    collector.shutdown()
    lengths = batch["collector", "mask"].sum(1)
    assert batch.shape[0] == 2 and bool((lengths < horizon).all())
    last = batch["next", "terminated"].squeeze(-1)[torch.arange(2), lengths - 1]
    assert bool(last.all()) and not bool(batch["next", "truncated"].any())


def test_torchrl_factory_env_needs_a_horizon():
    with pytest.raises(ValueError, match="pass max_episode_steps"):
        make_env(f"{__name__}:tiny_torchrl_env")
    torch.manual_seed(0)  # env.rollout draws random actions from torch's generator
    env, horizon = make_env(f"{__name__}:tiny_torchrl_env", max_episode_steps=3, seed=0)
    td = env.rollout(10, break_when_any_done=False)
    assert horizon == 3 and td["next", "cost"].shape == (10, 1)
    # the horizon is enforced: no episode runs longer than 3 steps (it may terminate earlier)
    ends = torch.nonzero(td["next", "done"].reshape(-1)).reshape(-1).tolist()
    lengths = np.diff([-1, *ends])
    assert ends and lengths.max() <= 3 and 10 - 1 - ends[-1] < 3


def test_missing_cost_in_info_is_a_clear_error_before_any_step():
    with pytest.raises(ValueError, match=r"env 'Pendulum-v1' returned no info\['cost'\]") as err:
        make_env("Pendulum-v1", max_episode_steps=3)
    assert "\n" not in str(err.value)


def test_an_env_that_stops_reporting_its_cost_fails_naming_the_key():
    env = CostInfoWrapper(gym.make("Pendulum-v1"))  # the per-step check behind make_env's first-step probe
    env.reset(seed=0)
    with pytest.raises(KeyError, match=r"returned no info\['cost'\]"):
        env.step(np.zeros(1, dtype=np.float32))


# ---------------------------------------------------------------------------- runs
@pytest.mark.parametrize("algo", ["capo", "pg"])
def test_tiny_run_writes_the_run_directory(algo, tmp_path):
    summary = train(_cfg(algo, tmp_path))
    run = tmp_path / algo
    assert {p.name for p in run.iterdir()} >= {"config.json", "metrics.jsonl", "metrics.csv", "summary.json"}
    config = json.loads((run / "config.json").read_text())
    assert config["algo"] == algo and config["hidden"] == [16] and config["out"] == str(run)
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [0, 1, 2] and [r["frames"] for r in rows] == [40, 80, 120]
    for r in rows:
        assert r.keys() >= REQUIRED and r["algo/solver_status"] and any(k.startswith("algo/") for k in r)
        assert r["episode_length_mean"] == 20 and r["terminated_frac"] == 0.0  # time limit is truncation
    with (run / "metrics.csv").open() as f:
        assert [int(r["iteration"]) for r in csv.DictReader(f)] == [0, 1, 2]
    assert json.loads((run / "summary.json").read_text()) == summary
    assert summary["total_frames"] == 120 and summary["final_return"] == rows[-1]["return_mean"]


@pytest.mark.parametrize("learn_std", [True, False])
def test_learn_std_decides_whether_the_exploration_noise_moves(learn_std, tmp_path):
    train(_cfg("capo", tmp_path, "init_std=0.7", f"learn_std={str(learn_std).lower()}", "resume=true"))
    state = torch.load(tmp_path / "capo" / "checkpoint.pt", weights_only=True)["loss"]  # tensors and lists only
    (log_std,) = [v for k, v in state.items() if k.endswith("log_std")]
    assert (float(log_std) != pytest.approx(math.log(0.7), abs=1e-6)) is learn_std


def test_refuses_to_overwrite_a_non_empty_run_dir(tmp_path):
    (tmp_path / "pg").mkdir()
    (tmp_path / "pg" / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError, match="exists and is not empty") as err:
        train(_cfg("pg", tmp_path))
    assert "\n" not in str(err.value)
    train(_cfg("pg", tmp_path, "iterations=1", "overwrite=true"))
    assert len((tmp_path / "pg" / "metrics.jsonl").read_text().splitlines()) == 1


def test_module_env_id_trains(tmp_path):
    cfg = config_for("capo", f"{__name__}:{TINY_ID}", ["iterations=2", "trajectories_per_iteration=3", "hidden=",
                                                        f"out={tmp_path / 'tiny'}", "cost_limit=2"])
    summary = train(cfg)
    rows = [json.loads(line) for line in (tmp_path / "tiny" / "metrics.jsonl").read_text().splitlines()]
    assert summary["iterations"] == 2 and all(r["episode_length_mean"] <= TINY_HORIZON for r in rows)


# ---------------------------------------------------------------------------- CLI
def test_cli_train(tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["train", "--algo", "pg", "--env", "capo_rl/PendulumCost-v0", "--out", str(out), *TINY]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["run_dir"] == str(out)
    assert main(["train", "--algo", "pg", "--env", "capo_rl/PendulumCost-v0", "--out", str(out), *TINY]) == 2
    assert "exists and is not empty" in capsys.readouterr().err
    assert main(["train", "--algo", "pg", "--env", "x", "bogus=1"]) == 2
    assert "unknown config key 'bogus'" in capsys.readouterr().err


def test_cli_help(capsys):
    assert main(["train", "--help"]) == 0  # argparse's exit is turned into main's status
    assert "key=value" in capsys.readouterr().out


def test_missing_logger_package_fails_before_any_work(tmp_path, monkeypatch):
    monkeypatch.setitem(trainer.OPTIONAL_LOGGER_PACKAGES, "tensorboard", "no_such_tensorboard_package")
    with pytest.raises(ValueError, match="logger 'tensorboard' needs"):
        train(_cfg("pg", tmp_path, "loggers=csv,tensorboard"))
    assert not (tmp_path / "pg").exists()


def test_a_diverging_policy_stops_training_with_a_reason(tmp_path):
    """Vanilla PG at a huge constant rate overflows the policy: the run stops, it does not log NaN on."""
    summary = train(_cfg("pg", tmp_path, "iterations=8", "lr=1e36"))
    assert summary["stopped"] is not None and "non-finite" in summary["stopped"]
    rows = [json.loads(line) for line in (tmp_path / "pg" / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) < 8 and all(math.isfinite(r["return_mean"]) for r in rows)


def test_trains_capo_on_the_ultrasound_key_location_env_from_images(tmp_path):
    """The paper's state is the ultrasound image: ``observation_key=image`` feeds it to the policy."""
    cfg = config_for("capo", "capo_rl.envs.torchrl_env:make_key_location_env",
                     ["iterations=2", "trajectories_per_iteration=2", "max_episode_steps=3", "hidden=8",
                      "observation_key=image", "init_mean=2.0", "cost_limit=0.5", f"out={tmp_path / 'us'}"])
    summary = train(cfg)
    rows = [json.loads(line) for line in (tmp_path / "us" / "metrics.jsonl").read_text().splitlines()]
    assert summary["iterations"] == 2 and all(r["episode_length_mean"] == 3 for r in rows)
    assert all(0.0 <= r["return_mean"] <= 3.0 for r in rows)  # P_c in [0, 1] per step
    with pytest.raises(ValueError, match="observation_key='pixels'"):
        train(config_for("pg", "capo_rl.envs.torchrl_env:make_key_location_env",
                         ["max_episode_steps=3", "observation_key=pixels", f"out={tmp_path / 'bad'}"]))


# ---------------------------------------------------------------------------- resume
_CLOCKS = ("wall_time_s", "collect_time_s", "update_time_s")


def _rows(run_dir) -> list[dict]:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in _CLOCKS} for r in rows]


@pytest.mark.parametrize("algo", ["capo", "ppo_lag"])
def test_an_interrupted_run_resumes_to_the_rows_of_an_uninterrupted_one(algo, tmp_path, monkeypatch):
    """Killed after iteration 1 (a KeyboardInterrupt inside the loop), then resumed: the same rows, bit for bit.

    PPO-Lag covers the optimizer state and the multiplier buffer, CAPO the plain parameter step."""
    whole = train(_cfg(algo, tmp_path / "whole", "iterations=4"))
    real_save = trainer.save_checkpoint

    def save_then_die(run_dir, cfg, loss, iteration, *collection):
        real_save(run_dir, cfg, loss, iteration, *collection)
        if iteration == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(trainer, "save_checkpoint", save_then_die)
    cut = _cfg(algo, tmp_path / "cut", "iterations=4", "resume=true")
    with pytest.raises(KeyboardInterrupt):
        train(cut)
    assert len(_rows(tmp_path / "cut" / algo)) == 2 and not (tmp_path / "cut" / algo / "summary.json").exists()
    monkeypatch.setattr(trainer, "save_checkpoint", real_save)
    resumed = train(cut)
    assert _rows(tmp_path / "cut" / algo) == _rows(tmp_path / "whole" / algo)
    assert resumed["final_return"] == whole["final_return"] and resumed["iterations"] == 4
    # a finished run is returned as it is, without training; raising iterations trains it further
    assert train(cut)["final_return"] == whole["final_return"]
    longer = train(_cfg(algo, tmp_path / "cut", "iterations=5", "resume=true"))
    assert longer["iterations"] == 5 and len(_rows(tmp_path / "cut" / algo)) == 5


def test_resume_refuses_a_different_config(tmp_path):
    train(_cfg("capo", tmp_path, "iterations=1", "resume=true"))
    with pytest.raises(ValueError, match=r"config differs in \['delta'\]") as err:
        train(_cfg("capo", tmp_path, "iterations=2", "resume=true", "delta=0.1"))
    assert "\n" not in str(err.value)


def test_a_run_from_before_a_new_field_resumes_with_its_default(tmp_path):
    """A checkpoint whose config lacks a field added since (say ``metric``) holds that field's default."""
    train(_cfg("capo", tmp_path, "iterations=1", "resume=true"))
    path = tmp_path / "capo" / trainer.CHECKPOINT
    state = torch.load(path, weights_only=True)
    del state["config"]["metric"]  # as written before the field existed
    torch.save(state, path)
    train(_cfg("capo", tmp_path, "iterations=2", "resume=true"))
    assert len(trainer.read_rows(tmp_path / "capo")) == 2
    with pytest.raises(ValueError, match=r"config differs in \['metric'\]"):  # not the default: a real change
        train(_cfg("capo", tmp_path, "iterations=3", "resume=true", "metric=fisher"))


def test_checkpoints_load_without_running_code_and_old_ones_still_resume(tmp_path):
    """New checkpoints hold tensors, numbers and lists only; one written before (numpy's RNG tuple, Python's
    RNG tuple) loads under the numpy allowlist and resumes to the rows of an uninterrupted run."""
    whole = train(_cfg("capo", tmp_path / "whole", "iterations=2"))
    train(_cfg("capo", tmp_path, "iterations=1", "resume=true"))
    path = tmp_path / "capo" / trainer.CHECKPOINT
    state = torch.load(path, weights_only=True)  # raises if anything but tensors and plain data is inside
    trainer.set_rng_states(state["rng"])
    state["rng"] = {"torch": state["rng"]["torch"], "numpy": np.random.get_state(), "python": random.getstate()}
    torch.save(state, path)  # the format of checkpoints written before 2026-12-16
    with pytest.raises(Exception, match="Weights only load failed"):
        torch.load(path, weights_only=True)
    train(_cfg("capo", tmp_path, "iterations=2", "resume=true"))
    resumed = trainer.read_rows(tmp_path / "capo")
    assert [r["return_mean"] for r in resumed] == [r["return_mean"] for r in trainer.read_rows(tmp_path / "whole" / "capo")]
    assert whole["iterations"] == 2


def test_env_kwargs_and_stat_keys(tmp_path):
    """``env_kwargs`` reach the factory; ``stat_keys`` add per-step summaries; an unknown key or kwarg is one line."""
    cfg = config_for("pg", "capo_rl.envs.torchrl_env:make_key_location_env",
                     ["iterations=1", "trajectories_per_iteration=1", "max_episode_steps=3", "hidden=8",
                      "observation_key=image", "init_mean=4.0", "init_std=0.01", f"out={tmp_path / 'us'}",
                      'env_kwargs={"location": "thoracic_2", "scorer": "analytic"}', "stat_keys=force_magnitude"])
    train(cfg)
    (row,) = _rows(tmp_path / "us")
    assert json.loads((tmp_path / "us" / "config.json").read_text())["env_kwargs"]["location"] == "thoracic_2"
    assert 3.9 < row["policy_loc_mean"] < 4.1 and row["policy_loc_max"] >= row["policy_loc_mean"]
    assert 0.5 < row["force_magnitude_mean"] < 4.5 and row["force_magnitude_max"] <= 6.0
    assert math.isclose(row["force_magnitude_sum"], 3 * row["force_magnitude_mean"], rel_tol=1e-5)
    with pytest.raises(ValueError, match="stat_keys \\['pressure'\\]"):
        train(dataclasses.replace(cfg, stat_keys=("pressure",), out=str(tmp_path / "b1")))
    with pytest.raises(ValueError, match="not accepted by"):
        train(dataclasses.replace(cfg, env_kwargs={"colour": "red"}, out=str(tmp_path / "b2")))
    with pytest.raises(ValueError, match="is not a JSON object"):
        apply_overrides(cfg, ["env_kwargs=location"])
