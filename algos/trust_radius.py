"""The KL radius of CPO's and CAPO's feasible steps, sized by how well their linearized cost predicted the last one.

CPO and CAPO bound the linear model ``J_C + b^T D`` of the next policy's cost inside a KL trust region of radius
``delta``. Where the cost is far from linear in the policy over that region the model cannot see what the step will
do: on Swimmer velocity the cost counts the steps whose forward speed passes a threshold, the peaks of the stroke,
and a feasible step predicted to add +8 to +12 to the episode cost added +90 to +123 (docs/results/velocity.md).
A smaller radius keeps the model accurate; a fixed smaller one slows every task where the model is accurate.

This module sizes it as a trust-region method sizes its radius from the ratio of actual to predicted change
(Nocedal & Wright, *Numerical Optimization*, 2nd ed. 2006, Algorithm 4.1: shrink the step length by 4 where the
model failed; double it, up to the full radius, where the model held on a step that reached the region's boundary,
as every CPO and CAPO step does), with the model judged against the batch noise: after each update made on a feasible
batch, the next batch measures the change of each mean episode cost; where it rose more than :data:`SURPRISE_Z`
standard errors of the difference above what the loss was told to expect (its predicted cost, never below zero,
plus the bias correction it was given) *and* that excess took at least :data:`MATERIAL_SHARE` of the room the step
had under the limit (``d`` minus the cost the loss was given), the radius of the next feasible updates shrinks;
where it did not, it grows back. The second test keeps a significant but harmless rise (0 to 2 against a limit of
25) from shrinking the radius. The step length is ``sqrt(delta)``, so the factors on ``delta`` are the squares of
Algorithm 4.1's. Updates on an infeasible batch (recovery steps) always get the full radius and are not judged:
shrinking them would slow the return under the limit.

Examples:
    >>> radius = ConstraintTrustRadius(cost_keys=("cost",))
    >>> radius.scale_for(feasible=True)
    1.0
    >>> radius.record(cost=[9.1], change=[9.8], correction=[1.6], sem=[2.7], slack=[11.6])  # predicted +9.8
    >>> radius.observe(error=[80.0], sem=[10.4])  # 80 above: 80 - 1.6 > 2 * sqrt(2.7^2 + 10.4^2), and > 11.6 / 4
    {'trust_surprise': 7.29..., 'trust_scale': 0.0625}
    >>> radius.scale_for(feasible=True), radius.scale_for(feasible=False)
    (0.0625, 1.0)
    >>> radius.record(cost=[3.0], change=[4.0], correction=[0.0], sem=[1.0], slack=[20.0])  # a rise of +4
    >>> radius.observe(error=[0.5], sem=[1.5])  # that came true
    {'trust_surprise': 0.277..., 'trust_scale': 0.25}
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from capo_rl.algos.cost_bias import BIAS_COLUMN, CHANGE_COLUMN
from capo_rl.algos.episodes import cost_column

SURPRISE_Z = 2.0
"""Standard errors of the measured change above the loss's expectation that count as the model failing (a one-sided
test at about 2.3% when the model is right and the batches' means are normal)."""
SHRINK = 1.0 / 16.0
"""``delta``'s factor where the model failed: Nocedal & Wright's Algorithm 4.1 quarters the step length."""
MATERIAL_SHARE = 0.25
"""The share of the step's room under the limit the excess must take to count: Algorithm 4.1's threshold on the ratio
of actual to predicted change (shrink below 1/4), read here as the model's error eating a quarter of the room.
Measured on the velocity suite (docs/results/velocity.md): the excesses that passed the standard-error test took
0.01-0.18 of the room on HalfCheetah, Walker2d, Ant and Humanoid, and 0.11-6.4 on Swimmer."""
GROW = 4.0
"""``delta``'s factor where the model held: Algorithm 4.1 doubles the step length."""
MIN_SCALE = SHRINK
"""The smallest scale: one shrink (a second failure at it keeps it; the radius never closes)."""
SCALE_COLUMN = "trust_scale"
"""The metric rows' column: the scale of ``delta`` for feasible updates after this batch's judgement."""
SURPRISE_COLUMN = "trust_surprise"
"""The metric rows' column: the largest, over the constraints, of the last judged step's excess over the loss's
expectation in standard errors of the measured change."""


