"""Primal-dual interior-point solver for convex QPs with linear inequality constraints.

Solves ``min 1/2 x^T H x + c^T x  s.t.  A x <= b`` (paper eq. 20 with ``H = I``,
``c = eta_n g``, ``A = P``, ``b = -phi``).

Derivation (the paper's eq. 22-25 carry sign slips, so we start from the KKT
conditions). With slacks ``s = b - A x > 0`` and multipliers ``lam > 0``::

    H x + c + A^T lam = 0,        lam_i s_i = mu.

Newton on these, with ``ds = -A dx``, ``W = diag(s / lam)`` and a target
complementarity ``q`` (``q = sigma mu / s - lam`` plus Mehrotra's second-order
term), gives::

    (A H^{-1} A^T + W) dlam = W q - A H^{-1} r_d,     r_d = H x + c + A^T lam
    dx = -H^{-1} r_d - H^{-1} A^T dlam

an ``m x m`` Schur complement. ``H`` is constant, so ``Y = H^{-1} A^T`` and
``z = H^{-1} c`` are computed once (closed form for ``h I`` and ``diag(h)``, one
Cholesky for a dense ``H``, ``m + 1`` conjugate-gradient solves for an operator),
after which ``H^{-1} r_d = x + z + Y lam``. Every iterate then stays in the span of
``x0``, ``z`` and the columns of ``Y``, so the iterations run on ``m + 2`` coefficients
(:mod:`capo_rl.optim.iterations`): ``O(m^3)`` per iteration, independent of ``d``; the only
``d``-dependent work is the ``O(d m^2)`` set-up and forming ``x`` once at the end.

Schedules:

* ``converged`` (default): Mehrotra predictor-corrector, fraction-to-boundary
  steps, barrier ``mu`` driven to zero, stop at tolerance.
* ``paper``: eq. 26, fixed steps ``x += eta_theta dx``, ``lam += eta_lambda dlam``
  for ``K`` iterations. The paper leaves ``mu`` and ``lam_0`` unspecified; we centre on
  ``sigma = 0.1`` times the current mean complementarity and start ``lam`` on the central path. Steps are additionally
  capped by the fraction-to-boundary rule, so iterates stay strictly feasible
  (the paper's claim for eq. 26) even when a fixed step would cross a boundary.

A strictly feasible start is needed by both. When ``x0`` is missing or not strictly
feasible, phase I solves, in the row space of ``A``,
``min t + rho/2 (||y||^2 + t^2)  s.t.  A (x0 + A^T y) - t <= b,  t >= -margin``
with the same interior-point core; ``t* >= 0`` proves there is no strictly feasible
point and its multipliers name the conflicting rows. Otherwise stage 2 returns the point
nearest ``x0`` whose slacks all exceed a small margin (the shortest recovery step).

Examples:
    Project ``-c`` onto the half-space ``x_0 + x_1 <= 1`` (closed form ``x = -c - lam a``):

    >>> import torch
    >>> from capo_rl.optim import InteriorPointSolver
    >>> c = torch.tensor([-2.0, -2.0], dtype=torch.float64)
    >>> A = torch.tensor([[1.0, 1.0]], dtype=torch.float64)
    >>> b = torch.tensor([1.0], dtype=torch.float64)
    >>> res = InteriorPointSolver(tol=1e-10).solve_qp(1.0, c, A, b)
    >>> res.status.name, [round(v, 6) for v in res.x.tolist()], round(float(res.lam[0]), 6)
    ('SOLVED', [0.5, 0.5], 1.5)

    Rows that contradict each other are reported, not raised:

    >>> A = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=torch.float64)
    >>> res = InteriorPointSolver().solve_qp(1.0, c, A, torch.tensor([-1.0, -1.0], dtype=torch.float64))
    >>> res.status.name, res.message
    ('INFEASIBLE', 'no strictly feasible point: rows [0, 1] conflict (best margin -1)')
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from capo_rl.optim.cg import DEFAULT_CG_RTOL
from capo_rl.optim.hessian import (
    Dense,
    Hessian,
    HessianSpec,
    NonFiniteHessianError,
    NotPositiveDefiniteError,
    Operator,
    ScaledIdentity,
    as_hessian,
)
from capo_rl.optim.iterations import ReducedProblem, iterate
from capo_rl.optim.result import QPResult, SolverStatus

SCHEDULES = ("converged", "paper")
"""``paper``: the paper's literal inner iteration, ``K = 10`` fixed steps ``eta_theta = eta_lambda = 0.01`` of
eq. 26 (Sec. VI-B), whatever the residual at the end; ``converged``: the primal-dual iteration run to
``tol``. CAPO starts either one at the same point (``objectives.capo.inner_start``) and checks either
one's step against the measured KL."""

