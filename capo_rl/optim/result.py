"""Result and status types of the constrained optimizers.

The shape follows ``scipy.optimize.OptimizeResult``: a solution ``x``, a
``status`` from a closed enum, a human-readable ``message``, the iteration
count ``nit`` and ``success``; non-convergence is reported, never raised.

Examples:
    >>> from capo_rl.optim import SolverStatus
    >>> SolverStatus.SOLVED.success, SolverStatus.INFEASIBLE.success
    (True, False)
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import torch


class SolverStatus(enum.Enum):
    """Outcome of a solve. Only ``SOLVED`` counts as success."""

    SOLVED = "solved"
    """The KKT conditions hold to the requested tolerances."""
    ITERATION_LIMIT = "iteration_limit"
    """The iteration budget ran out first (always the case for the fixed-step
    ``paper`` schedule unless it happens to meet the tolerances); ``x`` is the
    last, strictly feasible iterate."""
    INFEASIBLE = "infeasible"
    """No strictly feasible point exists; ``message`` names the conflicting rows."""
    NOT_CONVEX = "not_convex"
    """The Hessian is not positive definite."""
    INVALID_INPUT = "invalid_input"
    """An input holds NaN or an infinity where none is allowed."""
    NUMERICAL_ERROR = "numerical_error"
    """A linear system was singular or an iterate became non-finite."""

    @property
    def success(self) -> bool:
        """Whether this status means a usable optimum."""
        return self is SolverStatus.SOLVED


@dataclass
class QPResult:
    """Solution of ``min 1/2 x^T H x + c^T x  s.t.  A x <= b``.

    Attributes:
        x: the solution (or last iterate), shape ``(d,)``, the dtype of ``c``.
            Filled with NaN only when ``status`` is ``INVALID_INPUT``,
            ``NOT_CONVEX`` or ``NUMERICAL_ERROR`` with no finite iterate.
        lam: Lagrange multipliers of the rows of ``A``, shape ``(m,)``, ``>= 0``.
        status: a :class:`SolverStatus`.
        message: one line saying what happened.
        nit: interior-point iterations of the main phase.
        fun: objective value at ``x``.
        max_violation: ``max(0, max_i (A x - b)_i)``.
        dual_residual: ``||H x + c + A^T lam||_inf`` at the returned point.
        complementarity: mean of ``lam_i * (b - A x)_i``.
        phase1_nit: iterations spent finding a strictly feasible start (0 if
            the given start was strictly feasible).
        schedule: the schedule that produced the result.
    """

    x: torch.Tensor
    lam: torch.Tensor
    status: SolverStatus
    message: str
    nit: int
    fun: float
    max_violation: float
    dual_residual: float = float("nan")
    complementarity: float = float("nan")
    phase1_nit: int = 0
    schedule: str = "converged"
    history: list[dict[str, float]] = field(default_factory=list, repr=False)

    @property
    def success(self) -> bool:
        """``True`` iff ``status`` is ``SOLVED``."""
        return self.status.success
