"""The KL radius of CPO's and CAPO's feasible updates (``adaptive_delta``): the rule, and the trainer applying it.

The rule's oracle here is written from its statement (Nocedal & Wright's Algorithm 4.1 on the step length
``sqrt(delta)``, judged in standard errors of the measured change), not from the module: each row's scale and the
``delta`` the loss got are recomputed from the rows' own costs, predictions and standard errors.
"""

from __future__ import annotations

import json
import math

import pytest

from capo_rl.algos.config import config_for
from capo_rl.algos.trainer import read_rows, train
from capo_rl.algos.trust_radius import ConstraintTrustRadius
from capo_rl.benchmarks.trust_radius_replay import first_shrink, load_run
from capo_rl.benchmarks.trust_radius_replay import main as replay_main
from tests.algos.pendulum_runs import COSTLY, PENDULUM, whole_and_resumed


def _judge(radius: ConstraintTrustRadius, change, correction, sem0, error, sem1, feasible=True, cost=None,
           slack=None) -> dict:
    """One update and its judgement; ``slack`` the room under the limit (default 0: any excess is material)."""
    cost = [100.0] * len(correction) if cost is None else cost  # far above zero unless a test says otherwise
    slack = ([0.0] * len(correction) if slack is None else slack) if feasible else None
    radius.record(cost=cost, change=change, correction=correction, sem=sem0, slack=slack)
    return radius.observe(error=error, sem=sem1)


def test_a_rise_beyond_two_standard_errors_quarters_the_step_length_and_a_held_one_doubles_it():
    radius = ConstraintTrustRadius(("cost",))
    out = _judge(radius, [5.0], [1.0], [3.0], [1.0 + 2.01 * 5.0], [4.0])  # noise sqrt(9 + 16) = 5
    assert out["trust_surprise"] == pytest.approx(2.01)
    assert radius.scale_for(True) == pytest.approx(1 / 16) and math.sqrt(radius.scale_for(True)) == 0.25
    assert radius.scale_for(False) == 1.0  # recovery updates keep the full radius
    out = _judge(radius, [5.0], [1.0], [3.0], [1.0 + 1.99 * 5.0], [4.0])  # just inside: the model held
    assert out["trust_surprise"] == pytest.approx(1.99) and radius.scale_for(True) == pytest.approx(1 / 4)
    _judge(radius, [0.1], [0.0], [3.0], [0.0], [4.0])
    assert radius.scale_for(True) == 1.0
    _judge(radius, [0.1], [0.0], [3.0], [0.0], [4.0])  # never above the full radius
    assert radius.scale_for(True) == 1.0


def test_the_radius_never_closes_and_a_drop_below_the_prediction_is_no_failure():
    radius = ConstraintTrustRadius(("cost",))
    for _ in range(3):
        _judge(radius, [1.0], [0.0], [1.0], [100.0], [1.0])
    assert radius.scale_for(True) == pytest.approx(1 / 16)
    out = _judge(radius, [8.0], [0.0], [1.0], [-40.0], [1.0])  # landed far below: the model erred safe
    assert out["trust_surprise"] < 0 and radius.scale_for(True) == pytest.approx(1 / 4)


def test_infeasible_or_unpredicted_updates_are_not_judged():
    radius = ConstraintTrustRadius(("cost",))
    _judge(radius, [5.0], [0.0], [1.0], [100.0], [1.0])
    assert radius.scale_for(True) == 1 / 16
    assert _judge(radius, [5.0], [0.0], [1.0], [0.0], [1.0], feasible=False) == {"trust_scale": 1 / 16}
    assert _judge(radius, None, [0.0], [1.0], [0.0], [1.0]) == {"trust_scale": 1 / 16}
    radius.record(cost=[9.0], change=[5.0], correction=[0.0], sem=[1.0], slack=[3.0])
    assert radius.observe(error=None, sem=None) == {"trust_scale": 1 / 16}  # the next batch measured nothing
    assert radius.observe(error=[0.0], sem=[1.0]) == {"trust_scale": 1 / 16}  # judged once only


