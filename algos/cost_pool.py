"""The episode cost the losses constrain, pooled over the last few batches' ended episodes.

CPO and CAPO constrain ``J_C``, the mean episode cost of the batch they update on. Where a batch ends few episodes
and their costs are sparse and heavy-tailed, that mean is mostly noise: on Safety-Gymnasium's PointGoal1 (ten
1000-step episodes a batch) the standard error of a batch's mean episode cost was 10-40 at means of 10-80
(docs/results/navigation.md), larger than the room under the limit of 25, so whether an update is a recovery step
is decided by the draw. Pooling the last ``batches`` batches' episodes (each batch's policy a trust region from the
next) divides the variance by about ``batches`` at a lag of about ``(batches - 1) / 2`` updates.

The pooled mean weighs each batch by its ended episodes; its standard error is that of the mean of all pooled
episodes, from their sample variance (each batch's own, ``sem^2 n``, plus the spread of the batch means about the
pooled mean), so a drift between batches widens it.

Examples:
    >>> pool = CostPool(batches=2, columns=[("cost_mean", "cost_sem")])
    >>> pool.observe({"episodes": 2, "cost_mean": 10.0, "cost_sem": 2.0})  # one batch: its own mean and error
    {'cost_mean': 10.0, 'cost_sem': 2.0}
    >>> pooled = pool.observe({"episodes": 2, "cost_mean": 20.0, "cost_sem": 2.0})
    >>> pooled["cost_mean"], round(pooled["cost_sem"], 4)  # episodes 8, 12 and 18, 22: mean 15, s = 6.218
    (15.0, 3.1091)
    >>> pool.observe({"episodes": 0, "cost_mean": None, "cost_sem": None})  # no ended episode: the kept two
    {'cost_mean': 15.0, 'cost_sem': 3.1091263510296048}
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

POOLED_PREFIX = "pooled_"
"""The metric rows' pooled columns: ``pooled_cost_mean``, ``pooled_cost_sem`` (per cost key as the plain ones)."""


def with_pooled(row: Mapping[str, Any]) -> dict[str, Any]:
    """A metric row (or a batch's stats) with its pooled columns, where it has them, in place of the plain ones: what
    the losses were given.

    >>> with_pooled({"cost_mean": 30.0, "pooled_cost_mean": 22.0, "return_mean": 1.0})
    {'cost_mean': 22.0, 'pooled_cost_mean': 22.0, 'return_mean': 1.0}
    """
    return {**row, **{k[len(POOLED_PREFIX):]: v for k, v in row.items() if k.startswith(POOLED_PREFIX)}}


class CostPool:
    """The last ``batches`` measured batches' episode-cost statistics, per ``(mean column, standard-error column)``
    pair of the metric rows, and their pooled values.

    Args:
        batches: how many of the latest batches that ended an episode are pooled (``>= 1``; 1 is the batch alone).
        columns: the rows' ``(mean, standard error)`` column pairs to pool (one per constraint).
    """

    def __init__(self, batches: int, columns: Sequence[tuple[str, str]]):
        if not (isinstance(batches, int) and not isinstance(batches, bool) and batches >= 1):
            raise ValueError(f"batches={batches!r} must be an integer >= 1")
        self.batches, self.columns = batches, [tuple(pair) for pair in columns]
        self.kept: list[list[tuple[int, float, float | None]]] = [[] for _ in self.columns]

    def observe(self, stats: Mapping[str, Any]) -> dict[str, float | None]:
        """Take a batch's stats (``episodes`` and the column pairs; a mean of ``None``: no episode ended, and the
        batch does not count towards ``batches``); return the pooled mean and standard error under the same column
        names (none for a pair never measured)."""
        out: dict[str, float | None] = {}
        episodes = int(stats.get("episodes") or 0)
        for kept, (mean_column, sem_column) in zip(self.kept, self.columns, strict=True):
            mean = stats.get(mean_column)
            if mean is not None and episodes > 0:
                sem = stats.get(sem_column)
                kept.append((episodes, float(mean), None if sem is None else float(sem)))
                del kept[:-self.batches]
            if kept:
                out[mean_column], out[sem_column] = pooled(kept)
        return out

    def load_rows(self, rows: Sequence[Mapping[str, Any]]) -> None:
        """Continue from a resumed run's metric rows (each row holds its batch's stats)."""
        self.kept = [[] for _ in self.columns]
        for row in rows:
            self.observe(row)


def pooled(batches: Sequence[tuple[int, float, float | None]]) -> tuple[float, float | None]:
    """The mean and its standard error over the episodes of ``(episodes, mean, sem)`` batches (``sem`` ``None``: a
    batch of one episode, no spread of its own). One episode in all: its mean and no error (``None``, as
    :func:`~capo_rl.algos.episodes.standard_error`, so that a margin adds nothing).

    >>> pooled([(4, 3.0, 1.0)])  # one batch: its own values
    (3.0, 1.0)
    >>> pooled([(1, 7.0, None)])
    (7.0, None)
    >>> m, e = pooled([(2, 0.0, 1.0), (2, 4.0, 1.0)])  # -1, 1, 3, 5: mean 2, s^2 = 20/3, se = sqrt(5/3)
    >>> m, round(e, 6) == round(math.sqrt(5 / 3), 6)
    (2.0, True)
    """
    total = sum(n for n, _, _ in batches)
    mean = sum(n * m for n, m, _ in batches) / total
    if total < 2:
        return mean, None
    within = sum((sem ** 2) * n * (n - 1) for n, _, sem in batches if sem is not None)  # (n - 1) s^2, s^2 = sem^2 n
    between = sum(n * (m - mean) ** 2 for n, m, _ in batches)
    return mean, math.sqrt((within + between) / (total - 1) / total)
