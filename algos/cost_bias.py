"""The linearized constraint's bias, measured between updates and added to the cost the losses constrain.

CPO and CAPO bound the linear model ``J_C + b^T D`` of the next policy's cost. Where the model is biased (on Hopper
velocity the episodes grow longer as the policy learns to stay up, and a longer episode costs more at the same
per-step rate), the next batch's measured cost lands above the prediction update after update. This module keeps
the record: after each update, the step's predicted change ``b^T D`` (the loss's ``predicted_cost`` minus the
``cost_value`` it was given); at the next batch, the error ``J_C(n+1) - (J_C(n) + b^T D)`` with the plain measured
means. The losses then get ``J_C`` plus the mean error of the last ``window`` updates where it is positive, so that
the constraint aims where the model has been landing, not where it has been predicting.

Examples:
    >>> bias = CostBiasCorrection(window=2, cost_keys=("cost",))
    >>> bias.observe([20.0])  # the first batch: nothing predicted yet
    {}
    >>> bias.correction()
    [0.0]
    >>> bias.record_step({"predicted_cost": 25.0, "cost_value": 20.0})  # the update predicted +5
    {'cost_predicted_change': 5.0}
    >>> bias.observe([29.0])  # it landed 4 above: 29 - (20 + 5)
    {'cost_prediction_error': 4.0}
    >>> bias.correction()
    [4.0]
    >>> bias.record_step({"predicted_cost": 25.0, "cost_value": 33.0})  # -8 (a recovery step)
    {'cost_predicted_change': -8.0}
    >>> bias.observe([23.0])  # 23 - (29 - 8) = 2; the mean of the last two errors is 3
    {'cost_prediction_error': 2.0}
    >>> bias.correction()
    [3.0]
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from capo_rl.algos.episodes import cost_column

PREDICTING_ALGOS = ("capo", "cpo")
"""The algorithms whose losses report ``predicted_cost`` (their linearized constraint's ``J_C + b^T D``)."""
ERROR_COLUMN = "cost_prediction_error"
"""The metric rows' column (per cost key) of the last update's prediction error, measured on this batch."""
CHANGE_COLUMN = "cost_predicted_change"
"""The metric rows' column (per cost key) of the update's predicted change ``b^T D``."""
BIAS_COLUMN = "cost_bias"
"""The metric rows' column (per cost key) of the correction added to the losses' ``J_C`` for this batch."""


class ConstraintWindow:
    """What the trainer's constraint safeguards share: the last ``window`` updates, kept per cost key.

    Args:
        window: how many of the latest updates are kept (``>= 1``).
        cost_keys: the run's cost keys (the columns are named per key, as the trainer's other cost columns).
    """

    def __init__(self, window: int, cost_keys: Sequence[str]):
        if not (isinstance(window, int) and not isinstance(window, bool) and window >= 1):
            raise ValueError(f"window={window!r} must be an integer >= 1")
        self.window, self.cost_keys = window, tuple(cost_keys)

    def columns(self, name: str) -> list[str]:
        """``name``'s metric-row column per cost key."""
        return [cost_column(name, key, self.cost_keys) for key in self.cost_keys]


class CostBiasCorrection(ConstraintWindow):
    """The running prediction errors of the losses' linearized cost, per constraint (``window``: how many of the
    latest errors the correction averages; see :class:`ConstraintWindow`)."""

    def __init__(self, window: int, cost_keys: Sequence[str]):
        super().__init__(window, cost_keys)
        self.errors: list[list[float]] = [[] for _ in self.cost_keys]  # per constraint, its last counted errors
        self.last_measured: list[float] | None = None
        self.last_change: list[float] | None = None
        self.last_counted: list[bool] = [True] * len(self.cost_keys)  # which errors of the last step count
        self.last_error: list[float] | None = None  # the error :meth:`observe` measured last (None: none)

    def observe(self, measured: Sequence[float] | None) -> dict[str, float]:
        """Take the batch's plain measured ``J_C`` (``None``: no episode ended); return the row's error columns."""
        out: dict[str, float] = {}
        self.last_error = None
        if measured is not None and self.last_measured is not None and self.last_change is not None:
            error = [m - (prev + change) for m, prev, change in zip(measured, self.last_measured, self.last_change,
                                                                     strict=True)]
            self.errors = [[*kept, e][-self.window:] if counted else kept
                           for kept, e, counted in zip(self.errors, error, self.last_counted, strict=True)]
            self.last_error = error
            out = dict(zip(self.columns(ERROR_COLUMN), error, strict=True))
        self.last_measured = None if measured is None else [float(m) for m in measured]
        self.last_change = None
        return out

    def correction(self) -> list[float]:
        """What the losses' ``J_C`` is raised by: the mean of the last ``window`` errors where positive, else 0."""
        return [max(sum(kept) / len(kept), 0.0) if kept else 0.0 for kept in self.errors]

    def record_step(self, diagnostics: Mapping[str, Any], counted: Sequence[bool] | None = None) -> dict[str, float]:
        """Take the update's diagnostics (``predicted_cost`` and the ``cost_value`` it was given, each one number or
        one per constraint) and which constraints' errors of this step the correction counts (``None``: all; the
        trainer's ``cost_bias_steps="feasible"`` counts those the batch was within); return the row's
        predicted-change columns (empty when the loss predicts nothing)."""
        self.last_counted = [True] * len(self.cost_keys) if counted is None else [bool(c) for c in counted]
        if "predicted_cost" not in diagnostics or self.last_measured is None:
            self.last_change = None
            return {}
        predicted, given = (per_constraint(diagnostics["predicted_cost"]), per_constraint(diagnostics["cost_value"]))
        self.last_change = [p - g for p, g in zip(predicted, given, strict=True)]
        return dict(zip(self.columns(CHANGE_COLUMN), self.last_change, strict=True))

    def load_rows(self, rows: Sequence[Mapping[str, Any]], measured: Sequence[float] | None,
                  counted: Sequence[Sequence[bool] | None] | None = None) -> None:
        """Continue from a resumed run's metric rows: the last ``window`` counted errors, and the last row's measured
        cost (``measured``) and predicted change. ``counted``: per row, what :meth:`record_step` was told of its
        update (``None``: every error counts)."""
        error_columns, change_columns = self.columns(ERROR_COLUMN), self.columns(CHANGE_COLUMN)
        flags = [None] * len(rows) if counted is None else list(counted)
        self.errors = [[] for _ in self.cost_keys]
        before = [None, *flags][:len(rows)]  # a row's error measures the update of the row before it
        for previous, row in zip(before, rows, strict=True):
            if all(row.get(c) is not None for c in error_columns):
                for i, column in enumerate(error_columns):
                    if previous is None or previous[i]:
                        self.errors[i] = [*self.errors[i], float(row[column])][-self.window:]
        last = rows[-1] if rows else {}
        self.last_counted = [True] * len(self.cost_keys) if not flags or flags[-1] is None else list(flags[-1])
        self.last_measured = None if measured is None else [float(m) for m in measured]
        changes = [last.get(c) for c in change_columns]
        self.last_change = None if any(c is None for c in changes) else [float(c) for c in changes]


def per_constraint(value: Any) -> list[float]:
    """A diagnostic's value (one number, a tensor or a sequence of one per constraint) as a list of floats."""
    if hasattr(value, "reshape"):
        return [float(v) for v in value.reshape(-1).tolist()]
    return [float(v) for v in (value if isinstance(value, Sequence) else [value])]
