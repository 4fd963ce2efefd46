"""CAPO (paper Algorithm 1) as a TorchRL loss module.

It reads a batch laid out ``[I, T]`` (``I`` trajectories, TorchRL's ``split_trajectories``
layout with the ``("collector", "mask")`` of valid steps; a batch without it counts every step).
``forward`` only computes (score-function surrogates and detached diagnostics); the update is
the explicit :meth:`CAPOLoss.step`, which changes the actor's parameters and returns the
update's diagnostics. The paper's "vanilla RL" baseline is :class:`capo_rl.objectives.pg.PGLoss`.

Beyond Algorithm 1 (each an argument, the paper's choice the default): the inner iteration starts at
the largest strictly feasible fraction of the free step (:func:`inner_start`), every step is checked
against the measured KL (:meth:`CAPOLoss._within_kl`), eq. 20 is solved in the span of ``g`` and the
``p_i`` (:func:`solve_in_span`), ``action_bound`` adds smooth pathwise rows
(:mod:`capo_rl.objectives.action_bound`), and ``metric="fisher"`` uses the KL's quadratic model in
eq. 20 (:func:`fisher_basis`).

Sign convention (README, "Notation"): the paper minimizes ``J = E[sum gamma^t (1 - P_c)]``; we
read ``("next", "reward") = P_c``, so ``g = grad J = -grad J_reward``.

Examples:
    A one-step "press" bandit: reward ``-(a - 2)^2``, cost ``a``, limit ``1``.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> from capo_rl.objectives import CAPOLoss
    >>> from capo_rl.modules import GaussianPolicy
    >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
    <torch._C.Generator object at ...>
    >>> policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=(), init_mean=0.5, init_std=0.3, learn_std=False)
    >>> loss = CAPOLoss(policy, cost_limit=1.0, delta=0.05, schedule="converged")
    >>> for _ in range(40):
    ...     td = TensorDict({"observation": torch.ones(256, 1, 1)}, batch_size=[256, 1])
    ...     td = policy(td)
    ...     a = td["action"]
    ...     td["next"] = TensorDict({"reward": -(a - 2) ** 2, "cost": a}, batch_size=[256, 1])
    ...     info = loss.step(td)
    >>> abs(policy.mean_of(torch.ones(1, 1)).item() - 1.0) < 0.05  # the constrained optimum mu = d = 1
    True
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule

from capo_rl.objectives.action_bound import ActionQuantileBound
from capo_rl.objectives.base import (
    GAE_LAMBDA,
    PAPER_DELTA,
    PAPER_GAMMA,
    PolicyGradientLoss,
    cost_limits,
    detached_gaussian,
    positive_finite,
)
from capo_rl.objectives.functional import assign_flat_params, flat_params, mean_kl
from capo_rl.objectives.gaussian_fisher import ExactGaussianFisher
from capo_rl.objectives.signal_fraction import cost_signal_terms, fisher_inverse
from capo_rl.objectives.trust_region import DEFAULT_DAMPING
from capo_rl.optim import InteriorPointSolver, QPResult, SolverStatus, conjugate_gradient
from capo_rl.optim.iterations import FRACTION_TO_BOUNDARY

FISHER_FLOOR = 1e-12
"""``g^T F g`` below this means ``g`` is (numerically) zero: no step (eq. 17 guard)."""


KL_BACKTRACK = 0.8
"""Shrink factor of the KL safeguard's backtracking (TRPO's line search: Schulman et al. 2015, App. C)."""
KL_BACKTRACK_STEPS = 15
"""Backtracking steps of the KL safeguard before the update is refused (TRPO's reference implementation)."""
KL_RTOL = 1e-4
"""Relative slack of the safeguard's test ``KL <= delta (1 + KL_RTOL)``: the float32 rounding of a KL that
equals delta exactly (a mean shift of a fixed-std Gaussian, whose KL is its quadratic model); the
overshoots the safeguard exists for are ~25% (KL 0.062 at delta = 0.05, PendulumCost)."""


def inner_start(c: torch.Tensor, P: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Where the interior-point iteration of eq. 20 starts: the largest strictly feasible fraction of the free step ``-c``.

    Algorithm 1 does not say where the inner iteration (eq. 26) starts. From ``D = 0`` the paper's
    fixed steps (``K = 10`` of ``eta_theta = 0.01``) cover ``1 - 0.99^10 = 9.6%`` of the way to the
    minimizer, a KL of about ``0.096^2 delta = 0.0005`` instead of ``delta``. Measured (the
    expected-force constraint, lumbar_2, seed 0, 2026-12-13): the policy force moved 0.5 -> 1.8 N in
    50 updates with KL ~ 1e-4 per update. So the iteration starts on the segment from 0 to ``-c``, at
    ``t (-c)`` with ``t = min(1, tau * min_i b_i / (p_i^T (-c)))`` over the rows the free step moves
    towards, ``tau`` = the solver's fraction to the boundary (0.995): the free step itself when it keeps
    that margin to every row, else the point just inside the nearest row. ``t`` is continuous in the
    constraint data, so the step is too: an earlier start at 0 whenever ``-c`` crossed a row made the
    step length jump from 1.0 to 0.09 as the limit moved by 2e-3 through ``p^T (-c)``. When the start
    violates a row (``b_i <= 0``: ``theta_n`` is infeasible) it is 0 and the solver's phase I finds a
    strictly feasible point (the recovery step).

    Examples:
        >>> import torch
        >>> c, P = torch.tensor([-1.0, 0.0]), torch.tensor([[1.0, 0.0]])  # free step (1, 0), one row x_0 <= b
        >>> [round(float(inner_start(c, P, torch.tensor([b]))[0]), 4) for b in (2.0, 1.001, 0.999, 0.5)]
        [1.0, 0.996, 0.994, 0.4975]
        >>> inner_start(c, P, torch.tensor([-2.0])).tolist()  # theta_n infeasible: phase I from 0
        [0.0, 0.0]
    """
    free = -c
    if not bool((b > 0).all()):
        return torch.zeros_like(c)
    towards = P @ free
    ratios = torch.where(towards > 0, b / towards.clamp_min(torch.finfo(towards.dtype).tiny),
                         torch.full_like(b, math.inf))
    fraction = min(1.0, FRACTION_TO_BOUNDARY * float(ratios.min())) if ratios.numel() else 1.0
    return fraction * free


@dataclasses.dataclass(frozen=True)
class ReducedQP:
    """Eq. 20, ``min c^T D + 1/2 D^T H D s.t. P D <= b``, in the ``r`` coordinates ``y`` of the span its solution lies
    in: ``D = lift(y)`` and the quadratic term ``1/2 ||y||^2`` (the coordinates are ``H``-orthonormal).

    Attributes:
        c: ``c`` in the coordinates (``[r]``, float64); for CAPO ``eta g``.
        rows: ``P`` in the coordinates (``[m, r]``).
        b: the right-hand sides (``[m]``).
        lift: ``y -> D`` in ``R^n``.

    Examples:
        A half-plane that the origin violates: the solution of ``scale = 0`` is the shortest step into it.

        >>> import torch
        >>> from capo_rl.optim import InteriorPointSolver
        >>> qp = ReducedQP(torch.tensor([1.0, 0.0], dtype=torch.float64), torch.tensor([[0.0, 1.0]], dtype=torch.float64),
        ...                torch.tensor([-2.0], dtype=torch.float64), lambda y: y)
        >>> [round(v, 4) for v in qp.solve(InteriorPointSolver(schedule="converged"), scale=0.0).x.tolist()]
        [0.0, -2.0]
    """

    c: torch.Tensor
    rows: torch.Tensor
    b: torch.Tensor
    lift: Callable[[torch.Tensor], torch.Tensor]

    def columns(self) -> torch.Tensor:
        """The lifted unit vectors ``[r, n]``: the basis ``Q`` of the coordinates, one row per coordinate."""
        return torch.stack([self.lift(e) for e in torch.eye(self.c.numel(), dtype=torch.float64, device=self.c.device)])

    def solve(self, solver: InteriorPointSolver, scale: float = 1.0, x0: torch.Tensor | None = None) -> QPResult:
        """The solution in the coordinates for ``scale * c`` (CAPO's eta scaled), from ``x0`` (coordinates; default
        :func:`inner_start`)."""
        c = scale * self.c
        return solver.solve_qp(1.0, c, self.rows, self.b, x0=inner_start(c, self.rows, self.b) if x0 is None else x0)


def fisher_gram(columns: torch.Tensor, fisher: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """``C F C^T`` (float64, symmetrized) for the rows of ``columns``: one Fisher-vector product per row.

    >>> import torch
    >>> fisher_gram(torch.eye(2), lambda v: torch.tensor([[2.0, 1.0], [1.0, 3.0]]) @ v).tolist()
    [[2.0, 1.0], [1.0, 3.0]]
    """
    images = torch.stack([fisher(q) for q in columns])
    gram = (columns @ images.T).double()
    return 0.5 * (gram + gram.T)


def span_qp(c: torch.Tensor, P: torch.Tensor, b: torch.Tensor, basis: torch.Tensor | None = None) -> ReducedQP:
    """Eq. 20 with ``H = I`` reduced to the span of ``c`` and ``P``'s rows (or to ``basis``'s columns, orthonormal in
    ``H``): see :func:`solve_in_span`.

    Without ``basis`` the coordinates come from the ``k x k`` Gram matrix ``K`` of ``V = [c; P]`` alone
    (:func:`span_coordinates`: ``Q = V^T M``, so ``Q^T c`` and ``P Q`` are rows of ``K M``): only the Gram products and
    the lift ``V^T (M y)`` touch vectors of the parameter count ``n``. Measured on the ultrasound image policy
    (n = 1.06M, k = 7 with 5 set-point rows, one thread, 2026-12-24): building the ``n x r`` basis ``Q`` and its
    products took 52 ms of a 120 ms update.

    >>> import torch
    >>> c, P = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64), torch.tensor([[1.0, 1.0, 0.0]], dtype=torch.float64)
    >>> qp = span_qp(c, P, torch.tensor([0.5], dtype=torch.float64))
    >>> qp.c.shape, round(float(qp.c @ qp.c), 6), round(float(qp.rows @ qp.rows.T), 6)  # norms kept
    (torch.Size([2]), 1.0, 2.0)
    """
    b = b.to(torch.float64)
    if basis is not None:
        return ReducedQP((basis.T @ c).double(), (P @ basis).double(), b, lambda y: basis @ y.to(basis))
    gram = torch.empty(1 + P.shape[0], 1 + P.shape[0], dtype=torch.float64, device=c.device)
    gram[0, 0], gram[1:, 0] = c @ c, P @ c
    gram[0, 1:], gram[1:, 1:] = gram[1:, 0], P @ P.T
    coords = gram_coordinates(gram)
    reduced = gram @ coords

    def lift(y: torch.Tensor) -> torch.Tensor:
        w = (coords @ y.to(coords)).to(c)
        return w[0] * c + w[1:] @ P

    return ReducedQP(reduced[0], reduced[1:], b, lift)


def solve_in_span(solver: InteriorPointSolver, c: torch.Tensor, P: torch.Tensor, b: torch.Tensor,
                  x0: torch.Tensor | None = None, basis: torch.Tensor | None = None) -> QPResult:
    """Eq. 20 with ``H = I``, ``min c^T D + 1/2 ||D||^2 s.t. P D <= b``, solved in the span of ``c`` and ``P``'s rows.

    Every gradient of the barrier problem, ``D + c + P^T lambda``, lies in that span, and so does the
    start (:func:`inner_start` is a multiple of ``c``; the phase-I start is 0): the iterates of any
    schedule stay in it. With ``Q`` an orthonormal basis of the span (``k <= m + 1`` columns), the
    solver runs on ``c' = Q^T c``, ``P' = P Q`` (same row norms, same inner products) and ``D = Q y``:
    the same iterates, exactly, at ``O(k)`` instead of ``O(n)`` per solver operation on the
    parameter count ``n`` (:func:`span_qp`). Measured on the ultrasound image policy (n = 1.06M, 6 rows): 0.93 s of a
    1.15 s update went to the solver working in ``R^n``. The reported ``dual_residual`` is the
    max-norm in the coordinates.

    ``basis``: another ``Q`` whose coordinates make the quadratic term ``1/2 ||y||^2``
    (:func:`fisher_basis`); default the span of ``c`` and ``P``. ``x0``: the start in
    ``R^n`` (a point of the span); default :func:`inner_start` in the coordinates.

    Examples:
        >>> import torch
        >>> from capo_rl.optim import InteriorPointSolver
        >>> gen = torch.Generator().manual_seed(0)
        >>> c, P = torch.randn(50, generator=gen, dtype=torch.float64), torch.randn(2, 50, generator=gen, dtype=torch.float64)
        >>> b = torch.tensor([0.3, 0.2], dtype=torch.float64)
        >>> solver = InteriorPointSolver(schedule="converged")
        >>> full, reduced = solver.solve_qp(1.0, c, P, b), solve_in_span(solver, c, P, b, torch.zeros(50, dtype=torch.float64))
        >>> bool(torch.allclose(full.x, reduced.x, atol=1e-7)), reduced.x.shape
        (True, torch.Size([50]))
    """
    qp = span_qp(c, P, b, basis)
    start = None
    if x0 is not None:  # the coordinates of a point of the span: least squares on the lifted unit vectors
        start = torch.linalg.lstsq(qp.columns().T.double(), x0.double().unsqueeze(1)).solution.squeeze(1)
    res = qp.solve(solver, x0=start)
    return dataclasses.replace(res, x=qp.lift(res.x))


RECOVERY_RULES = ("kl_bound", "scale")
"""What CAPO does when ``theta_n`` violates a linearized constraint (``phi_i >= 0``) and eq. 20's step leaves the KL
bound. ``kl_bound`` (:func:`kl_bounded_step`): the largest ``eta`` whose eq. 20 step stays in the bound, and, where
even ``eta = 0`` does not, the shortest step that meets every constraint scaled into the bound (CPO's recovery
rule, Achiam et al. 2017, Sec. 6.3, for ``m`` constraints). ``scale``: eq. 20's step itself scaled into the bound,
which shrinks the constraint's part with the reward's (the rule before 2026-12-24: on PointGoal1 CAPO's cost stayed
at twice the limit while CPO held it, docs/results/navigation.md)."""
RECOVERY_BISECTIONS = 30
"""Bisection steps on ``eta`` in :func:`kl_bounded_step` (each one small QP in ``k <= m + 1`` coordinates)."""
RECOVERY_KL_RTOL = 1e-3
""":func:`kl_bounded_step` stops once the step's KL model is within this fraction under ``delta``."""


