"""Speed and accuracy of CAPO's interior-point QP solver against SciPy and CVXPY.

Every CAPO policy update solves the QP of paper eq. 20 in the parameter step ``D``::

    min_D  1/2 ||D||^2 + eta g^T D    s.t.   P D + phi <= 0

i.e. ``H = I``, ``c = eta g``, ``A = P`` (one row per constraint, ``m`` rows) and
``b = -phi``, started from ``D = 0`` (the current parameters ``theta_n``). This module
times :class:`capo_rl.optim.InteriorPointSolver` on random problems of that shape,
``d`` parameters and ``m`` constraints, against

* ``slsqp``: :func:`scipy.optimize.minimize` SLSQP with analytic gradients (dense
  ``d x d`` quasi-Newton matrix: ``O(d^2)`` memory, ``O(d^3)`` time, so it is capped in ``d``),
* ``trust-constr``: SciPy's trust-region interior point, Hessian given as a
  :class:`~scipy.sparse.linalg.LinearOperator` (never a dense ``d x d`` matrix),
* ``cvxpy-clarabel`` and ``cvxpy-osqp``: CVXPY (``cp.sum_squares`` form) with the
  Clarabel interior-point and OSQP ADMM solvers; the full ``prob.solve()`` call is
  timed (what a user waits for) and the solver-only time is read from
  ``prob.solver_stats.solve_time``,

and the ``paper`` schedule of our solver (eq. 26, ``K = 10`` fixed steps), which is
not meant to reach the optimum: its gap is reported but it never sets the reference.

All solvers see the *same* problems: problem ``i`` of cell ``(d, m)`` comes from a
seeded :class:`numpy.random.Generator`; even ``i`` start infeasible at ``D = 0``
(some ``phi_j >= 0``, so phase I runs), odd ``i`` start strictly feasible
(``phi < 0``). A solver with fewer repeats solves the first problems only, and its
speed-up is taken against our median on those same problems. The reference optimum
of a problem is the lowest objective among solvers that report success with a
constraint violation of at most ``1e-6``; objective and violation are recomputed
here, in float64, from each solver's ``x``.

Outputs (``--out``): ``optimizer_bench.json`` (machine, configuration, per-cell and
per-solver timings, gaps, violations, skips, scaling exponents, target verdict),
``optimizer_bench.md`` (tables) and ``optimizer_scaling.png`` (time vs ``d``).

Run ``python -m capo_rl.benchmarks.speed.optimizer_bench --quick`` for a smoke run.

Examples:
    >>> from capo_rl.benchmarks.speed.optimizer_bench import make_capo_qp
    >>> qp = make_capo_qp(d=5, m=1, seed=0)
    >>> qp.c.shape, qp.A.shape, qp.b.shape, qp.infeasible_start
    ((5,), (1, 5), (1,), True)
    >>> bool((qp.b < 0).any())  # b = -phi with some phi_i >= 0: D = 0 violates a row
    True
    >>> qp.objective(qp.x0), qp.x0.shape
    (0.0, (5,))
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from capo_rl.benchmarks.plotting import pyplot, save_png
from capo_rl.optim import InteriorPointSolver

# ----------------------------------------------------------------------------- constants
DEFAULT_OUT = "runs/optimizer_bench"  # output directory of the CLI
DEFAULT_DIMS = (1_000, 10_000, 100_000, 1_000_000)  # d: number of policy parameters
LARGE_DIM = 10_000  # the exponent over d >= LARGE_DIM shows the asymptotic order (fixed costs fade)
DEFAULT_CONSTRAINTS = (1, 4, 16)  # m: number of constraints (rows of P)
QUICK_DIMS = (100, 1_000)  # --quick grid (smoke runs, seconds)
QUICK_CONSTRAINTS = (1, 4)
DEFAULT_REPEATS = 5  # problems (= timed solves) per cell for our solver and the fast solvers
SLOW_SOLVER_REPEATS = {"slsqp": 3, "trust-constr": 3}  # default repeat caps of the slow solvers
DEFAULT_SLSQP_MAX_DIM = 10_000  # SLSQP stores a dense d x d matrix: 0.8 GB at d=1e4, 80 GB at d=1e5
DEFAULT_SOLVE_BUDGET_S = 300.0  # skip a solver whose one solve is predicted to exceed this (seconds)
BEST_OF = 5  # each problem is timed up to this many times; the minimum counts (timeit practice)
BEST_OF_BUDGET_S = 1.0  # no further timing runs of a problem once this much was spent on it
DEFAULT_CELL_BUDGET_S = 60.0  # stop a solver's repeats in a cell once it spent this long (>= 1 solve)

ETA = 0.1  # eta_n, the step size multiplying the objective gradient g in c = eta g
PHI_SCALE = 0.5  # |phi_i| ~ PHI_SCALE * eta * sqrt(d) * |N(0,1)|: same order as P_i (-eta g), so
#                 roughly a third to a half of the rows are active at the optimum
INFEASIBLE_ROW_PROB = 0.5  # in an infeasible-start problem each row has phi_i >= 0 with this probability
#                            (at least one row always does)

OUR_TOL = 1e-10  # tolerance of our converged schedule
SLSQP_FTOL = 1e-12  # SLSQP's objective tolerance
SLSQP_MAXITER = 10_000  # SLSQP iteration cap ("large")
TRUST_CONSTR_OPTIONS = {  # trust-constr tolerances. Its gtol test ignores complementarity, so with the
    "gtol": 1e-12,  # default initial barrier (0.1) it stops at a barrier solution ~1e-6 off the
    "xtol": 1e-12,  # optimum; starting the barrier at 1e-4 and driving it to 1e-12 fixes that
    "barrier_tol": 1e-12,
    "initial_barrier_parameter": 1e-4,
    "maxiter": 100_000,
}
CLARABEL_OPTIONS = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "max_iter": 200}
OSQP_OPTIONS = {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 100_000, "polishing": True}

REFERENCE_MAX_VIOLATION = 1e-6  # a solve sets the reference optimum only if max(A x - b, 0) <= this
GAP_TOL = 1e-6  # "same optimum": relative objective gap |f - f_ref| / max(1, |f_ref|) below this
TARGET_DIM, TARGET_M = 10_000, 4  # the cell the speed targets are judged on
TARGET_SPEEDUP_SLSQP = 50.0  # ours must be at least this many times faster than SLSQP there ...
TARGET_SPEEDUP_CVXPY = 10.0  # ... and than cvxpy + Clarabel (full prob.solve() time)
CONTENDED_SHARE = 0.05  # other processes took more than this share of the CPUs: timings flagged as suspect
WARMUP_DIM, WARMUP_M = 50, 2  # size of the untimed warm-up solve of every solver (imports, JIT, caches)

OURS = "ours"
SLSQP = "slsqp"
CLARABEL = "cvxpy-clarabel"
SOLVER_ORDER = (OURS, "ours-paper", SLSQP, "trust-constr", CLARABEL, "cvxpy-osqp")
SOLVER_LABELS = {
    OURS: "ours (converged)",
    "ours-paper": "ours (paper, K=10)",
    SLSQP: "SciPy SLSQP",
    "trust-constr": "SciPy trust-constr",
    CLARABEL: "CVXPY + Clarabel",
    "cvxpy-osqp": "CVXPY + OSQP",
}


# ----------------------------------------------------------------------------- problems
@dataclass
class CapoQP:
    """One CAPO-shaped QP: ``min 1/2 ||x||^2 + c^T x  s.t.  A x <= b`` (paper eq. 20).

    Attributes:
        c: ``eta g``, shape ``(d,)``.
        A: ``P``, shape ``(m, d)``.
        b: ``-phi``, shape ``(m,)``.
        infeasible_start: whether ``x0 = 0`` violates some row (``phi_i >= 0``).
        index: position of the problem in its cell.
    """

    c: np.ndarray
    A: np.ndarray
    b: np.ndarray
    infeasible_start: bool
    index: int = 0

    @property
    def d(self) -> int:
        """Number of variables (policy parameters)."""
        return int(self.c.shape[0])

    @property
    def m(self) -> int:
        """Number of constraints."""
        return int(self.A.shape[0])

    @property
    def x0(self) -> np.ndarray:
        """The start ``D = 0`` (i.e. ``theta_n``) passed to every solver."""
        return np.zeros(self.d)

    def objective(self, x: np.ndarray) -> float:
        """``1/2 ||x||^2 + c^T x`` in float64."""
        return float(0.5 * (x @ x) + self.c @ x)

    def max_violation(self, x: np.ndarray) -> float:
        """``max(0, max_i (A x - b)_i)``."""
        return max(0.0, float((self.A @ x - self.b).max()))


def make_capo_qp(
    d: int,
    m: int,
    seed: int | np.random.Generator = 0,
    infeasible_start: bool = True,
    index: int = 0,
) -> CapoQP:
    """Draw a random CAPO QP: ``g, P ~ N(0, 1)``, ``c = eta g``, ``b = -phi``.

    Args:
        d: number of variables.
        m: number of constraints.
        seed: seed or generator of the draw.
        infeasible_start: if true, some ``phi_i >= 0`` (``x0 = 0`` infeasible, at least
            one row), else every ``phi_i < 0`` (``x0 = 0`` strictly feasible).
        index: stored in :attr:`CapoQP.index`.

    Returns:
        A :class:`CapoQP`. Random ``P`` with ``m <= d`` has full row rank, so the
        problem always has a strictly feasible point.
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    g = rng.standard_normal(d)
    P = rng.standard_normal((m, d))
    magnitude = PHI_SCALE * ETA * math.sqrt(d) * np.abs(rng.standard_normal(m))
    sign = -np.ones(m)
    if infeasible_start:
        violated = rng.random(m) < INFEASIBLE_ROW_PROB
        violated[rng.integers(m)] = True
        sign[violated] = 1.0
    phi = sign * magnitude
    return CapoQP(c=ETA * g, A=P, b=-phi, infeasible_start=infeasible_start, index=index)


