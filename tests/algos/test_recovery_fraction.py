"""The recovery steps' delivered fraction (``recovery_window``): the slope, the scaled violation, the trainer's rows."""

from __future__ import annotations

import numpy as np
import pytest

from capo_rl.algos.config import config_for
from capo_rl.algos.recovery_fraction import FRACTION_Z, MIN_FRACTION, RecoveryFraction
from capo_rl.algos.trainer import read_rows, train
from capo_rl.benchmarks.trust_radius_replay import first_scaled_recovery, load_run
from capo_rl.benchmarks.trust_radius_replay import main as replay_main
from tests.algos.pendulum_runs import CLOCKS, COSTLY, PENDULUM, whole_and_resumed


def _slope(predicted: list[float], delivered: list[float], variances: list[float]) -> float:
    """The weighted least-squares slope through the origin plus one standard error, from numpy's solver and the
    inverse of the normal matrix (the oracle), clipped."""
    root = 1.0 / np.sqrt(np.array(variances))
    design = (np.array(predicted) * root)[:, None]
    solution, *_ = np.linalg.lstsq(design, np.array(delivered) * root, rcond=None)
    standard_error = float(np.sqrt(np.linalg.inv(design.T @ design)[0, 0]))
    return float(np.clip(solution[0] + FRACTION_Z * standard_error, MIN_FRACTION, 1.0))


def test_the_fraction_is_the_least_squares_slope_of_the_last_window_net_of_the_shift():
    rng = np.random.default_rng(3)
    fraction = RecoveryFraction(window=4, cost_keys=("cost",))
    predicted, delivered, variances = [], [], []
    for _ in range(9):
        change, shift, before = -rng.uniform(4, 12), rng.uniform(0, 2), rng.uniform(25, 35)
        sem_before, sem_after = rng.uniform(0.05, 0.3, size=2)
        after = before + shift + 0.6 * change + rng.normal(0, np.hypot(sem_before, sem_after))
        fraction.record(given=[before + 1.0], limits=[25.0], change=[change], shift=[shift], plain=[before],
                        sem=[sem_before])
        out = fraction.observe([after], sem=[sem_after])
        predicted, delivered = [*predicted, change][-4:], [*delivered, after - before - shift][-4:]
        variances = [*variances, sem_before ** 2 + sem_after ** 2][-4:]
        assert out["recovery_fraction"] == pytest.approx(_slope(predicted, delivered, variances), rel=1e-9)
    assert 0.55 < fraction.fractions()[0] < 0.75  # the 0.6 the steps delivered, through the noise


def test_a_recovery_within_the_noise_is_not_taken_as_evidence():
    """A step predicted to lower the cost by 1 that lowered it by 0, with batches of standard error 1: the slope is 0
    but its standard error is 1.41, so the fraction stays 1 (nothing is scaled); the same with standard errors of
    0.1 scales the violation by the floor."""
    for sem, expected in ((1.0, 1.0), (0.1, MIN_FRACTION)):
        fraction = RecoveryFraction(window=5, cost_keys=("cost",))
        fraction.record(given=[26.0], limits=[25.0], change=[-1.0], shift=[0.0], plain=[26.0], sem=[sem])
        assert fraction.observe([26.0], sem=[sem]) == {"recovery_fraction": pytest.approx(expected)}


def test_the_fraction_is_clipped_and_feasible_steps_are_not_counted():
    fraction = RecoveryFraction(window=5, cost_keys=("cost",))
    fraction.record(given=[24.0], limits=[25.0], change=[3.0], shift=[0.0], plain=[24.0], sem=[0.1])  # feasible
    assert fraction.observe([40.0], sem=[0.1]) == {"recovery_fraction": 1.0}  # not a recovery: not counted
    fraction.record(given=[30.0], limits=[25.0], change=[-5.0], shift=[0.0], plain=[30.0], sem=[0.1])
    assert fraction.observe([31.0], sem=[0.1]) == {"recovery_fraction": MIN_FRACTION}  # it rose: the floor
    fraction.record(given=[30.0], limits=[25.0], change=[-5.0], shift=[0.0], plain=[30.0], sem=[0.1])
    fraction.observe([15.0], sem=[0.1])  # delivered 3x: slope (5 * -1 + 5 * 15) / 50 = 1.4, clipped to 1
    assert fraction.fractions() == [1.0]
    assert fraction.given([30.0], [25.0]) == [30.0]


def test_the_given_cost_scales_each_violated_constraint_by_its_own_fraction():
    fraction = RecoveryFraction(window=3, cost_keys=("a", "b"))
    fraction.record(given=[12.0, 4.0], limits=[10.0, 5.0], change=[-4.0, 1.0], shift=[0.0, 0.0], plain=[11.0, 4.0],
                    sem=[0.0, 0.0])
    out = fraction.observe([9.0, 9.0], sem=[0.0, 0.0])  # no spread: the slope exact, 2 of the 4 predicted
    assert out == {"recovery_fraction/a": pytest.approx(0.5), "recovery_fraction/b": 1.0}
    assert fraction.given([11.0, 7.0], [10.0, 5.0]) == pytest.approx([12.0, 7.0])  # a: 10 + 1 / 0.5; b: its own 1


