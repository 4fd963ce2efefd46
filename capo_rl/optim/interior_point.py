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
after which ``H^{-1} r_d = x + z + Y lam`` and each iteration costs ``O(d m + m^3)``.

Schedules:

* ``converged`` (default): Mehrotra predictor-corrector, fraction-to-boundary
  steps, barrier ``mu`` driven to zero, stop at tolerance.
* ``paper``: eq. 26, fixed steps ``x += eta_theta dx``, ``lam += eta_lambda dlam``
  for ``K`` iterations. The paper leaves ``mu`` unspecified; we centre on
  ``sigma = 0.1`` times the current mean complementarity. Steps are additionally
  capped by the fraction-to-boundary rule, so iterates stay strictly feasible
  (the paper's claim for eq. 26) even when a fixed step would cross a boundary.

A strictly feasible start is needed by both. When ``x0`` is missing or not strictly
feasible, phase I solves, in the row space of ``A``,
``min t + rho/2 (||y||^2 + t^2)  s.t.  A (x0 + A^T y) - t <= b,  t >= -margin``
with the same interior-point core; ``t* >= 0`` proves there is no strictly feasible
point and its multipliers name the conflicting rows.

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

import torch

from capo_rl.optim.cg import DEFAULT_CG_RTOL
from capo_rl.optim.hessian import (
    Hessian,
    HessianSpec,
    NonFiniteHessianError,
    NotPositiveDefiniteError,
    Operator,
    ScaledIdentity,
    as_hessian,
)
from capo_rl.optim.result import QPResult, SolverStatus

SCHEDULES = ("converged", "paper")

PAPER_STEP_THETA = 0.01
"""eta_theta of eq. 26 (paper Sec. VI-B: eta_theta = eta_lambda = 0.01)."""
PAPER_STEP_LAMBDA = 0.01
"""eta_lambda of eq. 26 (paper Sec. VI-B)."""
PAPER_ITERATIONS = 10
"""K, interior-point iterations per policy update (paper Sec. VI-B, Algorithm 1)."""
PAPER_CENTERING = 0.1
"""sigma for the paper schedule; the paper does not state mu (our choice, a common default)."""

FRACTION_TO_BOUNDARY = 0.995
"""Keep at least 0.5% of each slack and multiplier per step (Nocedal & Wright, Sec. 16.6)."""
PHASE1_REGULARIZATION = 1e-6
"""rho in phase I: makes its QP strictly convex; small enough not to bias the margin."""
PHASE1_MARGIN = 1e-3
"""Target distance (in units of the row-normalized constraints, times 1 + max|b|) of the
phase-I point from the nearest boundary."""
NEIGHBORHOOD_GAMMA = 1e-3
"""Keep every ``s_i lam_i >= gamma * mean(s lam)`` (the wide N_-inf neighbourhood,
Wright, *Primal-Dual Interior-Point Methods*, ch. 5)."""
STEP_BACKTRACK = 0.8
"""Step shrink factor while the neighbourhood test fails."""
MIN_STEP = 1e-10
"""Smallest step tried before giving up on a direction."""
SHORT_STEP = 0.1
"""A corrector step shorter than this triggers the centred fallback direction."""
FALLBACK_CENTERING = 0.5
"""Centering sigma of the fallback direction."""
PHASE1_TOL = 1e-7
"""Phase-I tolerance: it decides feasibility, not the optimum, so it can be looser."""
PHASE1_MAX_ITER = 100
"""Phase-I iteration cap; running out is a NUMERICAL_ERROR, not a verdict."""
PRECISION_SLACK = 100.0
"""When the Newton system breaks down within this factor of the tolerances, the iterate is
reported SOLVED (at the limit of precision) rather than NUMERICAL_ERROR."""
STALL_STEP = 1e-6
"""A converged-schedule step shorter than this, with residuals within PRECISION_SLACK x tol,
means rounding, not the method, limits progress: stop and report SOLVED."""
SCHUR_JITTER = 1e-12
"""Diagonal jitter added to the unit-diagonal Schur complement only if its Cholesky fails."""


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


def _cholesky_or_none(S: torch.Tensor) -> torch.Tensor | None:
    """Cholesky factor, or ``None`` if ``S`` is not numerically positive definite.

    (``torch.linalg.cholesky`` with ``try`` is ~4x cheaper than ``cholesky_ex`` on the tiny
    ``m x m`` systems here: measured 28 vs 102 us at m = 4 with torch 2.13 on 2 CPU threads.)
    """
    try:
        return torch.linalg.cholesky(S)
    except torch.linalg.LinAlgError:
        return None


def _all_finite(v: torch.Tensor) -> bool:
    """One reduction instead of ``isfinite(v).all()`` (NaN/inf propagate through the sum)."""
    return math.isfinite(float(v.sum()))


def _fraction_to_boundary(v: torch.Tensor, dv: torch.Tensor, tau: float) -> float:
    """Largest ``alpha <= 1`` with ``v + alpha dv >= (1 - tau) v`` (``v > 0``)."""
    ratios = torch.where(dv < 0, -tau * v / dv, torch.ones_like(v))
    return min(1.0, float(ratios.min()))


class _SchurSystem:
    """``(M + diag(w)) v = rhs``, factorized once per iteration, solved for several right-hand sides.

    Near the optimum ``w = s / lam`` spans many decades (-> 0 on active rows, -> inf on
    inactive ones); Jacobi scaling to a unit diagonal keeps the Cholesky factorization well
    posed, with a jitter and then a least-squares solve as fall-backs.
    """

    def __init__(self, M: torch.Tensor, w: torch.Tensor):
        S = M + torch.diag(w)
        self.scale = S.diagonal().clamp_min(torch.finfo(S.dtype).tiny).rsqrt()
        self.S = self.scale[:, None] * S * self.scale[None, :]
        self.L = _cholesky_or_none(self.S)
        if self.L is None:
            self.L = _cholesky_or_none(self.S + SCHUR_JITTER * torch.eye(S.shape[0], dtype=S.dtype, device=S.device))

    def solve(self, rhs: torch.Tensor) -> torch.Tensor | None:
        """The solution, or ``None`` if it is not finite (a numerically singular system)."""
        r = (self.scale * rhs)[:, None]
        if self.L is not None:
            v = torch.cholesky_solve(r, self.L)[:, 0]
        else:  # numerically semi-definite: a least-squares solve still gives a usable direction
            v = torch.linalg.lstsq(self.S, r, driver="gelsd" if r.device.type == "cpu" else None).solution[:, 0]
        v = self.scale * v
        return v if _all_finite(v) else None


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


    @staticmethod
    def _newton_step(p: _Problem, schur: _SchurSystem, w, q, Ahrd, hrd, rp):
        """Solve the reduced Newton system for target ``q``; returns (dx, dlam, ds) or None.

        ``rp = A x + s - b`` is the primal residual (rounding only: iterates start feasible).
        """
        dlam = schur.solve(w * q + rp - Ahrd)
        if dlam is None:
            return None
        dx = -hrd - p.Y @ dlam
        return dx, dlam, -rp - p.A @ dx

    def _mehrotra_step(self, p: _Problem, schur: _SchurSystem, s, lam, w, gap, Ahrd, hrd, rp):
        """Predictor-corrector direction and a step that keeps ``s_i lam_i >= gamma * mean``.

        Falls back to a plain centred direction when the corrector's step is short
        (Mehrotra's second-order term misleads far from the central path).
        """
        m = s.shape[0]
        dlam_aff = schur.solve(-s + rp - Ahrd)
        if dlam_aff is None:
            return None
        ds_aff = Ahrd - rp + p.M @ dlam_aff  # = -rp - A dx_aff; the predictor needs no O(d m) product
        alpha_aff = min(_fraction_to_boundary(s, ds_aff, 1.0), _fraction_to_boundary(lam, dlam_aff, 1.0))
        gap_aff = float((s + alpha_aff * ds_aff) @ (lam + alpha_aff * dlam_aff)) / m
        sigma = min(1.0, (gap_aff / gap) ** 3) if gap > 0 else 0.0
        tau = max(FRACTION_TO_BOUNDARY, 1.0 - gap)
        comp_now = s * lam
        gamma = min(NEIGHBORHOOD_GAMMA, 0.5 * float(comp_now.min()) / max(float(comp_now.mean()), 1e-300))
        best = None
        candidates = (lambda: (sigma * gap - s * lam - ds_aff * dlam_aff) / s,  # Mehrotra corrector
                      lambda: max(sigma, FALLBACK_CENTERING) * gap / s - lam,  # centred Newton
                      lambda: gap / s - lam)  # pure centring: unjams iterates stuck at a boundary
        for target in candidates:
            step = self._newton_step(p, schur, w, target(), Ahrd, hrd, rp)
            if step is None:
                return None
            dx, dlam, ds = step
            alpha = min(_fraction_to_boundary(s, ds, tau), _fraction_to_boundary(lam, dlam, tau))
            while alpha > MIN_STEP:
                comp = (s + alpha * ds) * (lam + alpha * dlam)
                if float(comp.min()) >= gamma * float(comp.mean()):
                    break
                alpha *= STEP_BACKTRACK
            if best is None or alpha > best[3]:
                best = (dx, dlam, ds, alpha)
            if alpha >= SHORT_STEP:
                break
        return best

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
            return x, out.nit, None
        if out.status is not SolverStatus.SOLVED:
            return x, out.nit, ([], f"phase I neither found a strictly feasible point nor proved infeasibility ({out.message})")
        lam = out.lam[:m] / norms[:m]
        conflict = torch.nonzero(lam > 1e-6 * float(lam.max())).flatten().tolist() if float(lam.max()) > 0 else []
        if not conflict:
            conflict = torch.nonzero(slack <= 0).flatten().tolist()
        return x, out.nit, (conflict, -t)

    # ------------------------------------------------------------------ main loop
    def _core(self, p: _Problem, x: torch.Tensor, stop_when=None) -> _CoreOutcome:
        """Interior-point iterations from a strictly feasible ``x``.

        ``stop_when(x) -> bool`` ends the loop early with status ``SOLVED`` (phase I uses it).
        """
        m = p.A.shape[0]
        paper = self.schedule == "paper"
        lam = torch.ones(m, dtype=x.dtype, device=x.device)
        history: list[dict[str, float]] = []
        Ax = p.A @ x
        s = p.b - Ax  # slacks are iterated, not recomputed: rounding cannot push them below 0
        status, message, nit = SolverStatus.ITERATION_LIMIT, "", 0
        for it in range(self.max_iter + 1):
            rp = Ax + s - p.b
            hrd = x + p.z + p.Y @ lam  # H^{-1} r_d
            Ahrd = Ax + p.Az + p.M @ lam  # A H^{-1} r_d
            gap = float(s @ lam) / m
            dual_res = float(hrd.abs().max())
            # cheap objective estimate (H x ~ -c - A^T lam) to scale the gap test
            fun_est = 0.5 * float(p.c @ x) - 0.5 * float(Ax @ lam)
            if self.record_history:
                history.append({"iteration": it, "gap": gap, "dual_residual": dual_res, "min_slack": float(s.min())})
            dual_scale, gap_scale = 1.0 + float(x.abs().max()), max(1.0, abs(fun_est))
            if dual_res <= self.tol * dual_scale and m * gap <= self.tol * gap_scale:
                status, message, nit = SolverStatus.SOLVED, f"converged in {it} iterations", it
                break
            dual_ok = dual_res <= PRECISION_SLACK * self.tol * dual_scale
            gap_ok = m * gap <= PRECISION_SLACK * self.tol * gap_scale
            if stop_when is not None and stop_when(x):
                status, message, nit = SolverStatus.SOLVED, f"stopping rule met at iteration {it}", it
                break
            if it == self.max_iter:
                nit = it
                message = (f"ran the paper schedule's K={it} fixed-step iterations (gap {gap:.2e}, dual residual {dual_res:.2e})"
                           if paper else f"reached max_iter={it} (gap {gap:.2e}, dual residual {dual_res:.2e})")
                break
            w = s / lam
            if paper:
                q = PAPER_CENTERING * gap / s - lam
                step = self._newton_step(p, _SchurSystem(p.M, w), w, q, Ahrd, hrd, rp)
                if step is None:
                    status, message, nit = self._numerical_stop(it, dual_ok, gap_ok)
                    break
                dx, dlam, ds = step
                tau = max(FRACTION_TO_BOUNDARY, 1.0 - gap)
                alpha_p = min(self.eta_theta, _fraction_to_boundary(s, ds, tau))
                alpha_d = min(self.eta_lambda, _fraction_to_boundary(lam, dlam, tau))
            else:
                step = self._mehrotra_step(p, _SchurSystem(p.M, w), s, lam, w, gap, Ahrd, hrd, rp)
                if step is None:
                    status, message, nit = self._numerical_stop(it, dual_ok, gap_ok)
                    break
                dx, dlam, ds, alpha_p = step
                alpha_d = alpha_p
            if not paper and alpha_p < STALL_STEP and dual_ok and gap_ok:
                status, message, nit = SolverStatus.SOLVED, (
                    f"stalled at the limit of numerical precision at iteration {it}, "
                    f"within {PRECISION_SLACK:g} x tol (gap {gap:.2e})"), it
                break
            x_new, lam_new = x + alpha_p * dx, lam + alpha_d * dlam
            if not (_all_finite(x_new) and _all_finite(lam_new)):
                status, message, nit = self._numerical_stop(it, dual_ok, gap_ok)
                break
            if self.record_history:
                history[-1].update(alpha_primal=alpha_p, alpha_dual=alpha_d)
            x, lam, s = x_new, lam_new, s + alpha_p * ds
            Ax = p.A @ x
        return _CoreOutcome(x, lam, status, nit, message, history)

    @staticmethod
    def _numerical_stop(it: int, dual_ok: bool, gap_ok: bool) -> tuple[SolverStatus, str, int]:
        """Status when the Newton system breaks down: solved-at-precision if nearly optimal."""
        if dual_ok and gap_ok:
            return (SolverStatus.SOLVED,
                    f"reached the limit of numerical precision at iteration {it} within {PRECISION_SLACK:g} x tol", it)
        return SolverStatus.NUMERICAL_ERROR, f"singular Newton system or non-finite step at iteration {it}", it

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