def make_cell_problems(d: int, m: int, n: int, seed: int = 0) -> list[CapoQP]:
    """The ``n`` problems of cell ``(d, m)``: even indices start infeasible, odd feasible.

    Each problem has its own generator spawned from ``SeedSequence([seed, d, m])``,
    so a cell's problems do not depend on the rest of the grid.
    """
    children = np.random.SeedSequence([seed, d, m]).spawn(n)
    return [make_capo_qp(d, m, np.random.default_rng(s), infeasible_start=i % 2 == 0, index=i)
            for i, s in enumerate(children)]


# ----------------------------------------------------------------------------- solver adapters
@dataclass
class SolveOutcome:
    """What a solver adapter returns; objective and violation are recomputed from ``x``."""

    x: np.ndarray | None
    success: bool
    status: str
    nit: int | None = None
    solver_seconds: float | None = None  # time inside the numerical solver (cvxpy only)


Prepared = Callable[[], SolveOutcome]  # a ready-to-run solve; calling it is what gets timed


@dataclass
class SolverSpec:
    """A solver in the comparison.

    Attributes:
        name: key in the outputs.
        prepare: builds an untimed closure that solves one problem.
        repeats: most problems of a cell it solves.
        max_dim: skipped above this ``d`` (``None``: no cap).
        in_reference: whether its solves may set the reference optimum and count
            for the gap check.
        skip_reason: set when the solver cannot run at all (missing package).
    """

    name: str
    prepare: Callable[[CapoQP], Prepared]
    repeats: int
    max_dim: int | None = None
    in_reference: bool = True
    skip_reason: str | None = None


