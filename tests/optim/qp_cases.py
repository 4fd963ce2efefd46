"""Seeded random convex QPs and their scipy oracles, shared by the optimizer tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.optimize as so
import torch
from scipy.sparse.linalg import LinearOperator

HESSIAN_KINDS = ("scalar", "diagonal", "dense", "operator")
DENSE_MAX_DIM = 200
"""Dense / operator Hessians only up to this d: SLSQP's BFGS needs ~d iterations on them."""
MAX_DIM = 2000
MAX_ROWS = 20


@dataclass
class QPCase:
    """One random QP ``min 1/2 x^T H x + c^T x s.t. A x <= b`` in numpy and torch forms."""

    d: int
    m: int
    kind: str
    H_dense: np.ndarray | None  # None for scalar/diagonal (kept implicit for speed)
    h_scalar: float | None
    h_diag: np.ndarray | None
    c: np.ndarray
    A: np.ndarray
    b: np.ndarray
    x0: np.ndarray | None
    infeasible_rows: tuple[int, int] | None = None

    def hessian_matvec(self, x: np.ndarray) -> np.ndarray:
        if self.h_scalar is not None:
            return self.h_scalar * x
        if self.h_diag is not None:
            return self.h_diag * x
        return self.H_dense @ x

    def objective(self, x: np.ndarray) -> float:
        return float(0.5 * x @ self.hessian_matvec(x) + self.c @ x)

    def subset(self, rows: list[int]) -> QPCase:
        """The same problem restricted to the given constraint rows."""
        return QPCase(self.d, len(rows), self.kind, self.H_dense, self.h_scalar, self.h_diag, self.c,
                      self.A[rows], self.b[rows], self.x0)

    def torch_hessian(self):
        if self.h_scalar is not None:
            return self.h_scalar
        if self.h_diag is not None:
            return torch.tensor(self.h_diag)
        H = torch.tensor(self.H_dense)
        return H if self.kind == "dense" else (lambda v: H @ v)

    def torch_args(self):
        x0 = None if self.x0 is None else torch.tensor(self.x0)
        return self.torch_hessian(), torch.tensor(self.c), torch.tensor(self.A), torch.tensor(self.b), x0


def random_case(rng: np.random.Generator, infeasible: bool = False) -> QPCase:
    """Draw d log-uniform in [1, 2000], m uniform in [0, 20], a Hessian kind, a start."""
    d = int(np.exp(rng.uniform(0.0, np.log(MAX_DIM))))
    m = int(rng.integers(2 if infeasible else 0, MAX_ROWS + 1))
    kinds = HESSIAN_KINDS if d <= DENSE_MAX_DIM else HESSIAN_KINDS[:2]
    kind = str(rng.choice(kinds))
    h_scalar = h_diag = H_dense = None
    if kind == "scalar":
        h_scalar = float(rng.uniform(0.1, 10.0))
    elif kind == "diagonal":
        h_diag = rng.uniform(0.1, 10.0, size=d)
    else:
        B = rng.normal(size=(d, d))
        H_dense = B @ B.T / d + 0.1 * np.eye(d)
    c = rng.normal(size=d) * float(rng.choice([0.01, 1.0, 100.0]))
    A = rng.normal(size=(m, d)) * rng.uniform(0.1, 10.0, size=(m, 1))
    x_feasible = rng.normal(size=d)
    b = A @ x_feasible + rng.uniform(0.01, 1.0, size=m)
    rows = None
    if infeasible:
        i, j = (int(v) for v in rng.choice(m, size=2, replace=False))
        A[j] = -A[i] * float(rng.uniform(0.5, 2.0))
        # a_i x <= b_i and -k a_i x <= b_j  =>  need b_i + b_j / k >= 0; make it negative
        k = -float(A[j] @ A[i]) / float(A[i] @ A[i])
        b[j] = -k * (b[i] + float(rng.uniform(0.1, 1.0)))
        rows = (min(i, j), max(i, j))
    r = rng.random()
    x0 = None if r < 0.3 else (np.zeros(d) if r < 0.6 else rng.normal(size=d) * 3.0)
    return QPCase(d, m, kind, H_dense, h_scalar, h_diag, c, A, b, x0, rows)


def slsqp_reference(case: QPCase) -> so.OptimizeResult:
    """scipy SLSQP on the same problem, tight tolerance, analytic gradients."""
    cons = ([{"type": "ineq", "fun": lambda x: case.b - case.A @ x, "jac": lambda x: -case.A}] if case.m else [])
    start = np.zeros(case.d) if case.x0 is None else case.x0
    return so.minimize(case.objective, start, jac=lambda x: case.hessian_matvec(x) + case.c,
                       constraints=cons, method="SLSQP", options={"ftol": 1e-14, "maxiter": 2000})


def trust_constr_reference(case: QPCase) -> so.OptimizeResult:
    """scipy trust-constr, the second oracle where SLSQP stops early."""
    cons = [so.LinearConstraint(case.A, -np.inf, case.b)] if case.m else []
    start = np.zeros(case.d) if case.x0 is None else case.x0
    return so.minimize(case.objective, start, jac=lambda x: case.hessian_matvec(x) + case.c,
                       hess=lambda x: LinearOperator((case.d, case.d), matvec=case.hessian_matvec),
                       constraints=cons, method="trust-constr",
                       options={"gtol": 1e-12, "xtol": 1e-14, "maxiter": 5000})


def linprog_is_infeasible(case: QPCase) -> bool:
    """scipy's HiGHS on the feasibility LP ``A x <= b`` (status 2 = infeasible)."""
    res = so.linprog(np.zeros(case.d), A_ub=case.A, b_ub=case.b, bounds=[(None, None)] * case.d, method="highs")
    return res.status == 2