def kl_bounded_step(qp: ReducedQP, solver: InteriorPointSolver, delta: float,
                    kl_model: Callable[[torch.Tensor], float], first: QPResult | None = None) -> tuple[QPResult, float, str]:
    """The recovery step of ``recovery="kl_bound"`` (:data:`RECOVERY_RULES`), in ``qp``'s coordinates.

    ``first``: ``qp``'s solution at ``scale = 1`` (eq. 17's eta), solved here if ``None``. If its KL model
    ``kl_model(y)`` is at most ``delta`` it is the step. Else, if the shortest step into the constraints
    (``scale = 0``) is inside the bound, bisection finds the largest ``scale`` in ``[0, 1]`` whose step is: every
    linearized constraint met, the rest of the bound spent on the objective. For one constraint this is CPO's step
    (its KKT conditions, ``D = -(g + nu p) / lambda``, are eq. 20's at ``eta = 1 / lambda``). Else the shortest step
    is scaled into the bound: the constraints get all of it. Returns the result in the coordinates, the ``scale``
    taken and a note for the solver message (``""`` when ``first`` stands).

    Examples:
        One constraint, ``y_1 <= -1``, the objective along ``y_0``, ``delta = 1`` (a KL model ``1/2 ||y||^2``): the step
        meets the constraint and spends the rest of the bound on ``y_0`` (``1 + y_0^2 = 2``).

        >>> import torch
        >>> from capo_rl.optim import InteriorPointSolver
        >>> f64 = torch.float64
        >>> qp = ReducedQP(torch.tensor([-2.0, 0.0], dtype=f64), torch.tensor([[0.0, 1.0]], dtype=f64),
        ...                torch.tensor([-1.0], dtype=f64), lambda y: y)
        >>> res, scale, note = kl_bounded_step(qp, InteriorPointSolver(schedule="converged"), 1.0, lambda y: 0.5 * float(y @ y))
        >>> [round(v, 2) for v in res.x.tolist()], round(scale, 2)
        ([1.0, -1.0], 0.5)
    """
    first = qp.solve(solver) if first is None else first
    if kl_model(first.x) <= delta:
        return first, 1.0, ""
    shortest = qp.solve(solver, scale=0.0)
    if not _usable(shortest):
        return shortest, 0.0, "no step meets the linearized constraints"
    floor = kl_model(shortest.x)
    if floor >= delta:
        return (dataclasses.replace(shortest, x=shortest.x * math.sqrt(delta / floor)), 0.0,
                f"recovery: the shortest step into the linearized constraints (KL model {floor:.3g}) scaled into delta")
    low, high, best = 0.0, 1.0, shortest
    for _ in range(RECOVERY_BISECTIONS):
        mid = 0.5 * (low + high)
        res = qp.solve(solver, scale=mid)
        kl = kl_model(res.x) if _usable(res) else math.inf
        if kl <= delta:
            low, best = mid, res
            if kl >= delta * (1.0 - RECOVERY_KL_RTOL):
                break
        else:
            high = mid
    return best, low, f"recovery: eta scaled by {low:.3g} to keep the constrained step's KL model within delta"