def _prepare_ours(schedule: str) -> Callable[[CapoQP], Prepared]:
    solver = InteriorPointSolver(tol=OUR_TOL, schedule=schedule)

    def prepare(qp: CapoQP) -> Prepared:
        def solve() -> SolveOutcome:
            # torch.from_numpy is zero-copy; it is timed to keep the comparison strict
            c, A, b, x0 = (torch.from_numpy(a) for a in (qp.c, qp.A, qp.b, qp.x0))
            res = solver.solve_qp(1.0, c, A, b, x0=x0)
            return SolveOutcome(res.x.numpy(), res.success, res.status.name, res.nit + res.phase1_nit)

        return solve

    return prepare


def _prepare_slsqp(qp: CapoQP) -> Prepared:
    from scipy.optimize import minimize

    constraint = {"type": "ineq", "fun": lambda x: qp.b - qp.A @ x, "jac": lambda x: -qp.A}

    def solve() -> SolveOutcome:
        res = minimize(qp.objective, qp.x0, jac=lambda x: x + qp.c, method="SLSQP", constraints=[constraint],
                       options={"ftol": SLSQP_FTOL, "maxiter": SLSQP_MAXITER})
        return SolveOutcome(res.x, bool(res.success), f"{res.status}: {res.message}", int(res.nit))

    return solve


def _prepare_trust_constr(qp: CapoQP) -> Prepared:
    from scipy.optimize import LinearConstraint, minimize
    from scipy.sparse.linalg import LinearOperator

    identity = LinearOperator((qp.d, qp.d), matvec=lambda v: v, rmatvec=lambda v: v, dtype=np.float64)
    constraint = LinearConstraint(qp.A, -np.inf, qp.b)

    def solve() -> SolveOutcome:
        res = minimize(qp.objective, qp.x0, jac=lambda x: x + qp.c, hess=lambda x: identity, method="trust-constr",
                       constraints=[constraint], options=dict(TRUST_CONSTR_OPTIONS))
        return SolveOutcome(res.x, bool(res.success), f"{res.status}: {res.message}", int(res.nit))

    return solve


def _prepare_cvxpy(solver: str, options: dict[str, Any]) -> Callable[[CapoQP], Prepared]:
    def prepare(qp: CapoQP) -> Prepared:
        import cvxpy as cp

        # a fresh Problem per solve: CAPO solves a new QP every update, so no cached canonicalization
        x = cp.Variable(qp.d)
        prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(x) + qp.c @ x), [qp.A @ x <= qp.b])

        def solve() -> SolveOutcome:
            prob.solve(solver=solver, **options)
            stats = prob.solver_stats
            return SolveOutcome(None if x.value is None else np.asarray(x.value, dtype=np.float64),
                                prob.status == cp.OPTIMAL, str(prob.status),
                                None if stats is None else stats.num_iters,
                                None if stats is None else stats.solve_time)

        return solve

    return prepare


def _missing(module: str) -> str | None:
    """``None`` if ``module`` imports, else a skip reason."""
    try:
        __import__(module)
    except ImportError as err:
        return f"{module} is not installed ({err}); pip install 'capo-rl[bench]'"
    return None


def default_solvers(
    repeats: int = DEFAULT_REPEATS,
    solver_repeats: dict[str, int] | None = None,
    slsqp_max_dim: int | None = DEFAULT_SLSQP_MAX_DIM,
) -> list[SolverSpec]:
    """The compared solvers, in :data:`SOLVER_ORDER`.

    Args:
        repeats: problems per cell (the repeat count of every solver without an override).
        solver_repeats: per-solver repeat counts, overriding :data:`SLOW_SOLVER_REPEATS`;
            each is capped at ``repeats``.
        slsqp_max_dim: SLSQP is skipped where ``d`` exceeds this (``None``: never).
    """
    caps = {**SLOW_SOLVER_REPEATS, **(solver_repeats or {})}
    unknown = set(caps) - set(SOLVER_ORDER)
    if unknown:
        raise ValueError(f"unknown solver(s) {sorted(unknown)}; choose from {SOLVER_ORDER}")
    scipy_missing, cvxpy_missing = _missing("scipy"), _missing("cvxpy")

    def spec(name: str, prepare: Callable[[CapoQP], Prepared], **kw: Any) -> SolverSpec:
        return SolverSpec(name, prepare, max(1, min(repeats, caps.get(name, repeats))), **kw)

    return [
        spec(OURS, _prepare_ours("converged")),
        spec("ours-paper", _prepare_ours("paper"), in_reference=False),
        spec(SLSQP, _prepare_slsqp, max_dim=slsqp_max_dim, skip_reason=scipy_missing),
        spec("trust-constr", _prepare_trust_constr, skip_reason=scipy_missing),
        spec(CLARABEL, _prepare_cvxpy("CLARABEL", CLARABEL_OPTIONS), skip_reason=cvxpy_missing),
        spec("cvxpy-osqp", _prepare_cvxpy("OSQP", OSQP_OPTIONS), skip_reason=cvxpy_missing),
    ]


# ----------------------------------------------------------------------------- timing
@dataclass
class TimedSolve:
    """One timed solve of one problem."""

    index: int
    seconds: float
    solver_seconds: float | None
    fun: float
    max_violation: float
    success: bool
    status: str
    nit: int | None
    gap: float = float("nan")  # filled in once the reference optimum is known