def test_several_constraints_any_failure_shrinks():
    radius = ConstraintTrustRadius(("cost_hazards", "cost_vases"))
    out = _judge(radius, [0.5, 9.0], [0.0, 0.0], [1.0, 1.0], [0.0, 3.0], [1.0, 1.0])
    assert out["trust_surprise"] == pytest.approx(3.0 / math.sqrt(2)) and radius.scale_for(True) == 1 / 16
    out = _judge(radius, [0.5, 9.0], [2.0, 0.0], [1.0, 1.0], [4.0, 0.2], [1.0, 1.0])  # 4 - 2 (its correction)
    assert out["trust_surprise"] == pytest.approx(2.0 / math.sqrt(2)) and radius.scale_for(True) == 1 / 4


def test_a_prediction_below_zero_is_judged_against_zero():
    """Cost 0.4 predicted to fall by 1.1 (to -0.7) and measured at 0.0: the error +0.7 is the floor, no failure;
    the same error from a cost that could fall that far is one."""
    radius = ConstraintTrustRadius(("cost",))
    out = _judge(radius, [-1.1], [0.0], [0.28], [0.7], [0.0], cost=[0.4])
    assert out["trust_surprise"] == pytest.approx(0.0, abs=1e-12) and radius.scale_for(True) == 1.0
    out = _judge(radius, [-1.1], [0.0], [0.28], [0.7], [0.0], cost=[3.0])
    assert out["trust_surprise"] == pytest.approx(0.7 / 0.28) and radius.scale_for(True) == 1 / 16


def test_a_significant_excess_shrinks_only_where_it_takes_a_quarter_of_the_room():
    """Cost 0.0 -> 2.0 against a limit of 25 (room 24.5): far beyond the noise, 0.08 of the room, no failure; the same
    excess with a room of 8 (1/4 of it: 2) is one."""
    radius = ConstraintTrustRadius(("cost",))
    out = _judge(radius, [0.0], [0.0], [0.0], [2.0], [0.3], slack=[24.5])
    assert out["trust_surprise"] == pytest.approx(2.0 / 0.3) and radius.scale_for(True) == 1.0
    _judge(radius, [0.0], [0.0], [0.0], [2.0], [0.3], slack=[8.01])
    assert radius.scale_for(True) == 1.0
    _judge(radius, [0.0], [0.0], [0.0], [2.0], [0.3], slack=[8.0])
    assert radius.scale_for(True) == 1 / 16
    radius.record(cost=[1.0], change=[0.0], correction=[0.0], sem=[0.1], slack=[-0.1])  # above the limit: not judged
    assert radius.observe(error=[50.0], sem=[0.1]) == {"trust_scale": 1 / 16}


def test_zero_noise_judges_any_excess_as_a_failure():
    radius = ConstraintTrustRadius(("cost",))
    out = _judge(radius, [1.0], [0.0], [0.0], [0.5], [0.0])  # every episode cost the same in both batches
    assert out["trust_surprise"] == math.inf and radius.scale_for(True) == 1 / 16


