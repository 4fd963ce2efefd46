"""Conjugate gradient for symmetric positive-definite linear operators.

One implementation serves the interior-point solver (Hessians given as
Hessian-vector products) and the second-order policy-gradient methods
(TRPO/CPO solve ``F x = g`` with Fisher-vector products).

Examples:
    >>> import torch
    >>> from capo_rl.optim import conjugate_gradient
    >>> A = torch.tensor([[4.0, 1.0], [1.0, 3.0]], dtype=torch.float64)
    >>> res = conjugate_gradient(lambda v: A @ v, torch.tensor([1.0, 2.0], dtype=torch.float64))
    >>> res.converged, [round(v, 6) for v in res.x.tolist()]
    (True, [0.090909, 0.636364])
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

MatVec = Callable[[torch.Tensor], torch.Tensor]

DEFAULT_CG_RTOL = 1e-10
"""Relative residual ``||b - A x|| / ||b||`` at which CG stops."""


@dataclass
class CGResult:
    """Outcome of :func:`conjugate_gradient`.

    Attributes:
        x: the approximate solution.
        nit: iterations (operator applications) used.
        residual_norm: ``||b - A x||_2`` of the recurrence at exit.
        converged: whether the relative residual reached ``rtol``.
        message: one line; names non-positive curvature when it stopped CG.
    """

    x: torch.Tensor
    nit: int
    residual_norm: float
    converged: bool
    message: str


def conjugate_gradient(
    matvec: MatVec,
    b: torch.Tensor,
    max_iter: int | None = None,
    rtol: float = DEFAULT_CG_RTOL,
    x0: torch.Tensor | None = None,
) -> CGResult:
    """Solve ``A x = b`` for a symmetric positive-definite operator ``A``.

    Args:
        matvec: ``v -> A v`` on tensors shaped like ``b``.
        b: right-hand side, shape ``(d,)``.
        max_iter: iteration cap; defaults to ``d`` (exact in exact arithmetic).
        rtol: stop when ``||r|| <= rtol * ||b||``.
        x0: starting point (zeros by default).

    Returns:
        A :class:`CGResult`; it never raises on non-convergence. When a search
        direction with ``p^T A p <= 0`` appears the operator is not positive
        definite and the result says so (``converged=False``).
    """
    if b.ndim != 1:
        raise ValueError(f"conjugate_gradient needs a 1-D right-hand side, got shape {tuple(b.shape)}")
    max_iter = b.numel() if max_iter is None else max_iter
    x = torch.zeros_like(b) if x0 is None else x0.clone()
    r = b - matvec(x) if x0 is not None else b.clone()
    p = r.clone()
    rr = torch.dot(r, r)
    target = (rtol * torch.linalg.vector_norm(b)) ** 2
    if rr <= target:
        return CGResult(x, 0, float(rr.sqrt()), True, "initial residual already below tolerance")
    for it in range(1, max_iter + 1):
        Ap = matvec(p)
        curvature = torch.dot(p, Ap)
        if not torch.isfinite(curvature):
            return CGResult(x, it, float(rr.sqrt()), False, f"non-finite curvature p^T A p at iteration {it}")
        if curvature <= 0:
            return CGResult(
                x, it, float(rr.sqrt()), False,
                f"non-positive curvature p^T A p = {float(curvature):.3e} at iteration {it}: operator is not positive definite",
            )
        alpha = rr / curvature
        x = x + alpha * p
        r = r - alpha * Ap
        rr_new = torch.dot(r, r)
        if rr_new <= target:
            return CGResult(x, it, float(rr_new.sqrt()), True, f"converged in {it} iterations")
        p = r + (rr_new / rr) * p
        rr = rr_new
    return CGResult(x, max_iter, float(rr.sqrt()), False, f"reached max_iter={max_iter} with residual {float(rr.sqrt()):.3e}")