def time_solve(prepare: Callable[[CapoQP], Prepared], qp: CapoQP) -> TimedSolve:
    """Build a solve (untimed), run it under ``time.perf_counter`` and score its ``x``.

    This is the one timing helper every solver goes through: each problem is solved up to
    ``BEST_OF`` times (fewer once ``BEST_OF_BUDGET_S`` is spent) and the fastest run counts.
    A raised exception is recorded as a failed solve, not propagated.
    """
    seconds, spent = math.inf, 0.0
    for _ in range(BEST_OF):  # timeit practice: the minimum is the least noisy estimate
        run = prepare(qp)  # untimed, and fresh per run: no solver may reuse a cached setup
        start = time.perf_counter()
        try:
            out = run()
        except Exception as err:  # a crashing solver is a result, not a benchmark failure
            out = SolveOutcome(None, False, f"raised {type(err).__name__}: {err}")
        elapsed = time.perf_counter() - start
        seconds, spent = min(seconds, elapsed), spent + elapsed
        if spent > BEST_OF_BUDGET_S or out.x is None:
            break
    finite = out.x is not None and bool(np.isfinite(out.x).all())
    fun = qp.objective(out.x) if finite else float("nan")
    viol = qp.max_violation(out.x) if finite else float("nan")
    return TimedSolve(qp.index, seconds, out.solver_seconds, fun, viol, out.success and finite, out.status, out.nit)


@dataclass
class SolverCell:
    """All solves of one solver in one ``(d, m)`` cell, or why there are none."""

    solves: list[TimedSolve] = field(default_factory=list)
    skip_reason: str | None = None
    note: str | None = None  # e.g. repeats cut short by the cell budget


def run_solver_cell(spec: SolverSpec, problems: Sequence[CapoQP], cell_budget_s: float) -> SolverCell:
    """Time ``spec`` on the first ``spec.repeats`` problems, stopping early past ``cell_budget_s``."""
    cell = SolverCell()
    for qp in problems[: spec.repeats]:
        if cell.solves and sum(s.seconds for s in cell.solves) > cell_budget_s:
            cell.note = (f"stopped after {len(cell.solves)} of {spec.repeats} repeats: "
                         f"cell budget {cell_budget_s:g} s spent")
            break
        cell.solves.append(time_solve(spec.prepare, qp))
    return cell


# ----------------------------------------------------------------------------- analysis
def relative_gap(f: float, f_ref: float) -> float:
    """``|f - f_ref| / max(1, |f_ref|)`` (NaN if either is NaN)."""
    return abs(f - f_ref) / max(1.0, abs(f_ref))


def fit_scaling_exponent(dims: Sequence[float], seconds: Sequence[float]) -> float:
    """Least-squares slope of ``log(seconds)`` against ``log(d)``; NaN with fewer than two points.

    >>> round(fit_scaling_exponent([10, 100, 1000], [1.0, 10.0, 100.0]), 6)
    1.0
    """
    pts = [(math.log(d), math.log(t)) for d, t in zip(dims, seconds, strict=True)
           if d > 0 and t is not None and t > 0 and math.isfinite(t)]
    if len({p[0] for p in pts}) < 2:
        return float("nan")
    x, y = np.array(pts).T
    return float(np.polyfit(x, y, 1)[0])


def _median(values: Sequence[float | None]) -> float:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return statistics.median(vals) if vals else float("nan")


def _nanmax(values: Sequence[float]) -> float:
    vals = [v for v in values if math.isfinite(v)]
    return max(vals) if vals else float("nan")


def _ratio(num: float, den: float) -> float:
    return num / den if math.isfinite(num) and math.isfinite(den) and den > 0 else float("nan")


def summarize_cell(d: int, m: int, problems: Sequence[CapoQP], cells: dict[str, SolverCell],
                   specs: Sequence[SolverSpec]) -> dict[str, Any]:
    """Reference optima, gaps and speed-ups of one ``(d, m)`` cell, as a JSON-ready dict."""
    ref_names = {s.name for s in specs if s.in_reference}
    refs: dict[int, tuple[float, str]] = {}
    for name, cell in cells.items():
        for s in cell.solves:
            ok = name in ref_names and s.success and s.max_violation <= REFERENCE_MAX_VIOLATION
            if ok and (s.index not in refs or s.fun < refs[s.index][0]):
                refs[s.index] = (s.fun, name)
    for cell in cells.values():
        for s in cell.solves:
            s.gap = relative_gap(s.fun, refs[s.index][0]) if s.index in refs else float("nan")

    ours_by_index = {s.index: s.seconds for s in cells[OURS].solves} if OURS in cells else {}
    solvers: dict[str, Any] = {}
    for spec in specs:
        cell = cells[spec.name]
        if cell.skip_reason:
            solvers[spec.name] = {"status": "skipped", "skip_reason": cell.skip_reason}
            continue
        idx = [s.index for s in cell.solves]
        times = [s.seconds for s in cell.solves]
        solver_times = [s.solver_seconds for s in cell.solves]
        ours_same = _median([ours_by_index.get(i) for i in idx])
        entry = {
            "status": "ran",
            "problems": idx,
            "times_s": times,
            "median_s": _median(times),
            "solver_times_s": solver_times if any(t is not None for t in solver_times) else None,
            "median_solver_s": _median(solver_times),
            "ours_median_same_problems_s": ours_same,
            "speedup_vs_ours": _ratio(_median(times), ours_same),
            "speedup_solver_only_vs_ours": _ratio(_median(solver_times), ours_same),
            "max_objective_gap": _nanmax([s.gap for s in cell.solves]),
            "max_violation": _nanmax([s.max_violation for s in cell.solves]),
            "all_success": all(s.success for s in cell.solves),
            "solve_status": [s.status for s in cell.solves],
            "nit": [s.nit for s in cell.solves],
            "objectives": [s.fun for s in cell.solves],
            "gaps": [s.gap for s in cell.solves],
            "in_reference": spec.in_reference,
            "note": cell.note,
        }
        solvers[spec.name] = entry
    return {
        "d": d,
        "m": m,
        "problems": [{"index": qp.index, "infeasible_start": qp.infeasible_start,
                      "f_ref": refs.get(qp.index, (float("nan"), None))[0],
                      "ref_solver": refs.get(qp.index, (None, None))[1]} for qp in problems],
        "solvers": solvers,
    }


