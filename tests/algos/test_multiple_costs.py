"""Several constraints end to end: ``cost_keys=a,b cost_limit=2,3`` from the command line to the loss and the metrics."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from capo_rl.algos.cli import main
from capo_rl.algos.config import config_for
from capo_rl.algos.env_factory import PendulumCostEnv, make_env

TWO_COST_ID = "TwoCostPendulum-v0"
TORQUE_LIMIT = 1.0
"""N m: the second cost counts steps with |torque| above this (Pendulum's cap is 2)."""
RUN = ["iterations=2", "trajectories_per_iteration=2", "max_episode_steps=10", "hidden=8"]


class TwoCostPendulum(PendulumCostEnv):
    """PendulumCost with a second per-step cost, ``info["cost_torque"]``, and the speed cost as ``info["cost_speed"]``."""

    def step(self, u):
        obs, reward, terminated, truncated, info = super().step(u)
        info = {**info, "cost_speed": info["cost"], "cost_torque": float(abs(float(np.asarray(u).reshape(-1)[0])) > TORQUE_LIMIT)}
        return obs, reward, terminated, truncated, info


if TWO_COST_ID not in gym.registry:
    gym.register(TWO_COST_ID, entry_point=f"{__name__}:TwoCostPendulum", max_episode_steps=200)
ENV = f"{__name__}:{TWO_COST_ID}"
KEYS = ["cost_keys=cost_speed,cost_torque", "cost_limit=2,3"]


def test_a_gymnasium_env_writes_every_cost_key():
    env, _ = make_env(ENV, max_episode_steps=5, seed=0, cost_keys=("cost_speed", "cost_torque"))
    td = env.rollout(5)
    torque = np.abs(td["action"].numpy().reshape(-1))
    np.testing.assert_array_equal(td["next", "cost_torque"].numpy().reshape(-1), (torque > TORQUE_LIMIT).astype(np.float32))


def test_capo_trains_on_two_costs_and_reports_each(tmp_path, capsys):
    out = tmp_path / "capo"
    assert main(["train", "--algo", "capo", "--env", ENV, "--out", str(out), *RUN, *KEYS]) == 0
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 2
    for row in rows:
        for i, (key, limit) in enumerate((("cost_speed", 2.0), ("cost_torque", 3.0))):
            assert row[f"cost_mean/{key}"] >= row[f"cost_discounted_mean/{key}"] >= 0.0
            # the loss's J_C of constraint i is the batch's discounted episode cost of key i; phi_i = J_C - d_i
            assert row[f"algo/cost_value_{i}"] == pytest.approx(row[f"cost_discounted_mean/{key}"], rel=1e-5, abs=1e-6)
            assert row[f"algo/phi_{i}"] == pytest.approx(row[f"algo/cost_value_{i}"] - limit, rel=1e-5, abs=1e-6)
            assert f"algo/lambda_{i}" in row  # two constraint rows in eq. 20
        assert row["feasible"] == (row["cost_discounted_mean/cost_speed"] <= 2.0
                                   and row["cost_discounted_mean/cost_torque"] <= 3.0)
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["final_cost"]) == {"cost_speed", "cost_torque"}


def test_cpo_refuses_two_costs_in_one_line(tmp_path, capsys):
    out = tmp_path / "cpo"
    assert main(["train", "--algo", "cpo", "--env", ENV, "--out", str(out), *RUN, *KEYS]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "CPOLoss handles exactly one constraint" in err and not out.exists()


@pytest.mark.parametrize("items, match", [
    (["cost_keys=a,b", "cost_limit=2"], r"cost_limit=2.0 gives 1 limit\(s\) for 2 cost key\(s\)"),
    (["cost_keys=a,a", "cost_limit=1,2"], "must be one or more distinct"),
    (["cost_keys=a,b", "cost_limit=1,nan"], "must be finite"),
])
def test_bad_cost_settings_are_one_line_errors(items, match):
    with pytest.raises(ValueError, match=match) as err:
        config_for("capo", ENV, items)
    assert "\n" not in str(err.value)


def test_a_missing_cost_key_names_it_before_any_run():
    with pytest.raises(ValueError, match="returned no info\\['cost_heat'\\]"):
        make_env(ENV, max_episode_steps=3, cost_keys=("cost_speed", "cost_heat"))


CLOCKS = ("wall_time_s", "collect_time_s", "update_time_s")


@pytest.mark.parametrize("batching", [["trajectories_per_iteration=3"],
                                      ["steps_per_iteration=24", "num_envs=2", "estimator=gae"]])
def test_a_reported_cost_is_measured_like_a_constraint_and_leaves_training_unchanged(batching, tmp_path):
    """``report_cost_keys=cost_speed,cost_torque`` beside CPO's one constraint ``cost``: ``cost_speed`` is the same
    per-step cost as ``cost``, so its reported columns (the reported path) must equal the constraint's (the
    constrained path) exactly; every column of the plain run is unchanged (the loss sees one constraint); the
    torque cost counts steps, at most the episode length each. Whole-episode and fixed-size batches."""
    common = ["iterations=3", "max_episode_steps=8", "hidden=8", "cost_limit=2", *batching]
    plain, reported = tmp_path / "plain", tmp_path / "reported"
    assert main(["train", "--algo", "cpo", "--env", ENV, "--out", str(plain), *common]) == 0
    assert main(["train", "--algo", "cpo", "--env", ENV, "--out", str(reported), *common,
                 "report_cost_keys=cost_speed,cost_torque"]) == 0
    rows = [[{k: v for k, v in json.loads(line).items() if k not in CLOCKS}
             for line in (d / "metrics.jsonl").read_text().splitlines()] for d in (plain, reported)]
    assert len(rows[0]) == len(rows[1]) == 3
    for base, row in zip(*rows, strict=True):
        assert {k: row[k] for k in base} == base
        for name in ("cost_mean", "cost_sem", "cost_discounted_mean", "cost_discounted_sem"):
            assert row[f"{name}/cost_speed"] == base[name]
        assert 0.0 <= row["cost_mean/cost_torque"] <= 8.0 and row["cost_discounted_mean/cost_torque"] <= row[
            "cost_mean/cost_torque"]
    assert any(row["cost_mean/cost_torque"] > 0 for row in rows[1])  # the torque cost is exercised


def test_report_cost_keys_refuses_a_constrained_key():
    with pytest.raises(ValueError, match=r"report_cost_keys=\('cost_speed',\) must be distinct, non-empty names that "
                                         r"are not also cost_keys \['cost_speed'\]"):
        config_for("cpo", ENV, ["cost_keys=cost_speed", "report_cost_keys=cost_speed"])