PAPER_STEP_THETA = 0.01
"""eta_theta of eq. 26 (paper Sec. VI-B: eta_theta = eta_lambda = 0.01)."""
PAPER_STEP_LAMBDA = 0.01
"""eta_lambda of eq. 26 (paper Sec. VI-B)."""
PAPER_ITERATIONS = 10
"""K, interior-point iterations per policy update (paper Sec. VI-B, Algorithm 1)."""
PHASE1_REGULARIZATION = 1e-6
"""rho in phase I: makes its QP strictly convex; small enough not to bias the margin."""
PHASE1_MARGIN = 1e-3
"""Target distance (in units of the row-normalized constraints, times 1 + max|b|) of the
phase-I point from the nearest boundary."""
PHASE1_TOL = 1e-7
"""Phase-I tolerance: it decides feasibility, not the optimum, so it can be looser."""
PHASE1_MAX_ITER = 100
"""Phase-I iteration cap; running out is a NUMERICAL_ERROR, not a verdict."""
_STATUS = {"solved": SolverStatus.SOLVED, "iteration_limit": SolverStatus.ITERATION_LIMIT,
           "numerical_error": SolverStatus.NUMERICAL_ERROR}


@dataclass
class _Problem:
    """A validated, row-normalized problem in the working dtype."""

    hessian: Hessian
    c: torch.Tensor
    A: torch.Tensor  # (m, d), unit-norm rows
    b: torch.Tensor  # (m,)
    Y: torch.Tensor  # H^{-1} A^T, (d, m)
    z: torch.Tensor  # H^{-1} c, (d,)
    M: torch.Tensor  # A H^{-1} A^T, (m, m)
    Az: torch.Tensor  # A z, (m,)


@dataclass
class _CoreOutcome:
    x: torch.Tensor
    lam: torch.Tensor
    status: SolverStatus
    nit: int
    message: str
    history: list