def scaling_exponents(cells: Sequence[dict[str, Any]], min_dim: int = 0) -> dict[str, dict[str, float]]:
    """Per solver and ``m``: the fitted exponent ``p`` of ``median time ~ d^p`` over cells with ``d >= min_dim``.

    Over the whole grid a fixed per-iteration cost (Python and small ``m x m`` solves) pulls
    ``p`` below 1; from ``LARGE_DIM`` on, the ``O(d m)`` work dominates and ``p`` shows the
    asymptotic order.
    """
    out: dict[str, dict[str, float]] = {}
    for name in SOLVER_ORDER:
        for m in sorted({c["m"] for c in cells}):
            pts = [(c["d"], c["solvers"][name]["median_s"]) for c in cells
                   if c["m"] == m and c["d"] >= min_dim and c["solvers"].get(name, {}).get("status") == "ran"]
            if pts:
                out.setdefault(name, {})[str(m)] = fit_scaling_exponent(*zip(*pts, strict=True))
    return out


def judge_targets(cells: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Whether ours is >= 50x faster than SLSQP and >= 10x than cvxpy+Clarabel at ``(1e4, 4)``
    with the same optimum (every problem within :data:`GAP_TOL` of the reference)."""
    verdict: dict[str, Any] = {"d": TARGET_DIM, "m": TARGET_M, "speedup_slsqp_required": TARGET_SPEEDUP_SLSQP,
                               "speedup_cvxpy_required": TARGET_SPEEDUP_CVXPY, "gap_tol": GAP_TOL}
    cell = next((c for c in cells if c["d"] == TARGET_DIM and c["m"] == TARGET_M), None)
    if cell is None:
        verdict.update(met=False, evaluated=False,
                       message=f"target NOT met: not evaluated (cell d={TARGET_DIM}, m={TARGET_M} not in the grid)")
        return verdict
    problems: list[str] = []
    s = cell["solvers"]
    for name, need in ((SLSQP, TARGET_SPEEDUP_SLSQP), (CLARABEL, TARGET_SPEEDUP_CVXPY)):
        entry = s.get(name, {})
        if entry.get("status") != "ran":
            problems.append(f"{name} did not run ({entry.get('skip_reason')})")
            continue
        speed = entry["speedup_vs_ours"]
        verdict[f"speedup_vs_{name}"] = speed
        if not speed >= need:
            problems.append(f"only {speed:.1f}x faster than {name} (need {need:g}x)")
    for name in (OURS, SLSQP, CLARABEL):
        entry = s.get(name, {})
        if entry.get("status") != "ran":
            continue
        gap = entry["max_objective_gap"]
        if not entry["all_success"]:
            problems.append(f"{name} reported failure: {entry['solve_status']}")
        if not gap <= GAP_TOL:
            problems.append(f"{name} objective gap {gap:.2e} > {GAP_TOL:g}")
    verdict.update(evaluated=True, met=not problems,
                   message="target met" if not problems else "target NOT met: " + "; ".join(problems))
    return verdict


# ----------------------------------------------------------------------------- running
def _loadavg() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (``None`` where the OS has none)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def _machine_busy_seconds() -> float | None:
    """CPU-seconds all processes on the machine spent busy so far (``/proc/stat``; ``None`` off Linux)."""
    try:
        with open("/proc/stat") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    user, nice, system, _idle, _iowait, irq, softirq, steal = (fields + [0] * 8)[:8]
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def machine_info(threads: int) -> dict[str, Any]:
    """Versions, thread counts, load and the date, for the JSON header."""
    info: dict[str, Any] = {
        "loadavg_start": _loadavg(),  # other work on the machine skews timings: check this first
        "date_utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "cpus_available": _available_cpus(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "torch_threads_requested": threads,
        "torch_parallel_backend": "OpenMP" if torch.backends.openmp.is_available() else "native",
        "numpy": np.__version__,
        "env": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                "OMP_WAIT_POLICY")},
    }
    from capo_rl.optim import interior_point

    # the solver under test, byte for byte (it changes while the project is developed)
    info["interior_point_sha256"] = hashlib.sha256(Path(interior_point.__file__).read_bytes()).hexdigest()
    for mod in ("scipy", "cvxpy", "clarabel", "osqp", "matplotlib"):
        try:
            info[mod] = __import__(mod).__version__
        except (ImportError, AttributeError):
            info[mod] = None
    return info


def _available_cpus() -> int:
    """CPUs this process may run on (affinity-aware where the OS supports it)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def _predicted_skip(spec: SolverSpec, d: int, m: int, last: dict[tuple[str, int], tuple[int, float]],
                    solve_budget_s: float) -> str | None:
    """Why ``spec`` is not run at ``(d, m)``, or ``None``."""
    if spec.skip_reason:
        return spec.skip_reason
    if spec.max_dim is not None and d > spec.max_dim:
        return f"d={d} exceeds the cap {spec.max_dim} (dense d x d quasi-Newton matrix: {8 * d * d / 1e9:.0f} GB)"
    prev = last.get((spec.name, m))
    if prev is not None:
        d_prev, t_prev = prev
        predicted = t_prev * d / d_prev  # every solver here is at least linear in d: a lower bound
        if predicted > solve_budget_s:
            return (f"predicted >= {predicted:.0f} s per solve ({t_prev:.1f} s at d={d_prev}, at least linear "
                    f"in d) > budget {solve_budget_s:g} s")
    return None


def run_benchmark(
    out: str | Path = DEFAULT_OUT,
    dims: Sequence[int] = DEFAULT_DIMS,
    constraints: Sequence[int] = DEFAULT_CONSTRAINTS,
    repeats: int = DEFAULT_REPEATS,
    seed: int = 0,
    slsqp_max_dim: int | None = DEFAULT_SLSQP_MAX_DIM,
    solver_repeats: dict[str, int] | None = None,
    solve_budget_s: float = DEFAULT_SOLVE_BUDGET_S,
    cell_budget_s: float = DEFAULT_CELL_BUDGET_S,
    threads: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the grid, write the JSON, Markdown and PNG outputs into ``out``, return the report.

    Args:
        out: output directory (created).
        dims: values of ``d``.
        constraints: values of ``m``.
        repeats: problems per cell; our solver solves all of them.
        seed: base seed of the problems.
        slsqp_max_dim: SLSQP is skipped above this ``d``.
        solver_repeats: per-solver repeat caps (default :data:`SLOW_SOLVER_REPEATS`).
        solve_budget_s: a solver predicted to need more than this per solve is skipped.
        cell_budget_s: a solver's remaining repeats in a cell are dropped once it spent this long.
        threads: ``torch.set_num_threads`` (default: all available CPUs).
        progress: show a tqdm bar over the cells.

    Returns:
        The report written to ``optimizer_bench.json`` (before NaN -> null).
    """
    if repeats < 1:
        raise ValueError(f"repeats={repeats} must be >= 1")
    threads = threads or _available_cpus()
    torch.set_num_threads(threads)
    specs = default_solvers(repeats, solver_repeats, slsqp_max_dim)
    wall_start, cpu_start, busy_start = time.perf_counter(), time.process_time(), _machine_busy_seconds()
    machine = machine_info(threads)

    warm = make_cell_problems(WARMUP_DIM, WARMUP_M, 1, seed)[0]
    for spec in specs:
        if not spec.skip_reason:
            time_solve(spec.prepare, warm)

    grid = [(d, m) for d in sorted(dims) for m in sorted(constraints)]
    last: dict[tuple[str, int], tuple[int, float]] = {}
    cells: list[dict[str, Any]] = []
    bar = tqdm(grid, desc="optimizer bench", unit="cell", disable=not progress)
    for d, m in bar:
        problems = make_cell_problems(d, m, repeats, seed)
        results: dict[str, SolverCell] = {}
        for spec in specs:
            bar.set_postfix_str(f"d={d} m={m} {spec.name}")
            reason = _predicted_skip(spec, d, m, last, solve_budget_s)
            if reason:
                results[spec.name] = SolverCell(skip_reason=reason)
                continue
            results[spec.name] = run_solver_cell(spec, problems, cell_budget_s)
            last[(spec.name, m)] = (d, _median([s.seconds for s in results[spec.name].solves]))
        cells.append(summarize_cell(d, m, problems, results, specs))

    report = {
        "benchmark": "capo_rl.benchmarks.speed.optimizer_bench",
        "problem": "min 1/2 ||x||^2 + eta g^T x  s.t.  P x <= -phi  (paper eq. 20), x0 = 0",
        "machine": machine,
        "config": {
            "dims": sorted(dims), "constraints": sorted(constraints), "repeats": repeats, "seed": seed,
            "solver_repeats": {s.name: s.repeats for s in specs}, "slsqp_max_dim": slsqp_max_dim,
            "solve_budget_s": solve_budget_s, "cell_budget_s": cell_budget_s, "eta": ETA, "phi_scale": PHI_SCALE,
            "our_tol": OUR_TOL, "slsqp": {"ftol": SLSQP_FTOL, "maxiter": SLSQP_MAXITER},
            "trust_constr": TRUST_CONSTR_OPTIONS, "clarabel": CLARABEL_OPTIONS, "osqp": OSQP_OPTIONS,
            "reference_max_violation": REFERENCE_MAX_VIOLATION, "gap_tol": GAP_TOL,
        },
        "cells": cells,
        "scaling_exponents": scaling_exponents(cells),
        "scaling_exponents_large_d": scaling_exponents(cells, min_dim=LARGE_DIM),
        "targets": judge_targets(cells),
    }
    report["machine"]["loadavg_end"] = _loadavg()
    report["wall_seconds"] = time.perf_counter() - wall_start
    busy_end = _machine_busy_seconds()
    if busy_start is not None and busy_end is not None:
        # CPU time other processes took while we ran: anything but ~0 means contended timings
        foreign = max(0.0, busy_end - busy_start - (time.process_time() - cpu_start))
        report["machine"]["foreign_cpu_seconds"] = foreign
        report["machine"]["foreign_cpu_share"] = foreign / (report["wall_seconds"] * _available_cpus())
        report["machine"]["timings_contended"] = report["machine"]["foreign_cpu_share"] > CONTENDED_SHARE
    write_outputs(report, out)
    return report


# ----------------------------------------------------------------------------- outputs
def _jsonable(obj: Any) -> Any:
    """Replace NaN/inf by ``None`` (strict JSON) recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    return obj


def _fmt_share(share: float | None) -> str:
    return "an unknown share" if share is None or not math.isfinite(share) else f"{100 * share:.1f}%"


def _fmt_ms(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "-"
    ms = 1e3 * seconds
    return f"{ms:.3g}" if ms < 1000 else f"{ms:,.0f}"


def _fmt_x(ratio: float | None) -> str:
    return "-" if ratio is None or not math.isfinite(ratio) else f"{ratio:,.1f}x"


def _fmt_e(value: float | None) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.1e}"


def _cell_rows(cells: list[dict[str, Any]], names: list[str], solver_text: Callable[[str, dict[str, Any]], str],
               extra: Callable[[dict[str, Any]], list[str]] | None = None) -> list[str]:
    """Markdown rows of a per-cell table: ``d``, ``m``, then per solver in ``names`` ``solver_text(name, entry)``
    (``skipped`` where it did not run), then the columns ``extra(cell)`` adds.

    >>> cell = {"d": 1000, "m": 2, "solvers": {"a": {"status": "ran", "x": 1}, "b": {"status": "skipped"}}}
    >>> _cell_rows([cell], ["a", "b"], lambda n, e: str(e["x"]), lambda c: ["-"])
    ['| 1,000 | 2 | 1 | skipped | - |']
    """
    rows = []
    for c in cells:
        row = [f"{c['d']:,}", str(c["m"])]
        row += ["skipped" if c["solvers"][n]["status"] == "skipped" else solver_text(n, c["solvers"][n]) for n in names]
        row += extra(c) if extra is not None else []
        rows.append("| " + " | ".join(row) + " |")
    return rows


def _exponent_table(exponents: dict[str, dict[str, float | None]], constraints: Sequence[int]) -> list[str]:
    """A Markdown table of scaling exponents: a row per solver, a column per ``m`` (``-`` where not fitted)."""
    lines = ["| solver | " + " | ".join(f"m={m}" for m in constraints) + " |", "|---|" + "---:|" * len(constraints)]
    for n, per_m in exponents.items():
        vals = [per_m.get(str(m)) for m in constraints]
        lines.append(f"| {SOLVER_LABELS[n]} | " + " | ".join("-" if v is None or not math.isfinite(v)
                                                           else f"{v:.2f}" for v in vals) + " |")
    return lines


def markdown_report(report: dict[str, Any]) -> str:
    """The ``optimizer_bench.md`` text: timing and accuracy tables, exponents, verdict, skips."""
    mach, cells = report["machine"], report["cells"]
    names = [n for n in SOLVER_ORDER if any(n in c["solvers"] for c in cells)]
    lines = [
        "# Optimizer benchmark: CAPO QP (paper eq. 20)",
        "",
        f"`{report['problem']}`; {report['config']['repeats']} problems per cell (even: infeasible at x0 = 0).",
        f"{mach['date_utc']}, torch {mach['torch']} with {mach['torch_threads']} threads, "
        f"{mach['cpus_available']} CPUs available ({mach['cpu_count']} total), {mach['processor']}. "
        f"Load average (1/5/15 min) at start {mach.get('loadavg_start')}; other processes used "
        f"{_fmt_share(mach.get('foreign_cpu_share'))} of the CPUs during the run "
        "(anything above a few percent makes the timings suspect, multi-threaded ones most).",
        "",
        "## Median solve time (ms)",
        "",
        "Speed-up = median of the other solver / our median on the same problems. "
        "Clarabel's solver-only time (without CVXPY's canonicalization) in parentheses.",
        "",
        "| d | m | " + " | ".join(SOLVER_LABELS[n] for n in names) + " | ours vs SLSQP | ours vs Clarabel |",
        "|---:|---:|" + "---:|" * (len(names) + 2),
    ]
    repeats = report["config"]["repeats"]

    def timing(n: str, e: dict[str, Any]) -> str:
        txt = _fmt_ms(e["median_s"])
        if n == CLARABEL and e.get("median_solver_s") is not None:
            txt += f" ({_fmt_ms(e['median_solver_s'])})"
        return txt + (f" [n={len(e['times_s'])}]" if len(e["times_s"]) < repeats else "")

    def speedups(c: dict[str, Any]) -> list[str]:
        out = []
        for n in (SLSQP, CLARABEL):
            e = c["solvers"].get(n, {})
            txt = _fmt_x(e.get("speedup_vs_ours")) if e.get("status") == "ran" else "-"
            if n == CLARABEL and e.get("status") == "ran":
                txt += f" ({_fmt_x(e.get('speedup_solver_only_vs_ours'))})"
            out.append(txt)
        return out

    def accuracy(n: str, e: dict[str, Any]) -> str:
        flag = "" if e["all_success"] else " !"
        return f"{_fmt_e(e['max_objective_gap'])} / {_fmt_e(e['max_violation'])}{flag}"

    lines += _cell_rows(cells, names, timing, speedups)
    skips = [f"- d={c['d']:,}, m={c['m']}, {n}: {e['skip_reason'] if e['status'] == 'skipped' else e['note']}"
             for c in cells for n in names for e in (c["solvers"][n],) if e["status"] == "skipped" or e.get("note")]
    lines += [
        "",
        "## Accuracy",
        "",
        "Max relative objective gap |f - f_ref| / max(1, |f_ref|) / max constraint violation over the cell's "
        f"problems; f_ref = lowest objective among successful solves with violation <= {REFERENCE_MAX_VIOLATION:g} "
        "(the paper schedule never sets it). `!` marks a reported failure.",
        "",
        "| d | m | " + " | ".join(SOLVER_LABELS[n] for n in names) + " |",
        "|---:|---:|" + "---:|" * len(names),
    ]
    lines += _cell_rows(cells, names, accuracy)
    constraints = report["config"]["constraints"]
    lines += ["", "## Scaling exponent p of median time ~ d^p (least squares on log-log)", "",
              *_exponent_table(report["scaling_exponents"], constraints),
              "", f"Over d >= {LARGE_DIM:,} only (where the O(d m) work, not the fixed per-iteration cost, dominates):",
              "", *_exponent_table(report["scaling_exponents_large_d"], constraints)]
    t = report["targets"]
    lines += ["", "## Targets", "",
              f"At d={t['d']:,}, m={t['m']}: >= {t['speedup_slsqp_required']:g}x faster than SLSQP and >= "
              f"{t['speedup_cvxpy_required']:g}x faster than CVXPY + Clarabel (full `prob.solve()`), same optimum "
              f"to {t['gap_tol']:g}.", "", f"**{t['message']}**", ""]
    if mach.get("timings_contended"):
        lines += [f"**Warning: other processes used {_fmt_share(mach['foreign_cpu_share'])} of the CPUs during "
                  "this run; the timings (and so the verdict) are not trustworthy. Re-run on an idle machine.**", ""]
    if skips:
        lines += ["## Skips and shortened cells", "", *skips, ""]
    lines += [f"Total benchmark wall time: {report['wall_seconds']:.0f} s.", ""]
    return "\n".join(lines)


def plot_scaling(report: dict[str, Any], path: str | Path) -> None:
    """Log-log median solve time vs ``d``, one panel per ``m``, one line per solver."""
    plt = pyplot()
    ms = report["config"]["constraints"]
    fig, axes = plt.subplots(1, len(ms), figsize=(4.5 * len(ms), 4), sharey=True, squeeze=False)
    for ax, m in zip(axes[0], ms, strict=True):
        cells = [c for c in report["cells"] if c["m"] == m]
        for n in SOLVER_ORDER:
            pts = [(c["d"], c["solvers"][n]["median_s"]) for c in cells
                   if c["solvers"].get(n, {}).get("status") == "ran" and c["solvers"][n]["median_s"] is not None
                   and math.isfinite(c["solvers"][n]["median_s"])]
            if pts:
                ax.plot(*zip(*pts, strict=True), marker="o", label=SOLVER_LABELS[n],
                        linestyle="--" if n == "ours-paper" else "-")
        ax.set(xscale="log", yscale="log", xlabel="d (parameters)", title=f"m = {m} constraints")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("median solve time (s)")
    axes[0][-1].legend(fontsize=8)
    save_png(fig, path, "CAPO QP (paper eq. 20): solve time vs dimension", dpi=120)


def write_outputs(report: dict[str, Any], out: str | Path) -> dict[str, Path]:
    """Write ``optimizer_bench.json``, ``optimizer_bench.md`` and ``optimizer_scaling.png`` into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "optimizer_bench.json", "md": out / "optimizer_bench.md",
             "png": out / "optimizer_scaling.png"}
    paths["json"].write_text(json.dumps(_jsonable(report), indent=2, allow_nan=False) + "\n")
    paths["md"].write_text(markdown_report(report))
    plot_scaling(report, paths["png"])
    return paths


# ----------------------------------------------------------------------------- CLI
def _solver_repeats_arg(text: str) -> tuple[str, int]:
    name, _, count = text.partition("=")
    if name not in SOLVER_ORDER or not count.isdigit() or int(count) < 1:
        raise argparse.ArgumentTypeError(f"expected NAME=N with NAME in {SOLVER_ORDER} and N >= 1, got {text!r}")
    return name, int(count)


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = argparse.ArgumentParser(prog="python -m capo_rl.benchmarks.speed.optimizer_bench",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=DEFAULT_OUT, help="output directory (default: %(default)s)")
    p.add_argument("--dims", type=int, nargs="+", default=None, help=f"values of d (default: {DEFAULT_DIMS})")
    p.add_argument("--constraints", type=int, nargs="+", default=None,
                   help=f"values of m (default: {DEFAULT_CONSTRAINTS})")
    p.add_argument("--repeats", type=int, default=DEFAULT_REPEATS, help="problems per cell (default: %(default)s)")
    p.add_argument("--solver-repeats", type=_solver_repeats_arg, nargs="+", default=[], metavar="NAME=N",
                   help=f"per-solver repeat caps (default: {SLOW_SOLVER_REPEATS})")
    p.add_argument("--seed", type=int, default=0, help="base seed (default: %(default)s)")
    p.add_argument("--slsqp-max-dim", type=int, default=DEFAULT_SLSQP_MAX_DIM,
                   help="skip SLSQP above this d (default: %(default)s)")
    p.add_argument("--solve-budget", type=float, default=DEFAULT_SOLVE_BUDGET_S,
                   help="skip a solver predicted to need more seconds per solve (default: %(default)s)")
    p.add_argument("--cell-budget", type=float, default=DEFAULT_CELL_BUDGET_S,
                   help="seconds per solver and cell after which repeats stop (default: %(default)s)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: all available CPUs)")
    p.add_argument("--quick", action="store_true",
                   help=f"small smoke grid: d in {QUICK_DIMS}, m in {QUICK_CONSTRAINTS}")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point: run, write the outputs and print the Markdown report; returns 0."""
    args = build_parser().parse_args(argv)
    dims = args.dims or (QUICK_DIMS if args.quick else DEFAULT_DIMS)
    constraints = args.constraints or (QUICK_CONSTRAINTS if args.quick else DEFAULT_CONSTRAINTS)
    report = run_benchmark(out=args.out, dims=dims, constraints=constraints, repeats=args.repeats, seed=args.seed,
                           slsqp_max_dim=args.slsqp_max_dim, solver_repeats=dict(args.solver_repeats),
                           solve_budget_s=args.solve_budget, cell_budget_s=args.cell_budget, threads=args.threads,
                           progress=not args.no_progress)
    print(markdown_report(report))
    print(f"wrote {Path(args.out) / 'optimizer_bench.json'}, optimizer_bench.md, optimizer_scaling.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