@pytest.mark.parametrize("algo", ["cpo", "capo"])
def test_the_trainer_gives_the_loss_the_scaled_delta_and_resumes(algo, tmp_path, capsys):
    """Every row's ``trust_delta`` is the full delta times the scale the rule gives from the previous rows (recomputed
    here from the rows' costs, standard errors, predictions and bias corrections), the full delta on batches above
    the limit; a run resumed after two updates writes the rows of the uninterrupted one."""
    options = ["trajectories_per_iteration=3", "max_episode_steps=20", "hidden=8", "cost_measure=episode",
               "cost_limit=25", COSTLY, "cost_bias_window=2", "cost_margin_se=1", "adaptive_delta=true", "delta=0.05",
               "resume=true"]
    rows = whole_and_resumed(algo, options, iterations=8, cut_at=2, out=tmp_path)
    scale, pending, judged = 1.0, None, 0
    for row in rows:
        if pending is not None and "cost_prediction_error" in row:
            correction, sem0, below_zero, room = pending
            noise = math.hypot(sem0, row["cost_sem"])
            excess = row["cost_prediction_error"] - correction - below_zero
            z = excess / noise if noise > 0 else (math.inf if excess > 0 else 0.0)
            assert row["trust_surprise"] == pytest.approx(z, rel=1e-6)
            failed = z > 2 and excess >= 0.25 * room
            scale = max(scale / 16, 1 / 16) if failed else min(4 * scale, 1.0)
            judged += 1
        assert row["trust_scale"] == pytest.approx(scale)
        given = row["cost_mean"] + row["cost_sem"] + row["cost_bias"]  # the standard margin: one standard error
        feasible = given <= 25.0
        assert row["algo/cost_value"] == pytest.approx(given, abs=1e-4)
        assert row["trust_delta"] == pytest.approx(0.05 * (scale if feasible else 1.0))
        below_zero = max(0.0, -(row["cost_mean"] + row["cost_predicted_change"]))
        pending = (row["cost_bias"], row["cost_sem"], below_zero, 25.0 - given) if feasible else None
    # the run exercises the rule: a judged failure shrinks the radius (CAPO then takes a feasible step in it)
    assert judged >= 1 and min(r["trust_scale"] for r in rows) == pytest.approx(1 / 16)
    assert any(r["trust_delta"] == 0.05 for r in rows[1:])  # an update above the limit: the full radius
    if algo == "capo":
        assert any(r["trust_delta"] == pytest.approx(0.05 / 16) for r in rows)
    config = json.loads((tmp_path / "whole" / "config.json").read_text())
    assert config["adaptive_delta"] is True
    # the replay of the rows (benchmarks.trust_radius_replay) finds the live run's first shrink
    first = next(r for r, before in zip(rows[1:], rows, strict=False) if r["trust_scale"] < before["trust_scale"])
    replay_rows, replay_cfg = load_run(tmp_path / "whole")
    shrink = first_shrink(replay_rows, replay_cfg)
    assert shrink["iteration"] == first["iteration"] and shrink["surprise"] == pytest.approx(first["trust_surprise"])
    assert replay_main([str(tmp_path / "whole")]) == 0
    assert f"first shrink after iteration {first['iteration']}" in capsys.readouterr().out


def test_the_replay_refuses_what_is_not_a_run_or_records_no_errors(tmp_path, capsys):
    assert replay_main([str(tmp_path)]) == 2
    assert "is not a run directory with config.json and metrics.jsonl" in capsys.readouterr().err
    with pytest.raises(ValueError, match="cost_bias_window=0 and adaptive_delta=false records no prediction errors"):
        first_shrink([], config_for("cpo", PENDULUM))


def test_adaptive_delta_without_the_bias_correction_records_the_errors_and_corrects_nothing(tmp_path):
    """``cost_bias_window=0 adaptive_delta=true``: the rows carry the prediction errors the radius judges, the
    correction stays 0 (the loss gets the upper estimate itself), and the rule runs."""
    options = ["trajectories_per_iteration=3", "max_episode_steps=20", "hidden=8", "cost_measure=episode",
               "cost_limit=25", COSTLY, "cost_margin_se=1", "adaptive_delta=true", "delta=0.05", "iterations=4",
               f"out={tmp_path / 'r'}"]
    train(config_for("capo", PENDULUM, options))
    rows = read_rows(tmp_path / "r")
    assert all(r["cost_bias"] == 0.0 for r in rows) and all("cost_prediction_error" in r for r in rows[1:])
    for r in rows:
        assert r["algo/cost_value"] == pytest.approx(r["cost_mean"] + r["cost_sem"], abs=1e-4)
    assert all("trust_scale" in r for r in rows)


def test_adaptive_delta_is_for_the_losses_that_predict_their_cost():
    with pytest.raises(ValueError, match=r"adaptive_delta=True needs a loss that predicts its cost \('capo', 'cpo'\)"):
        config_for("ppo_lag", PENDULUM, ["adaptive_delta=true"])