def _usable(res: QPResult) -> bool:
    return res.status in (SolverStatus.SOLVED, SolverStatus.ITERATION_LIMIT) and bool(torch.isfinite(res.x).all())


SPAN_RTOL = 1e-12
"""Directions of the span whose Gram eigenvalue is below ``SPAN_RTOL`` times the largest are dropped: their
share of any vector's length is below ``sqrt(SPAN_RTOL) = 1e-6`` (e.g. the rows of two identical images)."""


def span_basis(vectors: torch.Tensor) -> torch.Tensor:
    """An orthonormal basis ``[n, r]`` of the span of ``vectors`` (``[k, n]``), from their ``k x k`` Gram matrix.

    ``n`` is the parameter count (1.06M for the ultrasound policy): the Gram matrix costs ``k^2 n``
    and its eigendecomposition nothing, where a QR of the ``n x k`` matrix took 0.09 s (measured,
    7 vectors). Rank-deficient sets (``r < k``) are fine.

    >>> v = torch.tensor([[1.0, 1.0, 0.0], [2.0, 2.0, 0.0], [0.0, 0.0, 3.0]], dtype=torch.float64)
    >>> q = span_basis(v)
    >>> q.shape, bool(torch.allclose(q.T @ q, torch.eye(2, dtype=torch.float64)))
    (torch.Size([3, 2]), True)
    >>> span_basis(torch.zeros(2, 3, dtype=torch.float64)).T.tolist()  # nothing to span: one unit vector
    [[1.0, 0.0, 0.0]]
    """
    return orthonormalize(vectors, vectors @ vectors.T)