class InteriorPointSolver:
    """Primal-dual interior-point QP solver (paper eq. 20-26), on torch tensors.

    Args:
        tol: relative tolerance on the dual residual (in the ``H^{-1}`` metric) and on
            the duality gap.
        max_iter: iteration cap; ``None`` means 100 for ``converged`` and ``K = 10`` for ``paper``.
        schedule: ``"converged"`` or ``"paper"`` (see the module docstring).
        eta_theta: primal step of the ``paper`` schedule (eq. 26).
        eta_lambda: dual step of the ``paper`` schedule (eq. 26).
        cg_max_iter: CG iterations per solve when ``H`` is a callable (``None``: ``4 d``).
        cg_rtol: CG relative residual tolerance when ``H`` is a callable (``None``:
            ``min(1e-10, tol / 100)``, floored at 1e-14: ``H^{-1}`` must be more exact than the answer).
        record_history: keep per-iteration diagnostics in ``QPResult.history``.

    Work is done in float64 on the device of ``c`` (float32 where the device lacks
    float64); results come back in the dtype of ``c``.
    """

    def __init__(
        self,
        tol: float = 1e-8,
        max_iter: int | None = None,
        schedule: str = "converged",
        eta_theta: float = PAPER_STEP_THETA,
        eta_lambda: float = PAPER_STEP_LAMBDA,
        cg_max_iter: int | None = None,
        cg_rtol: float | None = None,
        record_history: bool = False,
    ):
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule={schedule!r} is not one of {SCHEDULES}")
        if not (tol > 0 and math.isfinite(tol)):
            raise ValueError(f"tol={tol!r} must be a positive finite float")
        if max_iter is not None and (not isinstance(max_iter, int) or max_iter < 1):
            raise ValueError(f"max_iter={max_iter!r} must be a positive int or None")
        for name, step in (("eta_theta", eta_theta), ("eta_lambda", eta_lambda)):
            if not (0 < step <= 1):
                raise ValueError(f"{name}={step!r} must lie in (0, 1]")
        self.tol = tol
        self.schedule = schedule
        self.max_iter = max_iter if max_iter is not None else (100 if schedule == "converged" else PAPER_ITERATIONS)
        self.eta_theta = eta_theta
        self.eta_lambda = eta_lambda
        self.cg_max_iter = cg_max_iter
        self.cg_rtol = cg_rtol if cg_rtol is not None else max(1e-14, min(DEFAULT_CG_RTOL, 0.01 * tol))
        self.record_history = record_history

    # ------------------------------------------------------------------ public API
    def solve_qp(
        self,
        H: HessianSpec,
        c: torch.Tensor,
        A: torch.Tensor | None = None,
        b: torch.Tensor | None = None,
        x0: torch.Tensor | None = None,
    ) -> QPResult:
        """Minimize ``1/2 x^T H x + c^T x`` subject to ``A x <= b``.

        Args:
            H: ``h`` (meaning ``h I``), a ``(d,)`` diagonal, a ``(d, d)`` symmetric
                positive-definite matrix, or a callable ``v -> H v``.
            c: linear term, shape ``(d,)``.
            A: constraint rows, shape ``(m, d)``; ``None`` or ``m = 0`` for none.
            b: right-hand sides, shape ``(m,)``; ``+inf`` disables a row.
            x0: optional start; phase I repairs it if it is not strictly feasible.

        Returns:
            A :class:`QPResult`. Never raises on infeasibility, non-convexity,
            non-finite input or non-convergence; raises ``ValueError`` on bad shapes.
        """
        c_in = c
        c, A, b, x0 = self._check_shapes(c, A, b, x0)
        out_dtype, device = c_in.dtype, c_in.device
        work = torch.float64 if device.type != "mps" else torch.float32
        c, A, b = c.to(work), A.to(work), b.to(work)
        x0 = None if x0 is None else x0.to(device=device, dtype=work)
        d, m = c.shape[0], A.shape[0]

        def fail(status: SolverStatus, message: str) -> QPResult:
            nan_x = torch.full((d,), float("nan"), dtype=out_dtype, device=device)
            return QPResult(x=nan_x, lam=torch.zeros(m, dtype=out_dtype, device=device), status=status,
                            message=message, nit=0, fun=float("nan"), max_violation=float("nan"),
                            schedule=self.schedule)

        bad = self._nonfinite_inputs(c, A, b, x0)
        if bad:
            return fail(SolverStatus.INVALID_INPUT, bad)
        try:
            hessian = as_hessian(H, d, work, device, cg_max_iter=self.cg_max_iter, cg_rtol=self.cg_rtol,
                                 user_dtype=out_dtype)
        except NotPositiveDefiniteError as err:
            return fail(SolverStatus.NOT_CONVEX, str(err))
        except NonFiniteHessianError as err:
            return fail(SolverStatus.INVALID_INPUT, str(err))

        row_norm = torch.linalg.vector_norm(A, dim=1) if m else torch.zeros(0, dtype=work, device=device)
        if m and bool((b == -math.inf).any()):
            rows = torch.nonzero(b == -math.inf).flatten().tolist()
            return fail(SolverStatus.INFEASIBLE, f"rows {rows} have b = -inf: no point satisfies them")
        zero_tol = 1e-14 * (float(row_norm.max()) if m else 0.0)
        zero_row = row_norm <= zero_tol
        if bool((zero_row & (b < 0)).any()):
            rows = torch.nonzero(zero_row & (b < 0)).flatten().tolist()
            return fail(SolverStatus.INFEASIBLE, f"rows {rows} are zero with b < 0: 0 <= b is violated")
        keep = ~zero_row & torch.isfinite(b)
        kept = torch.nonzero(keep).flatten()
        An = A[kept] / row_norm[kept, None]
        bn = b[kept] / row_norm[kept]

        try:
            problem = self._factor(hessian, c, An, bn)
        except NotPositiveDefiniteError as err:
            return fail(SolverStatus.NOT_CONVEX, str(err))
        except NonFiniteHessianError as err:
            return fail(SolverStatus.INVALID_INPUT, str(err))
        if not all(bool(torch.isfinite(t).all()) for t in (problem.Y, problem.z, problem.M)):
            return fail(SolverStatus.NUMERICAL_ERROR, "H^-1 c or H^-1 A^T overflowed: H is numerically singular")

        x_start = -problem.z if x0 is None else x0
        phase1_nit = 0
        if kept.numel() == 0:
            outcome = _CoreOutcome(-problem.z, An.new_zeros(0), SolverStatus.SOLVED, 0,
                                   "unconstrained minimizer (no active rows)", [])
        else:
            slack = bn - An @ x_start
            if not bool((slack > 0).all()):
                x_start, phase1_nit, infeasible = self._phase1(x_start, An, bn)
                if infeasible:
                    rows, detail = infeasible
                    if isinstance(detail, str):
                        status, message = SolverStatus.NUMERICAL_ERROR, detail
                    else:
                        rows = kept[torch.tensor(rows, dtype=torch.long, device=device)].tolist()
                        status = SolverStatus.INFEASIBLE
                        message = f"no strictly feasible point: rows {rows} conflict (best margin {detail:.3g})"
                    return self._finish(hessian, c, A, b, x_start, An.new_zeros(kept.numel()), kept, row_norm,
                                        status, message, 0, phase1_nit, [], out_dtype)
            outcome = self._core(problem, x_start)
        if isinstance(hessian, Operator) and hessian.cg_failures and outcome.status is SolverStatus.SOLVED:
            outcome.status = SolverStatus.ITERATION_LIMIT
            outcome.message = f"converged on inexact H^-1: {len(hessian.cg_failures)} CG solve(s) {hessian.cg_failures[0]}"
        return self._finish(hessian, c, A, b, outcome.x, outcome.lam, kept, row_norm, outcome.status,
                            outcome.message, outcome.nit, phase1_nit, outcome.history, out_dtype)

    # ------------------------------------------------------------------ validation
    @staticmethod
    def _check_shapes(c, A, b, x0):
        if not isinstance(c, torch.Tensor) or c.ndim != 1:
            got = tuple(c.shape) if isinstance(c, torch.Tensor) else type(c).__name__
            raise ValueError(f"c must be a 1-D tensor of shape (d,), got {got}")
        if not c.is_floating_point():
            raise ValueError(f"c must be a floating-point tensor, got dtype {c.dtype}")
        d = c.shape[0]
        if (A is None) != (b is None):
            raise ValueError("A and b must be given together (or both None for no constraints)")
        if A is None:
            A = c.new_zeros((0, d))
            b = c.new_zeros(0)
        if not isinstance(A, torch.Tensor) or A.ndim != 2 or A.shape[1] != d:
            got = tuple(A.shape) if isinstance(A, torch.Tensor) else type(A).__name__
            raise ValueError(f"A must have shape (m, {d}) to match c, got {got}")
        if not isinstance(b, torch.Tensor) or b.ndim != 1 or b.shape[0] != A.shape[0]:
            got = tuple(b.shape) if isinstance(b, torch.Tensor) else type(b).__name__
            raise ValueError(f"b must have shape ({A.shape[0]},) to match A, got {got}")
        if x0 is not None and (not isinstance(x0, torch.Tensor) or tuple(x0.shape) != (d,)):
            got = tuple(x0.shape) if isinstance(x0, torch.Tensor) else type(x0).__name__
            raise ValueError(f"x0 must have shape ({d},) to match c, got {got}")
        return c, A.to(c.device), b.to(c.device), x0

    @staticmethod
    def _nonfinite_inputs(c, A, b, x0) -> str:
        for name, t in (("c", c), ("A", A), ("x0", x0)):
            if t is not None and not bool(torch.isfinite(t).all()):
                n = int((~torch.isfinite(t)).sum())
                return f"{name} holds {n} NaN/inf entr{'y' if n == 1 else 'ies'}"
        if bool(torch.isnan(b).any()):
            return f"b holds NaN at rows {torch.nonzero(torch.isnan(b)).flatten().tolist()}"
        return ""

    # ------------------------------------------------------------------ linear algebra
    @staticmethod
    def _factor(hessian: Hessian, c, An, bn) -> _Problem:
        Y = hessian.solve(An.T.contiguous()) if An.shape[0] else An.new_zeros((c.shape[0], 0))
        z = hessian.solve(c)
        M = An @ Y
        M = 0.5 * (M + M.T)
        return _Problem(hessian, c, An, bn, Y, z, M, An @ z)


    # ------------------------------------------------------------------ phase I
    def _phase1(self, x0, An, bn):
        """Find a strictly feasible point near ``x0``; returns (x, nit, infeasible-info or None)."""
        m = An.shape[0]
        G = An @ An.T
        r = bn - An @ x0
        margin = PHASE1_MARGIN * (1.0 + float(bn.abs().max()))
        # variables w = (y, t): G y - t <= r ; -t <= margin
        A1 = torch.cat([torch.cat([G, -torch.ones(m, 1, dtype=G.dtype, device=G.device)], dim=1),
                        torch.cat([G.new_zeros(1, m), -G.new_ones(1, 1)], dim=1)], dim=0)
        b1 = torch.cat([r, r.new_tensor([margin])])
        c1 = torch.cat([r.new_zeros(m), r.new_ones(1)])
        start = torch.cat([r.new_zeros(m), r.new_tensor([float((-r).max()) + 1.0])])
        hess = ScaledIdentity(PHASE1_REGULARIZATION)
        norms = torch.linalg.vector_norm(A1, dim=1)
        problem = self._factor(hess, c1, A1 / norms[:, None], b1 / norms)
        sub = InteriorPointSolver(tol=PHASE1_TOL, max_iter=PHASE1_MAX_ITER)
        # stop as soon as an iterate has t <= -margin / 2: every slack then exceeds margin / 2
        out = sub._core(problem, start, stop_when=lambda w: float(w[m]) <= -0.5 * margin)
        y, t = out.x[:m], float(out.x[m])
        x = x0 + An.T @ y
        slack = bn - An @ x
        if t < 0 and bool((slack > 0).all()):
            near, nit2 = self._nearest_interior_point(x0, An, G, r, y, min(margin, 0.5 * float(slack.min())))
            return near, out.nit + nit2, None
        if out.status is not SolverStatus.SOLVED:
            return x, out.nit, ([], f"phase I neither found a strictly feasible point nor proved infeasibility ({out.message})")
        lam = out.lam[:m] / norms[:m]
        conflict = torch.nonzero(lam > 1e-6 * float(lam.max())).flatten().tolist() if float(lam.max()) > 0 else []
        if not conflict:
            conflict = torch.nonzero(slack <= 0).flatten().tolist()
        return x, out.nit, (conflict, -t)

    def _nearest_interior_point(self, x0, An, G, r, y_feasible, margin: float):
        """Phase I, stage 2: ``x0 + A^T y`` nearest to ``x0`` with every slack ``>= margin``.

        Solves ``min 1/2 y^T G y  s.t.  G y <= r - margin`` (``||x - x0||^2 = y^T G y``) from the
        strictly feasible ``y_feasible`` of stage 1, so the recovery step is the shortest one, not
        wherever stage 1's iterate happened to stop (which matters to the paper schedule, whose
        K fixed steps hardly move from the start).
        """
        m = G.shape[0]
        norms = torch.linalg.vector_norm(G, dim=1)
        try:
            hess = Dense(G + PHASE1_REGULARIZATION * torch.eye(m, dtype=G.dtype, device=G.device))
        except NotPositiveDefiniteError:  # pragma: no cover - G + rho I is PD for rho > 0
            return x0 + An.T @ y_feasible, 0
        problem = self._factor(hess, G.new_zeros(m), G / norms[:, None], (r - margin) / norms)
        out = InteriorPointSolver(tol=PHASE1_TOL, max_iter=PHASE1_MAX_ITER)._core(problem, y_feasible)
        x = x0 + An.T @ out.x
        if out.status is SolverStatus.NUMERICAL_ERROR or not bool(((An @ x) < (r + An @ x0)).all()):
            return x0 + An.T @ y_feasible, out.nit  # stage 1's point is strictly feasible: keep it
        return x, out.nit

    # ------------------------------------------------------------------ main loop
    def _core(self, p: _Problem, x_start: torch.Tensor, stop_when=None) -> _CoreOutcome:
        """Interior-point iterations from a strictly feasible ``x_start`` (see :mod:`.iterations`).

        ``stop_when(x) -> bool`` ends the loop early with status ``SOLVED`` (phase I uses it).
        """
        cols = torch.cat([x_start[:, None], p.z[:, None], p.Y], dim=1)
        reduced = ReducedProblem(
            M=p.M.cpu().numpy(), b=p.b.cpu().numpy(), A_start=(p.A @ x_start).cpu().numpy(), Az=p.Az.cpu().numpy(),
            c_start=float(p.c @ x_start), c_z=float(p.c @ p.z),
            col_norms=torch.linalg.vector_norm(cols, dim=0).cpu().numpy())

        def expand(alpha: float, beta: float, u: np.ndarray) -> torch.Tensor:
            return alpha * x_start + beta * p.z + p.Y @ torch.from_numpy(u).to(p.Y)

        paper = self.schedule == "paper"
        out = iterate(reduced, self.tol, self.max_iter, paper=paper, eta_theta=self.eta_theta,
                      eta_lambda=self.eta_lambda, record_history=self.record_history,
                      stop_when=None if stop_when is None else (lambda a, b_, u: stop_when(expand(a, b_, u))))
        x = expand(out.alpha, out.beta, out.u)
        lam = torch.from_numpy(out.lam).to(p.Y)
        return _CoreOutcome(x, lam, _STATUS[out.status], out.nit, out.message, out.history)

    # ------------------------------------------------------------------ result
    def _finish(self, hessian, c, A, b, x, lam_kept, kept, row_norm, status, message, nit, phase1_nit,
                history, out_dtype) -> QPResult:
        m = A.shape[0]
        lam = torch.zeros(m, dtype=x.dtype, device=x.device)
        if kept.numel():
            lam[kept] = lam_kept / row_norm[kept]
        Hx = hessian.matvec(x)
        fun = float(0.5 * (x @ Hx) + c @ x)
        dual_residual = float((Hx + c + A.T @ lam).abs().max()) if x.numel() else 0.0
        finite_rows = torch.isfinite(b)
        viol = (A @ x - b)[finite_rows]
        max_violation = max(0.0, float(viol.max())) if viol.numel() else 0.0
        slack = (b - A @ x)[finite_rows]
        complementarity = float((lam[finite_rows] * slack).mean()) if slack.numel() else 0.0
        return QPResult(x=x.to(out_dtype), lam=lam.to(out_dtype), status=status, message=message, nit=nit,
                        fun=fun, max_violation=max_violation, dual_residual=dual_residual,
                        complementarity=complementarity, phase1_nit=phase1_nit, schedule=self.schedule,
                        history=history)
