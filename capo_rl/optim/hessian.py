"""Hessian representations for the QP solver: ``h * I``, ``diag(h)``, dense, or an operator.

Every form offers ``matvec`` and ``solve`` on ``(d,)`` or ``(d, k)`` tensors, so the
interior-point method only ever needs ``H^{-1}`` applied to ``m + 1`` vectors and never
builds a dense ``d x d`` matrix unless the user passed one.

Examples:
    >>> import torch
    >>> from capo_rl.optim.hessian import as_hessian
    >>> H = as_hessian(torch.tensor([2.0, 4.0], dtype=torch.float64), 2, torch.float64, torch.device("cpu"))
    >>> H.solve(torch.tensor([2.0, 2.0], dtype=torch.float64)).tolist()
    [1.0, 0.5]
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from capo_rl.optim.cg import DEFAULT_CG_RTOL, conjugate_gradient

HessianSpec = float | int | torch.Tensor | Callable[[torch.Tensor], torch.Tensor]
"""What ``solve_qp`` accepts as ``H``: a scalar ``h`` (``h * I``), a ``(d,)`` diagonal,
a ``(d, d)`` symmetric matrix, or a callable ``v -> H v`` on ``(d,)`` tensors."""


CG_ITERATIONS_PER_DIM = 4
"""Default CG cap is ``4 d``: exact arithmetic needs ``d``; rounding on ill-conditioned
operators needs a few times more to reach ``DEFAULT_CG_RTOL`` (measured on random
``B B^T / d + 0.1 I`` up to d = 2000)."""


class NotPositiveDefiniteError(ValueError):
    """The Hessian failed a positive-definiteness check (reported as ``NOT_CONVEX``)."""


class NonFiniteHessianError(ValueError):
    """The Hessian holds NaN or an infinity (reported as ``INVALID_INPUT``)."""


class Hessian:
    """A symmetric positive-definite operator with ``matvec`` and ``solve``."""

    kind = "abstract"

    def matvec(self, v: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError

    def solve(self, v: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError


class ScaledIdentity(Hessian):
    """``H = h * I``."""

    kind = "scaled_identity"

    def __init__(self, h: float):
        self.h = float(h)

    def matvec(self, v: torch.Tensor) -> torch.Tensor:
        return self.h * v

    def solve(self, v: torch.Tensor) -> torch.Tensor:
        return v / self.h


class Diagonal(Hessian):
    """``H = diag(h)``."""

    kind = "diagonal"

    def __init__(self, diag: torch.Tensor):
        self.diag = diag

    def _col(self, v: torch.Tensor) -> torch.Tensor:
        return self.diag if v.ndim == 1 else self.diag[:, None]

    def matvec(self, v: torch.Tensor) -> torch.Tensor:
        return self._col(v) * v

    def solve(self, v: torch.Tensor) -> torch.Tensor:
        return v / self._col(v)


class Dense(Hessian):
    """A dense symmetric positive-definite matrix, factorized once by Cholesky."""

    kind = "dense"

    def __init__(self, matrix: torch.Tensor):
        self.matrix = matrix
        factor, info = torch.linalg.cholesky_ex(matrix)
        if int(info) != 0:
            raise NotPositiveDefiniteError(f"H is not positive definite (Cholesky failed at leading minor {int(info)})")
        self.factor = factor

    def matvec(self, v: torch.Tensor) -> torch.Tensor:
        return self.matrix @ v

    def solve(self, v: torch.Tensor) -> torch.Tensor:
        rhs = v[:, None] if v.ndim == 1 else v
        out = torch.cholesky_solve(rhs, self.factor)
        return out[:, 0] if v.ndim == 1 else out


class Operator(Hessian):
    """A Hessian known only through ``v -> H v``; ``solve`` runs conjugate gradient per column.

    Args:
        fn: the user's Hessian-vector product on ``(d,)`` tensors of ``user_dtype``.
        user_dtype: dtype the callable expects; results are cast to the working dtype.
        cg_max_iter: CG iteration cap per right-hand side (``None``: ``4 d``).
        cg_rtol: CG relative residual tolerance.
    """

    kind = "operator"

    def __init__(self, fn: Callable[[torch.Tensor], torch.Tensor], user_dtype: torch.dtype,
                 cg_max_iter: int | None = None, cg_rtol: float = DEFAULT_CG_RTOL):
        self.fn = fn
        self.user_dtype = user_dtype
        self.cg_max_iter = cg_max_iter
        self.cg_rtol = cg_rtol
        self.cg_iterations = 0
        self.cg_failures: list[str] = []

    def _apply(self, v: torch.Tensor) -> torch.Tensor:
        out = self.fn(v.to(self.user_dtype))
        if not isinstance(out, torch.Tensor) or out.shape != v.shape:
            got = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise ValueError(f"H(v) must return a tensor of shape {tuple(v.shape)}, got {got}")
        out = out.to(v.dtype)
        if not torch.isfinite(out).all():
            raise NonFiniteHessianError("H(v) returned NaN or inf")
        return out

    def matvec(self, v: torch.Tensor) -> torch.Tensor:
        if v.ndim == 1:
            return self._apply(v)
        return torch.stack([self._apply(v[:, j]) for j in range(v.shape[1])], dim=1)

    def _solve_vector(self, v: torch.Tensor) -> torch.Tensor:
        cap = self.cg_max_iter if self.cg_max_iter is not None else CG_ITERATIONS_PER_DIM * v.numel()
        res = conjugate_gradient(self._apply, v, max_iter=cap, rtol=self.cg_rtol)
        self.cg_iterations += res.nit
        if "non-positive curvature" in res.message:
            raise NotPositiveDefiniteError(f"H is not positive definite: CG found {res.message}")
        if not res.converged:
            self.cg_failures.append(res.message)
        return res.x

    def solve(self, v: torch.Tensor) -> torch.Tensor:
        if v.ndim == 1:
            return self._solve_vector(v)
        if v.shape[1] == 0:
            return v.clone()
        return torch.stack([self._solve_vector(v[:, j]) for j in range(v.shape[1])], dim=1)


def as_hessian(H: HessianSpec, d: int, dtype: torch.dtype, device: torch.device,
               cg_max_iter: int | None = None, cg_rtol: float = DEFAULT_CG_RTOL,
               user_dtype: torch.dtype | None = None) -> Hessian:
    """Turn a user's ``H`` into a :class:`Hessian` in the working ``dtype``.

    ``user_dtype`` is the dtype a callable ``H`` is fed (that of ``c``; default ``dtype``).

    Raises:
        ValueError: on a shape that is none of the accepted forms.
        NonFiniteHessianError: on NaN/inf entries.
        NotPositiveDefiniteError: on a non-positive scale, diagonal entry or failed Cholesky.
    """
    if callable(H) and not isinstance(H, torch.Tensor):
        return Operator(H, user_dtype=user_dtype or dtype, cg_max_iter=cg_max_iter, cg_rtol=cg_rtol)
    if isinstance(H, bool) or not isinstance(H, (int, float, torch.Tensor)):
        raise ValueError(f"H must be a float, a (d,) or (d, d) tensor, or a callable v -> H v; got {type(H).__name__}")
    if isinstance(H, (int, float)) or H.ndim == 0:
        h = float(H)
        if h != h or abs(h) == float("inf"):
            raise NonFiniteHessianError(f"H = {h} is not finite")
        if h <= 0:
            raise NotPositiveDefiniteError(f"H = {h} * I is not positive definite (need h > 0)")
        return ScaledIdentity(h)
    H = H.to(device=device, dtype=dtype)
    if H.ndim == 1:
        if H.shape[0] != d:
            raise ValueError(f"diagonal H has shape ({H.shape[0]},), expected ({d},) to match c")
        if not torch.isfinite(H).all():
            raise NonFiniteHessianError("diagonal H holds NaN or inf")
        if (H <= 0).any():
            i = int(torch.nonzero(H <= 0)[0])
            raise NotPositiveDefiniteError(f"diagonal H is not positive definite: H[{i}] = {float(H[i]):.3e}")
        return Diagonal(H)
    if H.ndim == 2:
        if tuple(H.shape) != (d, d):
            raise ValueError(f"dense H has shape {tuple(H.shape)}, expected ({d}, {d}) to match c")
        if not torch.isfinite(H).all():
            raise NonFiniteHessianError("dense H holds NaN or inf")
        asym = float((H - H.T).abs().max()) if d else 0.0
        scale = float(H.abs().max()) if d else 0.0
        if asym > 1e-8 * max(scale, 1.0):
            raise ValueError(f"dense H must be symmetric; max |H - H^T| = {asym:.3e}")
        return Dense(0.5 * (H + H.T))
    raise ValueError(f"H must be a float, a (d,) or (d, d) tensor, or a callable; got a tensor of shape {tuple(H.shape)}")