def orthonormalize(vectors: torch.Tensor, gram: torch.Tensor) -> torch.Tensor:
    """``Q = vectors^T V Lambda^-1/2`` from the eigendecomposition of ``gram`` (the vectors' inner products in
    some metric): orthonormal in that metric; directions below :data:`SPAN_RTOL` dropped; one unit vector
    when nothing is left (all vectors zero: the step is 0)."""
    coords = span_coordinates(gram)
    if coords is None:
        basis = torch.zeros(vectors.shape[1], 1, dtype=vectors.dtype, device=vectors.device)
        basis[0, 0] = 1.0
        return basis
    return vectors.T @ coords


def span_coordinates(gram: torch.Tensor) -> torch.Tensor | None:
    """``M = V Lambda^-1/2`` (``[k, r]``) from the eigendecomposition ``gram = V Lambda V^T`` of ``k`` vectors' inner
    products: ``Q = vectors^T M`` is orthonormal in their metric (``M^T gram M = I``); the ``r`` directions above
    :data:`SPAN_RTOL` kept; ``None`` when none is (all vectors zero).

    >>> span_coordinates(torch.tensor([[4.0, 0.0], [0.0, 0.0]], dtype=torch.float64)).T.tolist()  # the second is 0
    [[0.5, 0.0]]
    """
    values, vecs = torch.linalg.eigh(gram)
    keep = values > SPAN_RTOL * float(values.max().clamp_min(torch.finfo(values.dtype).tiny))
    if not bool(keep.any()):
        return None
    return vecs[:, keep] / values[keep].sqrt()


def gram_coordinates(gram: torch.Tensor) -> torch.Tensor:
    """:func:`span_coordinates` of ``gram``, never ``None``: one zero coordinate when every vector is zero (the step
    is 0), one NaN coordinate when ``gram`` is not finite (the step and ``g^T F^-1 g`` are then NaN, reported as a
    numerical error instead of raising in the eigendecomposition).

    >>> gram_coordinates(torch.zeros(2, 2, dtype=torch.float64)).tolist(), gram_coordinates(torch.full((1, 1), math.nan)).shape
    ([[0.0], [0.0]], torch.Size([1, 1]))
    """
    finite = bool(torch.isfinite(gram).all())
    coords = span_coordinates(gram) if finite else None
    if coords is None:
        coords = torch.full((gram.shape[0], 1), 0.0 if finite else math.nan, dtype=torch.float64, device=gram.device)
    return coords


METRICS = ("euclidean", "fisher")
"""The metric of eq. 20's quadratic term. ``euclidean``: the paper's ``1/2 ||D||^2`` (H = I), with eta from the
KL along the plain gradient (eq. 17). ``fisher``: ``1/2 D^T F D``, the KL's own quadratic model, so that the
free step is the natural gradient ``-eta F^-1 g`` (TRPO's and CPO's direction) and the constraints act on it."""
FISHER_DAMPING = DEFAULT_DAMPING
"""Damping of the Fisher-vector products for ``metric="fisher"`` by default (TRPO's 0.1, Schulman et al. 2015, App. C)."""
STEP_LENGTHS = ("damped", "undamped")
"""What sets eq. 17's rate ``eta`` in the Fisher metric. ``damped``: the free step ``D = -eta H^-1 g`` has
``1/2 D^T H D = delta`` with ``H = F + damping I`` (TRPO's and CPO's rule), which spends part of the bound on the
damping, most of it where the Fisher is small (an untrained policy's). ``undamped``: its ``1/2 D^T F D = delta``, the
KL's own quadratic model, with the direction still ``H^-1 g``: ``eta = sqrt(2 delta / (g^T H^-1 g - damping
|H^-1 g|^2))``. The measured-KL check bounds either step."""
FISHER_CG_ITERS = 10
"""Conjugate-gradient iterations per ``F^-1 v`` for ``metric="fisher"`` (TRPO's k = 10)."""


def fisher_basis(vectors: torch.Tensor, hvp, solve=None) -> torch.Tensor:
    """An ``F``-orthonormal basis ``Q`` (``Q^T F Q = I``) of the span of ``F^-1 v`` for the rows ``v`` of ``vectors``.

    Eq. 20 with ``H = F`` has its solution in that span (KKT: ``D = -F^-1 (eta g + P^T lambda)``); in the
    coordinates ``y`` of ``D = Q y`` its quadratic term is ``1/2 ||y||^2`` again, so the same solver, start
    and schedules apply. ``F^-1 v`` by ``solve`` when given (an exact inverse,
    :class:`~capo_rl.objectives.gaussian_fisher.ExactGaussianFisher`), else by conjugate gradient
    (:data:`FISHER_CG_ITERS`); the Gram matrix ``B^T F B`` by one Fisher-vector product per row, or, with an
    exact ``solve``, from ``F B = V`` itself (directions below ``SPAN_RTOL`` dropped).
    """
    if solve is not None:
        directions, images = torch.stack([solve(v) for v in vectors]), vectors  # F (F^-1 v) = v
    else:
        directions = torch.stack([conjugate_gradient(hvp, v, max_iter=FISHER_CG_ITERS).x for v in vectors])
        images = torch.stack([hvp(d) for d in directions])
    return orthonormalize(directions, 0.5 * (directions @ images.T + images @ directions.T))


