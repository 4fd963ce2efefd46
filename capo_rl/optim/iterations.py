"""The interior-point iterations, run entirely on ``m``-dimensional quantities.

Every Newton direction of the primal-dual method has the form
``dx = -H^{-1} r_d - H^{-1} A^T dlam = -(x + z + Y lam) - Y dlam`` with ``z = H^{-1} c`` and
``Y = H^{-1} A^T`` fixed. So every iterate stays in the span of ``x_start``, ``z`` and the
``m`` columns of ``Y``::

    x = alpha * x_start + beta * z + Y u

and ``A x = alpha A x_start + beta A z + M u`` with ``M = A Y``. The iterations therefore
track ``(alpha, beta, u)``, ``s`` and ``lam`` only: ``O(m^3)`` per iteration, independent of
``d``; the caller forms ``x`` once at the end (``O(d m)``). The small dense algebra runs in
NumPy float64, where a call costs about a microsecond (a torch call on a 4 x 4 matrix costs
5-30 us); the ``d``-dimensional set-up stays in torch on the caller's device.

Examples:
    One row, ``H = I``: ``min 1/2 x^2 - x  s.t.  x <= 0.5`` from ``x_start = 0``.

    >>> import numpy as np
    >>> from capo_rl.optim.iterations import ReducedProblem, iterate
    >>> p = ReducedProblem(M=np.array([[1.0]]), b=np.array([0.5]), A_start=np.array([0.0]),
    ...                    Az=np.array([-1.0]), c_start=0.0, c_z=1.0,
    ...                    col_norms=np.array([0.0, 1.0, 1.0]))
    >>> out = iterate(p, tol=1e-10, max_iter=50)
    >>> out.status, round(float(out.lam[0]), 8)
    ('solved', 0.5)
    >>> round(out.alpha * 0.0 + out.beta * -1.0 + float(out.u[0]) * 1.0, 8)  # x = alpha x0 + beta z + Y u
    0.5
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

FRACTION_TO_BOUNDARY = 0.995
"""Keep at least 0.5% of each slack and multiplier per step (Nocedal & Wright, Sec. 16.6)."""
NEIGHBORHOOD_GAMMA = 1e-3
"""Keep every ``s_i lam_i >= gamma * mean(s lam)`` (the wide N_-inf neighbourhood,
Wright, *Primal-Dual Interior-Point Methods*, ch. 5)."""
STEP_BACKTRACK = 0.8
"""Step shrink factor while the neighbourhood test fails."""
MIN_STEP = 1e-10
"""Smallest step tried before giving up on a direction."""
SHORT_STEP = 0.1
"""A corrector step shorter than this triggers the centred fall-back directions."""
FALLBACK_CENTERING = 0.5
"""Centering sigma of the first fall-back direction."""
PAPER_CENTERING = 0.1
"""sigma for the paper schedule; the paper does not state mu (our choice, a common default)."""
PAPER_INITIAL_FORCE = 0.1
"""Paper schedule: initial multipliers are at most this fraction of the objective's pull on the
rows (the paper does not state lambda_0; our choice, see ``_initial_multipliers``)."""
PRECISION_SLACK = 100.0
"""When the Newton system breaks down, or steps stall, within this factor of the tolerances,
the iterate is reported solved (at the limit of precision) rather than a numerical error."""
STALL_STEP = 1e-6
"""A converged-schedule step shorter than this, with residuals within PRECISION_SLACK x tol,
means rounding, not the method, limits progress."""
SCHUR_JITTER = 1e-12
"""Diagonal jitter added to the unit-diagonal Schur complement only if its Cholesky fails."""


@dataclass
class ReducedProblem:
    """The ``m``-dimensional data of a QP whose rows are normalized.

    Attributes:
        M: ``A H^{-1} A^T``, ``(m, m)``.
        b: right-hand sides, ``(m,)``.
        A_start: ``A x_start``, ``(m,)``.
        Az: ``A z = A H^{-1} c`` (also ``Y^T c``), ``(m,)``.
        c_start: ``c^T x_start``.
        c_z: ``c^T z``.
        col_norms: 2-norms of ``x_start``, ``z`` and the columns of ``Y`` (``m + 2``), for a
            cancellation-free bound on ``||H^{-1} r_d||``.
    """

    M: np.ndarray
    b: np.ndarray
    A_start: np.ndarray
    Az: np.ndarray
    c_start: float
    c_z: float
    col_norms: np.ndarray


@dataclass
class IterationOutcome:
    """Where the iterations ended: ``x = alpha x_start + beta z + Y u``, multipliers ``lam``."""

    alpha: float
    beta: float
    u: np.ndarray
    lam: np.ndarray
    status: str  # "solved", "iteration_limit" or "numerical_error"
    nit: int
    message: str
    history: list[dict[str, float]] = field(default_factory=list)


class SchurSystem:
    """``(M + diag(w)) v = rhs``, factorized once per iteration, solved for several right-hand sides.

    Near the optimum ``w = s / lam`` spans many decades (-> 0 on active rows, -> inf on
    inactive ones); Jacobi scaling to a unit diagonal keeps the Cholesky factorization well
    posed, with a jitter and then a least-squares solve as fall-backs.
    """

    def __init__(self, M: np.ndarray, w: np.ndarray):
        S = M + np.diag(w)
        self.scale = 1.0 / np.sqrt(np.maximum(np.diag(S), np.finfo(float).tiny))
        self.S = self.scale[:, None] * S * self.scale[None, :]
        self.L = _cholesky_or_none(self.S)
        if self.L is None:
            self.L = _cholesky_or_none(self.S + SCHUR_JITTER * np.eye(S.shape[0]))

    def solve(self, rhs: np.ndarray) -> np.ndarray | None:
        """The solution, or ``None`` if it is not finite (a numerically singular system)."""
        r = self.scale * rhs
        if self.L is not None:
            v = np.linalg.solve(self.L.T, np.linalg.solve(self.L, r))
        else:  # numerically semi-definite: a least-squares solve still gives a usable direction
            v = np.linalg.lstsq(self.S, r, rcond=None)[0]
        v = self.scale * v
        return v if np.isfinite(v).all() else None


def _cholesky_or_none(S: np.ndarray) -> np.ndarray | None:
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return None


def fraction_to_boundary(v: np.ndarray, dv: np.ndarray, tau: float) -> float:
    """Largest ``alpha <= 1`` with ``v + alpha dv >= (1 - tau) v`` (for ``v > 0``).

    >>> fraction_to_boundary(np.array([1.0, 2.0]), np.array([-4.0, 1.0]), 1.0)
    0.25
    """
    neg = dv < 0
    if not neg.any():
        return 1.0
    return min(1.0, float(np.min(-tau * v[neg] / dv[neg])))


@dataclass
class _Direction:
    """A Newton direction in coefficient form, with its slack and multiplier parts."""

    d_alpha: float
    d_beta: float
    du: np.ndarray
    dlam: np.ndarray
    ds: np.ndarray


class _State:
    """Iterate ``(alpha, beta, u, s, lam)`` and the quantities every step needs."""

    def __init__(self, p: ReducedProblem, alpha: float, beta: float, u: np.ndarray, s: np.ndarray, lam: np.ndarray):
        self.p, self.alpha, self.beta, self.u, self.s, self.lam = p, alpha, beta, u, s, lam
        self.Ax = alpha * p.A_start + beta * p.Az + p.M @ u
        self.rp = self.Ax + s - p.b  # rounding only: iterates start feasible
        self.Ahrd = self.Ax + p.Az + p.M @ lam  # A H^{-1} r_d
        self.m = s.shape[0]
        self.gap = float(s @ lam) / self.m
        # H^{-1} r_d = alpha x_start + (beta + 1) z + Y (u + lam): bound its norm term by term
        n = p.col_norms
        self.dual_res = abs(alpha) * n[0] + abs(beta + 1.0) * n[1] + float(np.abs(u + lam) @ n[2:])
        self.x_scale = abs(alpha) * n[0] + abs(beta) * n[1] + float(np.abs(u) @ n[2:])
        # objective estimate (H x ~ -c - A^T lam) to scale the gap test
        self.fun_est = 0.5 * (alpha * p.c_start + beta * p.c_z + float(p.Az @ u)) - 0.5 * float(self.Ax @ lam)

    def direction(self, schur: SchurSystem, q: np.ndarray) -> _Direction | None:
        """Newton direction for complementarity target ``q`` (see ``interior_point`` docs)."""
        w = self.s / self.lam
        dlam = schur.solve(w * q + self.rp - self.Ahrd)
        if dlam is None:
            return None
        d_alpha, d_beta, du = -self.alpha, -(self.beta + 1.0), -(self.u + self.lam) - dlam
        A_dx = d_alpha * self.p.A_start + d_beta * self.p.Az + self.p.M @ du
        return _Direction(d_alpha, d_beta, du, dlam, -self.rp - A_dx)


def iterate(
    p: ReducedProblem,
    tol: float,
    max_iter: int,
    paper: bool = False,
    eta_theta: float = 1.0,
    eta_lambda: float = 1.0,
    record_history: bool = False,
    stop_when: Callable[[float, float, np.ndarray], bool] | None = None,
) -> IterationOutcome:
    """Primal-dual interior-point iterations from ``x_start`` (strictly feasible: ``b - A x_start > 0``).

    Args:
        p: the reduced problem.
        tol: relative tolerance on the dual residual and the duality gap.
        max_iter: iteration cap (``K`` for the paper schedule).
        paper: fixed steps ``eta_theta``, ``eta_lambda`` (eq. 26) instead of Mehrotra's method.
        eta_theta: primal step of the paper schedule.
        eta_lambda: dual step of the paper schedule.
        record_history: keep per-iteration diagnostics.
        stop_when: ``(alpha, beta, u) -> bool``; ends the loop early as solved (phase I).
    """
    m = p.b.shape[0]
    s0 = p.b - p.A_start
    state = _State(p, 1.0, 0.0, np.zeros(m), s0, _initial_multipliers(p, s0, paper))
    history: list[dict[str, float]] = []
    for it in range(max_iter + 1):
        st = state
        if record_history:
            history.append({"iteration": it, "gap": st.gap, "dual_residual": st.dual_res, "min_slack": float(st.s.min())})
        dual_scale, gap_scale = 1.0 + st.x_scale, max(1.0, abs(st.fun_est))
        if st.dual_res <= tol * dual_scale and m * st.gap <= tol * gap_scale:
            return _outcome(st, "solved", it, f"converged in {it} iterations", history)
        if stop_when is not None and stop_when(st.alpha, st.beta, st.u):
            return _outcome(st, "solved", it, f"stopping rule met at iteration {it}", history)
        summary = f"gap {st.gap:.2e}, dual residual {st.dual_res:.2e}"
        if it == max_iter:
            msg = (f"ran the paper schedule's K={it} fixed-step iterations ({summary})" if paper
                   else f"reached max_iter={it} ({summary})")
            return _outcome(st, "iteration_limit", it, msg, history)
        near_optimal = (st.dual_res <= PRECISION_SLACK * tol * dual_scale
                        and m * st.gap <= PRECISION_SLACK * tol * gap_scale)
        schur = SchurSystem(p.M, st.s / st.lam)
        tau = max(FRACTION_TO_BOUNDARY, 1.0 - st.gap)
        if paper:
            step = st.direction(schur, PAPER_CENTERING * st.gap / st.s - st.lam)
            if step is not None:
                alpha_p = min(eta_theta, fraction_to_boundary(st.s, step.ds, tau))
                alpha_d = min(eta_lambda, fraction_to_boundary(st.lam, step.dlam, tau))
        else:
            found = _mehrotra(st, schur, tau)
            step, alpha_p = found if found is not None else (None, 0.0)
            alpha_d = alpha_p
        if step is None:
            return _numerical_stop(st, it, near_optimal, history)
        if not paper and alpha_p < STALL_STEP and near_optimal:
            return _outcome(st, "solved", it, f"stalled at the limit of numerical precision at iteration {it}, "
                            f"within {PRECISION_SLACK:g} x tol ({summary})", history)
        if record_history:
            history[-1].update(alpha_primal=alpha_p, alpha_dual=alpha_d)
        new = _State(p, st.alpha + alpha_p * step.d_alpha, st.beta + alpha_p * step.d_beta, st.u + alpha_p * step.du,
                     st.s + alpha_p * step.ds, st.lam + alpha_d * step.dlam)
        if not (math.isfinite(new.dual_res) and math.isfinite(new.gap) and np.isfinite(new.Ax).all()):
            return _numerical_stop(st, it, near_optimal, history)
        state = new
    raise AssertionError("unreachable")  # pragma: no cover


def _initial_multipliers(p: ReducedProblem, s0: np.ndarray, paper: bool) -> np.ndarray:
    """``lam_0``: ones for Mehrotra's method (it corrects any start within a few iterations).

    The paper schedule moves only ~10% of the way in its K = 10 fixed steps of 0.01, so its
    start matters and the paper does not give one: we start on the central path,
    ``lam_i = mu_0 / s_i``, with ``mu_0`` small against the objective's pull on the rows
    (``PAPER_INITIAL_FORCE`` times ``max |A z| * min s``), so that inactive rows barely push.
    """
    if not paper:
        return np.ones_like(s0)
    force = float(np.abs(p.Az).max()) if p.Az.size else 0.0
    mu0 = max(PAPER_INITIAL_FORCE * force * float(s0.min()), np.finfo(float).tiny)
    return mu0 / s0


def _mehrotra(st: _State, schur: SchurSystem, tau: float) -> tuple[_Direction, float] | None:
    """Predictor-corrector direction and a step keeping ``s_i lam_i >= gamma * mean``.

    Falls back to centred directions when the corrector's step is short (Mehrotra's
    second-order term misleads far from the central path; pure centring unjams iterates
    stuck at a boundary).
    """
    s, lam, gap, m = st.s, st.lam, st.gap, st.m
    dlam_aff = schur.solve(-s + st.rp - st.Ahrd)
    if dlam_aff is None:
        return None
    ds_aff = st.Ahrd - st.rp + st.p.M @ dlam_aff  # = -rp - A dx_aff
    alpha_aff = min(fraction_to_boundary(s, ds_aff, 1.0), fraction_to_boundary(lam, dlam_aff, 1.0))
    gap_aff = float((s + alpha_aff * ds_aff) @ (lam + alpha_aff * dlam_aff)) / m
    sigma = min(1.0, (gap_aff / gap) ** 3) if gap > 0 else 0.0
    comp_now = s * lam
    gamma = min(NEIGHBORHOOD_GAMMA, 0.5 * float(comp_now.min()) / max(float(comp_now.mean()), 1e-300))
    targets = (lambda: (sigma * gap - s * lam - ds_aff * dlam_aff) / s,  # Mehrotra corrector
               lambda: max(sigma, FALLBACK_CENTERING) * gap / s - lam,  # centred Newton
               lambda: gap / s - lam)  # pure centring
    best: tuple[_Direction, float] | None = None
    for target in targets:
        step = st.direction(schur, target())
        if step is None:
            return None
        alpha = min(fraction_to_boundary(s, step.ds, tau), fraction_to_boundary(lam, step.dlam, tau))
        while alpha > MIN_STEP:
            comp = (s + alpha * step.ds) * (lam + alpha * step.dlam)
            if float(comp.min()) >= gamma * float(comp.mean()):
                break
            alpha *= STEP_BACKTRACK
        if best is None or alpha > best[1]:
            best = (step, alpha)
        if alpha >= SHORT_STEP:
            break
    return best


def _outcome(st: _State, status: str, it: int, message: str, history: list) -> IterationOutcome:
    return IterationOutcome(st.alpha, st.beta, st.u, st.lam, status, it, message, history)


def _numerical_stop(st: _State, it: int, near_optimal: bool, history: list) -> IterationOutcome:
    """Outcome when the Newton system breaks down: solved-at-precision if nearly optimal."""
    if near_optimal:
        return _outcome(st, "solved", it, f"reached the limit of numerical precision at iteration {it} "
                        f"within {PRECISION_SLACK:g} x tol", history)
    return _outcome(st, "numerical_error", it, f"singular Newton system or non-finite step at iteration {it}", history)