def test_nothing_is_recorded_for_an_unmeasured_batch_or_a_step_without_a_prediction():
    fraction = RecoveryFraction(window=3, cost_keys=("cost",))
    fraction.record(given=[30.0], limits=[25.0], change=None, shift=[0.0], plain=[30.0], sem=[0.1])
    fraction.observe([10.0], sem=[0.1])
    fraction.record(given=[30.0], limits=[25.0], change=[-5.0], shift=[0.0], plain=[30.0], sem=[0.1])
    fraction.observe(None, sem=None)
    assert fraction.steps == [[]] and fraction.fractions() == [1.0]


def test_a_step_that_predicted_no_decrease_or_an_unknown_spread_is_left_out():
    fraction = RecoveryFraction(window=3, cost_keys=("cost",))
    for change, sem_after in ((0.5, 0.1), (-4.0, float("nan")), (-4.0, 0.1)):
        fraction.record(given=[30.0], limits=[25.0], change=[change], shift=[0.0], plain=[30.0], sem=[0.1])
        fraction.observe([29.0], sem=[sem_after])
    assert fraction.steps == [[(-4.0, -1.0, pytest.approx(0.02))]]  # the third alone


@pytest.mark.parametrize("window", [0.5, -1, True])
def test_a_bad_window_is_refused(window):
    with pytest.raises(ValueError, match=f"window={window!r} must be an integer >= 1"):
        RecoveryFraction(window=window, cost_keys=("cost",))


def test_the_config_refuses_a_bad_window_or_an_algorithm_that_predicts_nothing():
    with pytest.raises(ValueError, match="recovery_window=-1 must be an integer >= 0"):
        config_for("cpo", PENDULUM, ["recovery_window=-1"])
    with pytest.raises(ValueError, match="recovery_window=3 needs a loss that predicts its cost"):
        config_for("ppo_lag", PENDULUM, ["recovery_window=3"])


@pytest.mark.parametrize("algo", ["cpo", "capo"])
def test_the_trainer_scales_the_violation_by_the_measured_fraction_and_resumes(algo, tmp_path):
    """Each row's ``algo/cost_value`` (what the loss was given) is the limit plus the violation over the fraction
    that the rows' earlier recovery steps delivered, recomputed here with numpy's least squares; the cost under the
    limit is given as it is; a run resumed after three updates writes the rows of the uninterrupted one."""
    limit = 3.0
    options = ["trajectories_per_iteration=3", "max_episode_steps=20", "hidden=8", "cost_measure=episode",
               f"cost_limit={limit}", COSTLY, "cost_bias_window=2", "cost_margin_se=1", "recovery_window=3",
               "delta=0.05", "resume=true"]
    rows = whole_and_resumed(algo, options, iterations=8, cut_at=3, out=tmp_path)
    predicted, delivered, variances, recoveries, scaled = [], [], [], 0, 0
    for row, after in zip(rows, [*rows[1:], None], strict=True):
        kappa = _slope(predicted[-3:], delivered[-3:], variances[-3:]) if predicted else 1.0
        assert row["recovery_fraction"] == pytest.approx(kappa, rel=1e-6)
        before = row["cost_mean"] + row["cost_sem"] + row["cost_bias"]  # the margin and the bias correction
        expected = limit + (before - limit) / kappa if before > limit else before
        assert row["algo/cost_value"] == pytest.approx(expected, rel=1e-5)
        if before > limit:
            recoveries += 1
            scaled += kappa < 1.0
            if after is not None:
                predicted.append(row["cost_predicted_change"])
                delivered.append(after["cost_mean"] - row["cost_mean"] - row["cost_bias"])
                variances.append(row["cost_sem"] ** 2 + after["cost_sem"] ** 2)
    assert recoveries >= 3 and scaled >= 1  # the run exercises the rule: a violation given scaled up


def test_the_replay_finds_where_the_rule_leaves_a_run_trained_without_it(tmp_path):
    """Replayed with ``--recovery-window 3`` along a CPO run trained without the rule, the first scaled batch is
    where the same run trained with ``recovery_window=3`` first gives its loss another cost: every row before it the
    same (the fraction's column aside), that row's ``algo/cost_value`` different."""
    options = ["trajectories_per_iteration=3", "max_episode_steps=20", "hidden=8", "cost_measure=episode",
               "cost_limit=3", COSTLY, "cost_bias_window=2", "cost_margin_se=1", "delta=0.05", "iterations=8"]
    train(config_for("cpo", PENDULUM, [*options, f"out={tmp_path / 'without'}"]))
    train(config_for("cpo", PENDULUM, [*options, "recovery_window=3", f"out={tmp_path / 'with'}"]))
    rows, cfg = load_run(tmp_path / "without")
    scaled = first_scaled_recovery(rows, cfg, window=3)
    assert scaled is not None
    first = scaled["iteration"]
    drop = ("recovery_fraction", *CLOCKS)
    without = [{k: v for k, v in r.items() if k not in drop} for r in rows]
    with_rule = [{k: v for k, v in r.items() if k not in drop} for r in read_rows(tmp_path / "with")]
    assert 0 < first < 8 and with_rule[:first] == without[:first]
    assert with_rule[first]["algo/cost_value"] != pytest.approx(without[first]["algo/cost_value"], rel=1e-6)
    assert replay_main([str(tmp_path / "without"), "--recovery-window", "3"]) == 0
    with pytest.raises(ValueError, match="recovery_window=3 recorded steps it had already scaled"):
        first_scaled_recovery(*load_run(tmp_path / "with"), window=3)