@dataclasses.dataclass(frozen=True)
class FisherSpan:
    """Eq. 20 with ``H = F + damping I`` (an :class:`ExactGaussianFisher`) in the coordinates of :func:`fisher_basis`,
    built from the ``k x k`` matrix ``K = V F^-1 V^T`` of ``V = [g; P]`` alone.

    With ``M`` from :func:`span_coordinates` of ``K`` the basis is ``Q = F^-1 V^T M`` (``Q^T F Q = M^T K M = I``), so
    the reduced problem is ``V Q = K M``: its first row is ``Q^T g``, the others ``P Q``. Only the step itself,
    ``Q y = F^-1 (V^T M y)``, is a vector of the parameter count ``n``: one solve in all, where :func:`fisher_basis`
    with the exact solve makes ``k`` of them, their inner products and the ``n x r`` basis. Measured on the
    ultrasound image policy (n = 1.06M, k = 7 with 5 set-point rows, 2026-12-24, one thread): that path took 0.10 s
    of a 0.2 s update; with this one and the rows from the Fisher's factors
    (:meth:`ExactGaussianFisher.quantile_rows`) the whole update takes 0.07 s (CPO's 0.27 s in the same runs).

    Attributes:
        vectors: ``V`` (``[k, n]``), ``g`` first.
        uv: ``U V^T`` (``[n k', k]``, :meth:`ExactGaussianFisher.u_rows`).
        coords: ``M`` (``[k, r]``, float64).
        reduced: ``K M`` (``[k, r]``, float64).
        fisher: the operator.
    """

    vectors: torch.Tensor
    uv: torch.Tensor
    coords: torch.Tensor
    reduced: torch.Tensor
    fisher: ExactGaussianFisher

    @classmethod
    def of(cls, vectors: torch.Tensor, fisher: ExactGaussianFisher, uv: torch.Tensor | None = None) -> FisherSpan:
        """The span of ``F^-1 v`` over the rows ``v`` of ``vectors`` (all zero: one zero coordinate, the step 0);
        ``uv``: their ``U V^T`` when known (:meth:`ExactGaussianFisher.quantile_rows`), else by
        :meth:`ExactGaussianFisher.u_rows`."""
        uv = fisher.u_rows(vectors) if uv is None else uv
        gram = fisher.inverse_gram(vectors, uv)
        gram = 0.5 * (gram + gram.T)
        coords = gram_coordinates(gram)
        return cls(vectors, uv, coords, gram @ coords, fisher)

    def lift(self, y: torch.Tensor) -> torch.Tensor:
        """``Q y`` in ``R^n`` (the dtype of ``vectors``)."""
        w = self.coords @ y.to(self.coords)
        return self.fisher.solve(w.to(self.vectors) @ self.vectors, u=self.uv @ w)

    def undamped_form(self) -> torch.Tensor:
        """``Q^T F Q`` without the damping (``[r, r]``, float64): the KL's own quadratic model in these coordinates,
        ``M^T (V H^-1 F H^-1 V^T) M`` (:meth:`ExactGaussianFisher.solved_gram`)."""
        form = self.coords.T @ self.fisher.solved_gram(self.vectors, self.uv) @ self.coords
        return 0.5 * (form + form.T)

    def qp(self, eta: float, b: torch.Tensor) -> ReducedQP:
        """Eq. 20, ``min eta g^T D + 1/2 D^T F D s.t. P D <= b``, in these coordinates."""
        return ReducedQP(eta * self.reduced[0], self.reduced[1:], b.to(self.reduced), self.lift)

    def solve(self, solver: InteriorPointSolver, eta: float, b: torch.Tensor) -> QPResult:
        """Eq. 20 from :func:`inner_start` (as :func:`solve_in_span`), the step in ``R^n``."""
        qp = self.qp(eta, b)
        res = qp.solve(solver)
        return dataclasses.replace(res, x=qp.lift(res.x))