class ConstraintTrustRadius:
    """The scale of ``delta`` for updates on feasible batches, judged from one update to the next.

    Args:
        cost_keys: the run's cost keys (one judgement per constraint: any failure shrinks; none grows).
    """

    def __init__(self, cost_keys: Sequence[str]):
        self.cost_keys = tuple(cost_keys)
        self.scale = 1.0
        self.pending: dict[str, list[float]] | None = None  # the last feasible update, awaiting its next batch

    def scale_for(self, feasible: bool) -> float:
        """The factor on ``delta`` for an update on a batch that is (``True``) or is not within every limit."""
        return self.scale if feasible else 1.0

    def record(self, cost: Sequence[float] | None, change: Sequence[float] | None, correction: Sequence[float],
               sem: Sequence[float] | None, slack: Sequence[float] | None) -> None:
        """Take an update: the batch's plain measured cost per constraint, the update's predicted change (``None``:
        it predicted nothing), the bias correction and the standard error of the batch it was given, and its room
        under each limit (the limit minus the cost the loss was given; ``None``: unmeasured). Only an update on a
        measured batch within every limit (no room below zero) is judged."""
        if cost is None or change is None or sem is None or slack is None or min(slack) < 0:
            self.pending = None
            return
        # a linear prediction below zero lands at zero at best (costs are non-negative): judge against the floor
        below_zero = [max(0.0, -(float(j) + float(p))) for j, p in zip(cost, change, strict=True)]
        self.pending = {"correction": [float(c) + b for c, b in zip(correction, below_zero, strict=True)],
                        "sem": [float(s) for s in sem], "slack": [float(r) for r in slack]}

    def observe(self, error: Sequence[float] | None, sem: Sequence[float] | None) -> dict[str, float]:
        """Judge the recorded update by the next batch: ``error`` is the measured change minus the predicted one
        (:class:`~capo_rl.algos.cost_bias.CostBiasCorrection`'s), ``sem`` the new batch's standard errors; return
        the row's columns (only the scale when nothing was judged)."""
        pending, self.pending = self.pending, None
        if pending is None or error is None or sem is None:
            return {SCALE_COLUMN: self.scale}
        surprises, failed = [], False
        for e, c, s0, s1, room in zip(error, pending["correction"], pending["sem"], sem, pending["slack"], strict=True):
            noise, excess = math.hypot(s0, s1), e - c
            z = excess / noise if noise > 0 else (math.inf if excess > 0 else 0.0)
            surprises.append(z)
            failed = failed or (z > SURPRISE_Z and excess >= MATERIAL_SHARE * room)
        worst = max(surprises)
        if failed:
            self.scale = max(self.scale * SHRINK, MIN_SCALE)
        else:
            self.scale = min(self.scale * GROW, 1.0)
        return {SURPRISE_COLUMN: worst, SCALE_COLUMN: self.scale}

    def load_rows(self, rows: Sequence[Mapping[str, Any]], cost: Sequence[float] | None, sem: Sequence[float] | None,
                  slack: Sequence[float] | None) -> None:
        """Continue from a resumed run's metric rows: the last row's scale, and its update as the pending one, given
        that batch's plain measured cost, its standard errors and its room under each limit (``None``: none)."""
        if not rows:
            return
        last = rows[-1]
        self.scale = float(last.get(SCALE_COLUMN, 1.0))
        change, correction = ([last.get(cost_column(name, key, self.cost_keys)) for key in self.cost_keys]
                              for name in (CHANGE_COLUMN, BIAS_COLUMN))
        if any(v is None for v in (*change, *correction)):
            self.pending = None
            return
        self.record(cost, change, correction, sem, slack)
