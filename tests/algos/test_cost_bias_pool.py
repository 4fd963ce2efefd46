"""The bias correction's feasible-only rule and the pooled cost, on hand-made sequences (no training): what a live
run computes update by update equals what a resumed run rebuilds from the metric rows, per constraint."""

from __future__ import annotations

import math
import random

import pytest

from capo_rl.algos.cost_bias import BIAS_COLUMN, CHANGE_COLUMN, ERROR_COLUMN, CostBiasCorrection
from capo_rl.algos.cost_pool import CostPool, pooled
from capo_rl.algos.episodes import cost_column, standard_error

KEYS = ("cost_hazards", "cost_vases")


def _live_rows(updates: int, window: int, seed: int) -> tuple[list[dict], list[list[bool]]]:
    """A run's rows and per-update flags from a live :class:`CostBiasCorrection`: random costs, changes and flags."""
    rng = random.Random(seed)
    bias = CostBiasCorrection(window, KEYS)
    rows, flags = [], []
    for _ in range(updates):
        measured = [rng.uniform(0, 40) for _ in KEYS]
        row = {**bias.observe(measured)}
        row.update(zip(bias.columns(BIAS_COLUMN), bias.correction(), strict=True))
        counted = [rng.random() < 0.5 for _ in KEYS]
        given = [m + b for m, b in zip(measured, bias.correction(), strict=True)]
        change = [rng.uniform(-20, 5) for _ in KEYS]
        row.update(bias.record_step({"predicted_cost": [g + c for g, c in zip(given, change, strict=True)],
                                     "cost_value": given}, counted))
        rows.append(row)
        flags.append(counted)
    return rows, flags


@pytest.mark.parametrize("cut", [1, 2, 5, 9])
def test_a_resumed_correction_rebuilds_the_live_one_per_constraint(cut):
    """Resumed after ``cut`` rows (``load_rows`` with each row's flags), the correction goes on exactly as the live
    one: a row's error counts by the flag of the update before it, each constraint by its own flag."""
    rows, flags = _live_rows(12, window=3, seed=cut)
    rng = random.Random(100 + cut)
    resumed = CostBiasCorrection(3, KEYS)
    resumed.load_rows(rows[:cut], measured=None, counted=flags[:cut])
    live = CostBiasCorrection(3, KEYS)
    live.load_rows(rows, measured=None, counted=flags)
    # the errors kept, recomputed here from the rows and flags alone
    for i, key in enumerate(KEYS):
        error_column = cost_column(ERROR_COLUMN, key, KEYS)
        expected = [rows[r][error_column] for r in range(1, len(rows)) if flags[r - 1][i]][-3:]
        assert live.errors[i] == pytest.approx(expected)
        assert live.correction()[i] == pytest.approx(max(0.0, sum(expected) / len(expected)) if expected else 0.0)
        expected_cut = [rows[r][error_column] for r in range(1, cut) if flags[r - 1][i]][-3:]
        assert resumed.errors[i] == pytest.approx(expected_cut)
    assert resumed.last_counted == flags[cut - 1]
    assert any(not f for pair in flags for f in pair) and any(f for pair in flags for f in pair)
    # the resumed correction's next error counts by the last row's flag, as the live run's did
    change_columns = [cost_column(CHANGE_COLUMN, k, KEYS) for k in KEYS]
    resumed.last_measured = [rng.uniform(0, 40) for _ in KEYS]
    resumed.last_change = [rows[cut - 1][c] for c in change_columns]
    before = [list(e) for e in resumed.errors]
    resumed.observe([30.0, 30.0])
    for i in range(len(KEYS)):
        assert len(resumed.errors[i]) == (min(len(before[i]) + 1, 3) if flags[cut - 1][i] else len(before[i]))


def test_the_pool_of_single_episodes_gives_no_standard_error_then_the_pooled_one():
    """One ended episode has no standard error (the margin adds nothing, as the batch's own), two batches of one
    episode pool to the two episodes' standard error; a batch that ended none leaves the pool as it was; only the
    last ``batches`` batches count."""
    pool = CostPool(2, [("cost_mean", "cost_sem")])
    assert pool.observe({"episodes": 1, "cost_mean": 4.0, "cost_sem": None}) == {"cost_mean": 4.0, "cost_sem": None}
    second = pool.observe({"episodes": 1, "cost_mean": 10.0, "cost_sem": None})
    assert second["cost_mean"] == pytest.approx(7.0)
    assert second["cost_sem"] == pytest.approx(standard_error([4.0, 10.0]))
    assert pool.observe({"episodes": 0, "cost_mean": None, "cost_sem": None}) == second
    third = pool.observe({"episodes": 3, "cost_mean": 1.0, "cost_sem": standard_error([0.0, 1.0, 2.0])})
    assert third["cost_mean"] == pytest.approx((10.0 + 3.0) / 4)  # the 4.0 batch has left the pool
    assert third["cost_sem"] == pytest.approx(standard_error([10.0, 0.0, 1.0, 2.0]))


@pytest.mark.parametrize("sizes", [(2, 5, 3), (7,), (1, 1, 4, 2)])
def test_pooled_equals_the_statistics_of_all_the_episodes(sizes):
    """The pooled mean and standard error from per-batch (n, mean, sem) equal those of the concatenated episodes."""
    rng = random.Random(sum(sizes))
    batches = [[rng.expovariate(0.1) for _ in range(n)] for n in sizes]
    summary = [(len(b), sum(b) / len(b), standard_error(b)) for b in batches]
    every = [x for b in batches for x in b]
    mean, sem = pooled(summary)
    assert mean == pytest.approx(sum(every) / len(every), rel=1e-12)
    assert sem == pytest.approx(standard_error(every), rel=1e-9)
    assert math.isfinite(sem)