class CAPOLoss(PolicyGradientLoss):
    """Constraint-aware policy optimization (paper Algorithm 1) as a TorchRL loss module.

    One :meth:`step` per batch of ``I`` trajectories:

    1. ``g`` and ``p_i`` by the score-function estimator (eq. 4, 18), ``phi_i = J_Ci - d_i`` (eq. 19);
    2. ``eta = sqrt(2 delta / g^T F g)`` (eq. 17) with one Fisher-vector product (eq. 15);
    3. the step ``D`` from ``min eta g^T D + 1/2 ||D||^2  s.t.  P D <= -phi`` (eq. 20), solved by
       :class:`capo_rl.optim.InteriorPointSolver` (``paper`` schedule: K = 10 fixed steps of 0.01,
       eq. 26; or ``converged``). If ``theta_n`` violates a constraint (``phi_i >= 0``) the solver's
       phase I finds a strictly feasible step first: the recovery step, kept in the KL bound by ``recovery``
       (:data:`RECOVERY_RULES`).

    Args:
        actor_network: a probabilistic actor with ``get_dist`` (e.g. :class:`GaussianPolicy`).
        cost_limit: ``d_i``, one number per constraint (the cost's trailing dimension).
        delta: imitation bound (paper: 0.05).
        gamma: discount of returns and costs.
        schedule: ``"paper"`` (the paper's K = 10 fixed steps of 0.01, eq. 26: eq. 20 is not solved to
            tolerance; the paper sweep's dual residuals had median 0.04, 95th percentile 0.09) or
            ``"converged"`` (eq. 20 solved). Both start at :func:`inner_start` and pass the KL safeguard.
        estimator: ``"return"`` (paper eq. 4), ``"reward_to_go"``, or a learned-critic one of
            ``objectives.base.CRITIC_ESTIMATORS`` (``gae``, ``td0``, ``td_lambda``; or
            :meth:`~capo_rl.objectives.base.PolicyGradientLoss.make_value_estimator`).
        baseline: subtract the batch-mean return (variance reduction; off in the paper).
        solver: a configured solver; overrides ``schedule``.
        value_network, cost_value_network, gae_lambda: the critics and lambda of ``estimator="gae"``
            (see :class:`~capo_rl.objectives.base.PolicyGradientLoss`); the critics are fitted after each step.
        action_bound: a smooth pathwise constraint beside the costs (:class:`ActionQuantileBound`): one
            more row of eq. 20 per bounded observation, its gradient exact (no sampling noise); or its
            ``limit`` as a number, with ``action_bound_z`` and ``action_bound_rows`` (the trainer's fields).
        metric: one of :data:`METRICS`: ``euclidean`` (the paper's eq. 20) or ``fisher`` (eq. 20 with the
            KL's quadratic model: by :class:`FisherSpan` where :class:`ExactGaussianFisher` applies, else ``m + 1``
            conjugate-gradient solves per update).
        damping: ``F + damping I`` in the Fisher metric (:data:`FISHER_DAMPING`, TRPO's and CPO's default).
        recovery: one of :data:`RECOVERY_RULES`, the step where ``theta_n`` violates a constraint and eq. 20's step
            leaves the KL bound.
        step_length: one of :data:`STEP_LENGTHS`, which quadratic model of the KL sets ``eta`` with
            ``metric="fisher"`` (``damped``: the damped Fisher's, TRPO's rule).
    """

    def __init__(self, actor_network: TensorDictModule, cost_limit: float | Sequence[float],
                 delta: float = PAPER_DELTA, gamma: float = PAPER_GAMMA, schedule: str = "paper",
                 estimator: str = "return", baseline: bool = False, solver: InteriorPointSolver | None = None,
                 value_network: TensorDictModule | None = None, cost_value_network: TensorDictModule | None = None,
                 gae_lambda: float = GAE_LAMBDA, action_bound: ActionQuantileBound | float | None = None,
                 action_bound_z: float = 0.0, action_bound_rows: int = 5, metric: str = "euclidean",
                 damping: float = FISHER_DAMPING, recovery: str = "kl_bound", step_length: str = "damped",
                 **advantage_options: Any):
        super().__init__(actor_network, gamma, estimator, baseline, value_network=value_network,
                         cost_value_network=cost_value_network, gae_lambda=gae_lambda,
                         **advantage_options)
        delta = positive_finite("delta", delta)
        if action_bound is not None and not isinstance(action_bound, ActionQuantileBound):
            action_bound = ActionQuantileBound(limit=float(action_bound), z=action_bound_z, rows=action_bound_rows)
        self.action_bound = action_bound
        if metric not in METRICS:
            raise ValueError(f"metric={metric!r} is not one of {METRICS}")
        self.metric = metric
        if recovery not in RECOVERY_RULES:
            raise ValueError(f"recovery={recovery!r} is not one of {RECOVERY_RULES}")
        self.recovery = recovery
        if step_length not in STEP_LENGTHS:
            raise ValueError(f"step_length={step_length!r} is not one of {STEP_LENGTHS}")
        if step_length != "damped" and metric != "fisher":
            raise ValueError(f"step_length={step_length!r} needs metric='fisher' (the Euclidean eq. 20 has no damping)")
        self.step_length = step_length
        if not (math.isfinite(damping) and damping >= 0):
            raise ValueError(f"damping={damping!r} must be a non-negative finite number")
        self.damping = damping
        self.register_buffer("cost_limit", cost_limits(cost_limit))
        self.delta = delta
        self.solver = solver or InteriorPointSolver(schedule=schedule)

    def step(self, tensordict: TensorDictBase, cost_value: torch.Tensor | Sequence[float] | None = None) -> TensorDictBase:
        """One CAPO update of the actor's parameters from a batch; returns its diagnostics.

        ``cost_value``: ``J_C`` per constraint measured by the caller (e.g. the mean undiscounted episode
        cost, Safety-Gymnasium's convention); ``None``: the batch's mean discounted trajectory cost.

        Diagnostics: ``eta`` (eq. 17), ``eta_step`` (the eta of the step taken: smaller where a recovery step was
        kept in the KL bound, :func:`kl_bounded_step`; 0 when none was taken), ``gFg`` (``g^T F g``; ``g^T F^-1 g``
        with ``metric="fisher"``), ``lambda``
        and ``phi`` (per cost constraint; with an ``action_bound``, ``bound_quantile_max``, the batch's
        highest action quantile before the step, ``bound_quantile_after``, the same after it, and
        ``bound_lambda``, the sum of its rows' multipliers),
        ``cost_value``, ``predicted_cost`` (the linearized ``J_C + p_i^T D`` of the step taken), ``step_norm``,
        ``kl`` (measured after the step: never above ``delta``, see
        :meth:`_within_kl`), ``kl_backtracks`` (how often the safeguard shrank the step), ``recovery``
        (the start violated a constraint) and ``solver_status`` / ``solver_message`` (non-tensor).
        """
        tensordict = self.trajectories(tensordict)
        params = self.params_list
        theta_n = flat_params(params)
        with self.one_estimate_per_batch():
            g, P, J_C, dist, mask = self._gradients(tensordict, cost_value)
            signal = (cost_signal_terms(self, tensordict, P, fisher_inverse(self, tensordict, dist, mask, self.damping,
                                                                            FISHER_CG_ITERS), cost_value)
                      if self.measure_cost_signal else {})
            fitted = self.fit_values(tensordict)  # after the gradients, which use the old critics
        P = self._scaled_cost_rows(P)
        limits = self.cost_limit.to(g)
        if P.shape[0] != limits.numel():
            raise ValueError(f"the batch has {P.shape[0]} cost signal(s) but cost_limit has {limits.numel()} value(s)")
        phi = J_C.to(g) - limits
        m = phi.numel()
        # the exact Fisher and its exact inverse where the policy allows (an MLP Gaussian on a batch of up to
        # MAX_GRAM_ROWS state-actions: the paper's task), else conjugate gradient on F v products
        keys = list(getattr(self.actor_network, "in_keys", ()))
        exact = (ExactGaussianFisher.of(self.actor_network, tensordict.get(keys[0])[mask], params, self.damping)
                 if self.metric == "fisher" and len(keys) == 1 else None)
        vectors, uv = None, None
        if self.action_bound is not None:  # the pathwise rows go below the cost rows of eq. 20
            quantiles = self.action_bound.quantiles(dist).detach()[mask]  # the valid steps', in the batch's order
            if exact is not None:  # the Fisher's own Jacobian rows at the valid steps (same order as its states)
                top = self.action_bound.highest(quantiles)
                bound_phi = (quantiles[top] - self.action_bound.limit).double()
                vectors = torch.empty(1 + m + top.numel(), g.numel(), dtype=g.dtype, device=g.device)
                vectors[0], vectors[1:1 + m] = g, P
                _, bound_u = exact.quantile_rows(top, self.action_bound.component, self.action_bound.z,
                                                 out=vectors[1 + m:])
                uv = torch.cat([exact.u_rows(vectors[:1 + m]), bound_u], dim=1)
            else:
                bound_phi, bound_rows = self.action_bound.constraint_rows(self.actor_network, tensordict, mask, quantiles)
                vectors = torch.cat([g.unsqueeze(0), P, bound_rows.to(g)])
            P, phi = vectors[1:], torch.cat([phi, bound_phi.to(g)])  # P: a view of V = [g; P], no copy
        old = detached_gaussian(dist)

        # Fisher-vector products: not needed where the exact Fisher solves eq. 20 (unless a recovery is scaled by them)
        fisher = (None if self.metric == "fisher" and exact is not None and self.recovery != "scale"
                  else self.fisher_product(tensordict, mask, old))

        basis = span = kl_form = None  # kl_form: Q^T F Q in eq. 20's coordinates, for step_length="undamped"
        quadratic = getattr(fisher, "quadratic_form", None)  # v^T F v by one forward-mode pass, where the product has it
        if self.metric == "euclidean":
            gFg = quadratic(g) if quadratic is not None else float(g @ fisher(g))
        else:  # eq. 20 in F-orthonormal coordinates of span(F^-1 g, F^-1 p_i): H = I there
            vectors = torch.cat([g.unsqueeze(0), P]) if vectors is None else vectors
            if exact is not None:
                # K = V F^-1 V^T is NaN or infinite where V is (or where V's float32 squares overflow, entries
                # above 1.8e19, where the float32 inner products of the solved directions overflowed too)
                span = FisherSpan.of(vectors, exact, uv)
                g_reduced = span.reduced[0]
                gFg = float(g_reduced @ g_reduced)  # g^T F^-1 g: the squared natural-gradient norm
                if self.step_length == "undamped":
                    kl_form = span.undamped_form()
            elif not bool(torch.isfinite(vectors).all()):
                gFg = math.nan
            else:
                basis = fisher_basis(vectors, lambda v: fisher(v) + self.damping * v)
                g_reduced = basis.T @ g
                gFg = float(g_reduced @ g_reduced)
                if self.step_length == "undamped":
                    kl_form = fisher_gram(basis.T, fisher)
            if kl_form is not None and math.isfinite(gFg):  # the free step's undamped KL, STEP_LENGTHS
                undamped = float(g_reduced.double() @ kl_form @ g_reduced.double())  # g^T H^-1 F H^-1 g
                if math.isfinite(undamped) and undamped > FISHER_FLOOR:  # F ~ 0 along H^-1 g: the damped length
                    gFg = undamped
                else:
                    kl_form = None
        if not math.isfinite(gFg) or not math.isfinite(float(g.norm())):
            return self._report(eta=0.0, gFg=gFg, phi=phi, m=m, J_C=J_C, status="NUMERICAL_ERROR", fitted=fitted, signal=signal,
                                message="g or g^T F g is not finite: no step taken", step=None, old=old,
                                td=tensordict, mask=mask)
        eta = math.sqrt(2.0 * self.delta / gFg) if gFg > FISHER_FLOOR else 0.0
        qp = (span.qp(eta, -phi) if span is not None else span_qp(eta * g, P, -phi, basis=basis))
        res = qp.solve(self.solver)
        usable, recovery = _usable(res), bool((phi >= 0).any())
        step, message, eta_taken = None, res.message, eta
        if usable and recovery and self.recovery == "kl_bound":
            res, scale, note = kl_bounded_step(qp, self._recovery_solver(), self.delta,
                                               self._kl_model(qp, span, basis, fisher, kl_form), first=res)
            usable, eta_taken = _usable(res), scale * eta
            message = f"{res.message}; {note}" if note else res.message
        if usable:
            step = qp.lift(res.x)
        if usable and recovery and self.recovery == "scale":
            # eq. 20 bounds a feasible step through eta (eq. 17), but a recovery step D ~ phi / |p| has no
            # such bound: keep it inside the same imitation bound, 1/2 D^T F D <= delta; later updates finish it
            dFd = quadratic(step) if quadratic is not None else float(step @ fisher(step))
            if math.isfinite(dFd) and 0.5 * dFd > self.delta:
                step = step * math.sqrt(2.0 * self.delta / dFd)
                message = f"{message}; recovery step scaled into the KL bound (1/2 D^T F D was {0.5 * dFd:.3g})"
        backtracks, kl, after = 0, None, None
        if usable:
            allowed = None
            if self.action_bound is not None:  # the bound's ceiling at every valid step: its limit, or no worse
                # phi's bound rows are the batch's highest quantiles minus the limit: no second pass for the max
                allowed = self.action_bound.limit + max(0.0, float(phi[m:].max()))
            step, backtracks, kl, after = self._within_kl(theta_n, step, old, tensordict, mask, allowed)
            kept = "the measured KL <= delta" + ("" if allowed is None else
                                                 f" and every batch step's action quantile <= {allowed:.4g}")
            if step is None:
                usable = False
                message = (f"{message}; no step kept {kept} after {KL_BACKTRACK_STEPS} backtracks: no step taken")
            elif backtracks:
                message = f"{message}; step shrunk {backtracks} time(s) by {KL_BACKTRACK} to keep {kept}"
        else:
            message = f"{res.message}: no step taken"
        predicted = J_C.float() + (P[:m].to(step) @ step).float() if usable else J_C.float()  # J_C + p_i^T D
        return self._report(eta=eta, gFg=gFg, phi=phi, m=m, J_C=J_C, status=res.status.name, message=message,
                            step=step if usable else None, old=old, td=tensordict, mask=mask,
                            lam=res.lam, recovery=recovery, backtracks=backtracks, kl=kl, quantile_after=after,
                            fitted=fitted, signal=signal,
                            predicted=predicted, eta_step=eta_taken if usable else 0.0)

    def _recovery_solver(self) -> InteriorPointSolver:
        """The solver of :func:`kl_bounded_step`'s small QPs: the step's own where it solves to tolerance, else a
        ``converged`` one. The paper schedule's ten fixed steps do not solve eq. 20, and from ``eta = 0`` (the
        shortest step into the constraints) its Newton system was singular at the first iteration (measured on
        PendulumCost, tests/algos/test_standard_trainer.py)."""
        return self.solver if self.solver.schedule == "converged" else InteriorPointSolver(schedule="converged")

    @staticmethod
    def _kl_model(qp: ReducedQP, span: FisherSpan | None, basis: torch.Tensor | None,
                  fisher: Callable[[torch.Tensor], torch.Tensor] | None,
                  kl_form: torch.Tensor | None = None) -> Callable[[torch.Tensor], float]:
        """``y -> 1/2 D^T F D`` of the step ``D = qp.lift(y)``: ``1/2 y^T kl_form y`` where the undamped form is given
        (``step_length="undamped"``), ``1/2 ||y||^2`` in the Fisher metric's coordinates (with its damping), else
        ``1/2 y^T (Q^T F Q) y`` from one Fisher-vector product per coordinate, made on first use."""
        if kl_form is not None:
            return lambda y: 0.5 * float(y.double() @ kl_form @ y.double())
        if span is not None or basis is not None:
            return lambda y: 0.5 * float(y @ y)
        form: list[torch.Tensor] = []

        def model(y: torch.Tensor) -> float:
            if not form:
                form.append(fisher_gram(qp.columns(), fisher))
            return 0.5 * float(y @ form[0] @ y)

        return model

    def _within_kl(self, theta_n: torch.Tensor, step: torch.Tensor, old, td: TensorDictBase,
                   mask, bound_allowed: float | None = None
                   ) -> tuple[torch.Tensor | None, int, torch.Tensor | None, torch.Tensor | None]:
        """The trust-region safeguard: take ``theta_n + step`` if its *measured* mean KL from the batch's
        policy is at most ``delta``, else shrink the step by :data:`KL_BACKTRACK`, at most
        :data:`KL_BACKTRACK_STEPS` times. Eq. 17 sets ``eta`` from the quadratic model ``1/2 D^T F D``
        of the KL, which a nonlinear policy can exceed (measured: KL 0.062 at delta = 0.05 on
        PendulumCost).

        With ``bound_allowed`` (an ``action_bound``), the step must also keep the action quantile at *every*
        valid step of the batch at or below it, measured on the new parameters, like the KL. Eq. 20 bounds
        the linearized quantile at the ``rows`` highest images only; its step moves the others, and the
        nonlinear policy moves even those (without this check the paper preset's ``capo_fisher_setpoint``
        bounded at ``mu(s) <= 10 N`` passes 10 N in 16 of 18 runs, up to 10.94 N: ``docs/results/paper.md``).
        Where the rows miss an image that the step raises at first order, every shrink passes the bound and no
        step is taken (0 of the paper preset's 3600 bounded updates; re-solving eq. 20 with those images as rows
        would keep part of the step).

        Returns the accepted step, how often it shrank, its measured KL and (with ``bound_allowed``) the batch's highest
        action quantile it leaves, or ``(None, steps, None, None)`` with the parameters left at ``theta_n``."""
        params = self.params_list
        for shrinks in range(KL_BACKTRACK_STEPS + 1):
            assign_flat_params(params, theta_n + step)
            with torch.no_grad():
                dist = self.actor_network.get_dist(td)
                kl = mean_kl(old, dist, mask)
                highest = None if bound_allowed is None else self.action_bound.quantiles(dist)[mask].max()
            within_bound = highest is None or float(highest) <= bound_allowed
            if math.isfinite(float(kl)) and float(kl) <= self.delta * (1.0 + KL_RTOL) and within_bound:
                return step, shrinks, kl, highest
            step = step * KL_BACKTRACK
        assign_flat_params(params, theta_n)
        return None, KL_BACKTRACK_STEPS, None, None

    def _report(self, eta, gFg, phi, m, J_C, status, message, step, old, td, mask, lam=None, recovery=False,
                backtracks=0, kl=None, quantile_after=None, fitted=None, predicted=None, eta_step=None, signal=None):
        if kl is None:  # no accepted step measured it: the KL of the parameters as they are
            with torch.no_grad():
                kl = mean_kl(old, self.actor_network.get_dist(td), mask)
        lam = (torch.zeros_like(phi) if lam is None else lam).detach().float()
        extra = {}
        if self.action_bound is not None:  # the bound's rows: its highest quantile and their total multiplier
            after = quantile_after  # measured on the accepted step's parameters by _within_kl
            if after is None:  # no step kept (or none checked): the parameters as they are
                with torch.no_grad():
                    after = self.action_bound.quantiles(self.actor_network.get_dist(td))[mask].max()
            extra = {"bound_quantile_max": (phi[m:].max() + self.action_bound.limit).detach().float(),
                     "bound_quantile_after": after.float(), "bound_lambda": lam[m:].sum()}
        out = TensorDict({"eta": torch.tensor(eta), "eta_step": torch.tensor(eta if eta_step is None else eta_step),
                          "gFg": torch.tensor(gFg), "phi": phi[:m].detach().float(),
                          "cost_value": J_C.float(), "predicted_cost": J_C.float() if predicted is None else predicted,
                          **extra,
                          "lambda": lam[:m],
                          "step_norm": torch.tensor(0.0 if step is None else float(step.norm())),
                          "kl": kl.detach(), "recovery": torch.tensor(recovery),
                          "kl_backtracks": torch.tensor(backtracks), **({} if fitted is None else fitted),
                          **(signal or {})}, batch_size=[])
        out.set_non_tensor("solver_status", status)
        out.set_non_tensor("solver_message", message)
        return out

