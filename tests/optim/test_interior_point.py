"""InteriorPointSolver against oracles: closed form, scipy SLSQP / trust-constr, HiGHS, dense KKT."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from capo_rl.optim import InteriorPointSolver, SolverStatus
from capo_rl.optim.iterations import ReducedProblem, SchurSystem, _State
from tests.optim.qp_cases import (
    linprog_is_infeasible,
    random_case,
    slsqp_reference,
    trust_constr_reference,
)

F64 = torch.float64
RTOL_OBJECTIVE = 1e-6
TOL_VIOLATION = 1e-6
N_RANDOM = 1000
INFEASIBLE_EVERY = 10  # one random problem in ten is made infeasible


def t(*values):
    return torch.tensor(values, dtype=F64)


def closed_form_one_row(c: np.ndarray, a: np.ndarray, b: float) -> tuple[np.ndarray, float]:
    """min 1/2||x||^2 + c^T x s.t. a^T x <= b:  x = -c - lam a,  lam = max(0, (a^T(-c) - b) / a^T a)."""
    lam = max(0.0, (a @ (-c) - b) / (a @ a))
    return -c - lam * a, lam


# ----------------------------------------------------------------------------- agreement
def test_agreement_with_scipy_on_1000_random_qps():
    """Acceptance 1: converged matches SLSQP (or trust-constr where SLSQP stops early) to 1e-6."""
    rng = np.random.default_rng(20261213)
    solver = InteriorPointSolver(tol=1e-10)
    worst_gap = worst_violation = 0.0
    counts = {"feasible": 0, "infeasible": 0, "trust_constr_used": 0}
    for k in range(N_RANDOM):
        infeasible = k % INFEASIBLE_EVERY == INFEASIBLE_EVERY - 1
        case = random_case(rng, infeasible=infeasible)
        res = solver.solve_qp(*case.torch_args())
        if infeasible:
            counts["infeasible"] += 1
            assert linprog_is_infeasible(case), f"case {k}: generator made a feasible problem"
            assert res.status is SolverStatus.INFEASIBLE, f"case {k}: {res.status} {res.message}"
            rows = [int(r) for r in res.message.split("rows [")[1].split("]")[0].split(",")]
            assert linprog_is_infeasible(case.subset(rows)), f"case {k}: rows {rows} alone are feasible"
            continue
        counts["feasible"] += 1
        assert res.status is SolverStatus.SOLVED, f"case {k} (d={case.d}, m={case.m}, {case.kind}): {res.message}"
        assert (res.lam >= 0).all()
        ref = slsqp_reference(case)
        ref_violation = max(0.0, float(np.max(case.A @ ref.x - case.b))) if case.m else 0.0
        f_ref = ref.fun
        slsqp_gap = (res.fun - f_ref) / max(1.0, abs(f_ref))
        # SLSQP often stops with "positive directional derivative" at the optimum; ask the
        # second oracle only when SLSQP's point is infeasible or disagrees with ours
        if ref_violation > 1e-9 or (not ref.success and abs(slsqp_gap) > RTOL_OBJECTIVE):
            counts["trust_constr_used"] += 1
            f_ref = trust_constr_reference(case).fun
        gap = (res.fun - f_ref) / max(1.0, abs(f_ref))
        # a lower objective than the reference at no violation means the reference stopped early
        worst_gap = max(worst_gap, gap)
        worst_violation = max(worst_violation, res.max_violation)
        assert gap <= RTOL_OBJECTIVE, f"case {k} (d={case.d}, m={case.m}, {case.kind}): gap {gap:.2e}"
        assert res.max_violation <= TOL_VIOLATION
        assert abs(res.fun - case.objective(res.x.numpy())) <= 1e-9 * max(1.0, abs(res.fun))
    print(f"\n{counts}; worst objective gap {worst_gap:.2e}; worst violation {worst_violation:.2e}")
    assert counts["feasible"] == 900 and counts["infeasible"] == 100


@settings(max_examples=200, deadline=None, derandomize=True)
@given(d=st.integers(1, 2000), seed=st.integers(0, 2**31 - 1), scale=st.sampled_from([1e-3, 1.0, 1e3]),
       feasible_start=st.booleans())
def test_one_row_identity_matches_closed_form(d, seed, scale, feasible_start):
    rng = np.random.default_rng(seed)
    c = rng.normal(size=d) * scale
    a = rng.normal(size=d)
    b = float(rng.normal()) * scale
    x_star, lam_star = closed_form_one_row(c, a, b)
    x0 = torch.zeros(d, dtype=F64) if feasible_start else None
    res = InteriorPointSolver(tol=1e-10).solve_qp(1.0, torch.tensor(c), torch.tensor(a[None]), t(b), x0)
    assert res.status is SolverStatus.SOLVED, res.message
    f_star = 0.5 * x_star @ x_star + c @ x_star
    assert abs(res.fun - f_star) <= RTOL_OBJECTIVE * max(1.0, abs(f_star))
    assert res.max_violation <= TOL_VIOLATION
    lam_scale = max(1.0, lam_star, float(np.linalg.norm(c) / np.linalg.norm(a)))
    # the gap test (m * mean(s lam) <= tol * max(1, |f|)) bounds lam only through s * lam
    assert abs(float(res.lam[0]) - lam_star) <= 1e-4 * lam_scale


def test_newton_direction_solves_the_full_kkt_system():
    """The m x m Schur reduction equals the dense (d + m) Newton system of the KKT conditions."""
    rng = np.random.default_rng(0)
    d, m = 7, 3
    B = rng.normal(size=(d, d))
    H = B @ B.T + np.eye(d)
    A = rng.normal(size=(m, d))
    c = rng.normal(size=d)
    x = rng.normal(size=d)
    b = A @ x + rng.uniform(0.5, 1.0, size=m)
    lam = rng.uniform(0.5, 2.0, size=m)
    s = b - A @ x
    target = 0.3 * (s @ lam) / m
    # KKT: H x + c + A^T lam = 0 ; lam_i s_i = target ; s = b - A x  (so ds = -A dx)
    K = np.block([[H, A.T], [-np.diag(lam) @ A, np.diag(s)]])
    rhs = np.concatenate([-(H @ x + c + A.T @ lam), target - s * lam])
    dense = np.linalg.solve(K, rhs)
    # the same direction from the m-dimensional iteration, in coefficient form x = a x + b z + Y u
    Hinv = np.linalg.inv(H)
    Y, z = Hinv @ A.T, Hinv @ c
    p = ReducedProblem(M=A @ Y, b=b, A_start=A @ x, Az=A @ z, c_start=float(c @ x), c_z=float(c @ z),
                       col_norms=np.ones(m + 2))
    st_ = _State(p, 1.0, 0.0, np.zeros(m), s, lam)
    step = st_.direction(SchurSystem(p.M, s / lam), target / s - lam)
    dx = torch.tensor(step.d_alpha * x + step.d_beta * z + Y @ step.du)
    dlam, ds = torch.tensor(step.dlam), torch.tensor(step.ds)
    np.testing.assert_allclose(dx.numpy(), dense[:d], rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(dlam.numpy(), dense[d:], rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(ds.numpy(), -A @ dense[:d], rtol=1e-9, atol=1e-10)


# ----------------------------------------------------------------------------- schedules
def test_paper_schedule_runs_k_fixed_steps_and_stays_strictly_feasible():
    rng = np.random.default_rng(1)
    d, m = 50, 3
    c, A = torch.tensor(rng.normal(size=d)), torch.tensor(rng.normal(size=(m, d)))
    b = torch.tensor(rng.uniform(0.1, 0.5, size=m))
    res = InteriorPointSolver(schedule="paper").solve_qp(1.0, c, A, b, torch.zeros(d, dtype=F64))
    assert res.status is SolverStatus.ITERATION_LIMIT and res.nit == 10
    assert "K=10" in res.message
    assert bool((A @ res.x < b).all())
    converged = InteriorPointSolver().solve_qp(1.0, c, A, b)
    start_fun = 0.0
    # ten steps of 1% each move about 1 - 0.99^10 ~ 9.6% of the way: strictly between start and optimum
    assert converged.fun < res.fun < start_fun


def test_paper_schedule_converges_to_the_same_optimum_given_enough_iterations():
    rng = np.random.default_rng(2)
    d, m = 30, 2
    c, A = torch.tensor(rng.normal(size=d)), torch.tensor(rng.normal(size=(m, d)))
    b = torch.tensor(rng.uniform(0.1, 0.5, size=m))
    ref = InteriorPointSolver(tol=1e-10).solve_qp(1.0, c, A, b)
    res = InteriorPointSolver(schedule="paper", tol=1e-7, max_iter=20000).solve_qp(1.0, c, A, b, torch.zeros(d, dtype=F64))
    assert res.status is SolverStatus.SOLVED, res.message
    assert abs(res.fun - ref.fun) <= 1e-5 * max(1.0, abs(ref.fun))


def test_converged_schedule_iterates_are_strictly_feasible():
    rng = np.random.default_rng(3)
    d, m = 40, 6
    c, A = torch.tensor(rng.normal(size=d) * 10), torch.tensor(rng.normal(size=(m, d)))
    b = torch.tensor(rng.uniform(0.01, 0.1, size=m))
    solver = InteriorPointSolver(record_history=True)
    res = solver.solve_qp(1.0, c, A, b, torch.zeros(d, dtype=F64))
    assert res.success and all(h["min_slack"] > 0 for h in res.history)


# ----------------------------------------------------------------------------- statuses and edge cases
def test_iteration_limit_is_a_status_not_an_exception():
    rng = np.random.default_rng(4)
    c, A, b = torch.tensor(rng.normal(size=20)), torch.tensor(rng.normal(size=(5, 20))), t(*([0.1] * 5))
    res = InteriorPointSolver(max_iter=1).solve_qp(1.0, c, A, b)
    assert res.status is SolverStatus.ITERATION_LIMIT and not res.success
    assert "max_iter=1" in res.message and bool(torch.isfinite(res.x).all())


@pytest.mark.parametrize(
    ("A", "b", "rows"),
    [
        ([[0.0, 0.0]], [-1.0], "[0]"),  # a zero row with b < 0
        ([[1.0, 0.0], [0.0, 1.0], [-2.0, 0.0]], [-1.0, 5.0, -3.0], "[0, 2]"),  # x0 <= -1 and x0 >= 1.5
        ([[1.0, 1.0]], [-math.inf], "[0]"),  # b = -inf
    ],
)
def test_infeasible_names_the_conflicting_rows(A, b, rows):
    res = InteriorPointSolver().solve_qp(1.0, t(1.0, 1.0), torch.tensor(A, dtype=F64), torch.tensor(b, dtype=F64))
    assert res.status is SolverStatus.INFEASIBLE and not res.success
    assert rows in res.message, res.message


def test_empty_interior_is_reported_infeasible_with_its_rows():
    # x0 <= 0 and -x0 <= 0: feasible only on a hyperplane, no strictly feasible point
    A = t(1.0, 0.0, -1.0, 0.0).reshape(2, 2)
    res = InteriorPointSolver().solve_qp(1.0, t(1.0, 1.0), A, t(0.0, 0.0))
    assert res.status is SolverStatus.INFEASIBLE and "[0, 1]" in res.message


@pytest.mark.parametrize(
    "H",
    [-1.0, 0.0, t(1.0, 0.0), t(1.0, 2.0, 2.0, 1.0).reshape(2, 2), lambda v: -v],
    ids=["negative_scalar", "zero_scalar", "zero_diagonal", "indefinite_dense", "negative_operator"],
)
def test_not_convex(H):
    res = InteriorPointSolver().solve_qp(H, t(1.0, 1.0), t(1.0, 1.0).reshape(1, 2), t(1.0))
    assert res.status is SolverStatus.NOT_CONVEX, res.message
    assert "positive definite" in res.message and torch.isnan(res.x).all()


@pytest.mark.parametrize(
    ("field", "value", "needle"),
    [("c", t(math.nan, 1.0), "c holds 1"), ("c", t(math.inf, 1.0), "c holds 1"),
     ("A", t(1.0, math.nan).reshape(1, 2), "A holds"), ("b", t(math.nan), "b holds NaN"),
     ("x0", t(0.0, math.nan), "x0 holds"), ("H", t(1.0, math.nan), "diagonal H holds NaN")],
)
def test_non_finite_input_is_reported(field, value, needle):
    args = {"H": 1.0, "c": t(1.0, 1.0), "A": t(1.0, 1.0).reshape(1, 2), "b": t(1.0), "x0": None}
    args[field] = value
    res = InteriorPointSolver().solve_qp(**args)
    assert res.status is SolverStatus.INVALID_INPUT and needle in res.message
    assert torch.isnan(res.x).all()  # NaN x only together with a status that says so


def test_numerically_singular_hessian_is_a_numerical_error():
    res = InteriorPointSolver().solve_qp(t(1e-320, 1.0), t(1.0, 1.0), t(1.0, 1.0).reshape(1, 2), t(1.0))
    assert res.status is SolverStatus.NUMERICAL_ERROR and "singular" in res.message, res.message


def test_plus_inf_rows_are_inactive_and_m_zero_is_unconstrained():
    c = t(-1.0, 2.0)
    none = InteriorPointSolver().solve_qp(t(2.0, 4.0), c)
    assert none.success and none.x.tolist() == [0.5, -0.5] and none.lam.numel() == 0
    inf_row = InteriorPointSolver().solve_qp(t(2.0, 4.0), c, t(1.0, 0.0).reshape(1, 2), t(math.inf))
    assert inf_row.success and torch.allclose(inf_row.x, none.x) and float(inf_row.lam[0]) == 0.0


def test_duplicate_rows_share_one_multiplier():
    c = t(-2.0, -2.0)
    single = InteriorPointSolver(tol=1e-10).solve_qp(1.0, c, t(1.0, 1.0).reshape(1, 2), t(1.0))
    dup = InteriorPointSolver(tol=1e-10).solve_qp(1.0, c, t(1.0, 1.0, 1.0, 1.0, 2.0, 2.0).reshape(3, 2), t(1.0, 1.0, 2.0))
    assert dup.success and torch.allclose(dup.x, single.x, atol=1e-8)
    # multipliers are not unique; their combined force on x is
    combined = float(dup.lam[0] + dup.lam[1] + 2 * dup.lam[2])
    assert abs(combined - float(single.lam[0])) <= 1e-7


def test_zero_gradient_gives_the_origin_or_its_projection():
    A = t(1.0, 0.0).reshape(1, 2)
    inside = InteriorPointSolver(tol=1e-10).solve_qp(1.0, t(0.0, 0.0), A, t(1.0))
    assert inside.success and inside.x.abs().max() <= 1e-8 and float(inside.lam[0]) <= 1e-8
    outside = InteriorPointSolver(tol=1e-10).solve_qp(1.0, t(0.0, 0.0), A, t(-1.0))
    assert outside.success and torch.allclose(outside.x, t(-1.0, 0.0), atol=1e-8)


def test_float32_in_float32_out_and_matches_float64():
    rng = np.random.default_rng(5)
    c, A, b = rng.normal(size=100), rng.normal(size=(4, 100)), rng.uniform(0.1, 1.0, size=4)
    r64 = InteriorPointSolver().solve_qp(1.0, torch.tensor(c), torch.tensor(A), torch.tensor(b))
    r32 = InteriorPointSolver().solve_qp(1.0, torch.tensor(c, dtype=torch.float32),
                                         torch.tensor(A, dtype=torch.float32), torch.tensor(b, dtype=torch.float32))
    assert r32.x.dtype == torch.float32 and r32.lam.dtype == torch.float32 and r32.success
    assert torch.allclose(r32.x.double(), r64.x, atol=1e-5)


def test_operator_hessian_uses_hessian_vector_products_only():
    rng = np.random.default_rng(6)
    d, m = 300, 4
    diag = torch.tensor(rng.uniform(0.5, 3.0, size=d))
    calls = []

    def hvp(v):
        assert v.shape == (d,)  # never a matrix
        calls.append(1)
        return diag * v

    c, A, b = torch.tensor(rng.normal(size=d)), torch.tensor(rng.normal(size=(m, d))), t(*([0.1] * m))
    via_op = InteriorPointSolver(tol=1e-10).solve_qp(hvp, c, A, b)
    via_diag = InteriorPointSolver(tol=1e-10).solve_qp(diag, c, A, b)
    assert via_op.success and torch.allclose(via_op.x, via_diag.x, atol=1e-7)
    assert len(calls) > 0


def test_deterministic_bits():
    rng = np.random.default_rng(7)
    args = (1.0, torch.tensor(rng.normal(size=500)), torch.tensor(rng.normal(size=(8, 500))),
            torch.tensor(rng.normal(size=8)))
    r1 = InteriorPointSolver().solve_qp(*args)
    r2 = InteriorPointSolver().solve_qp(*args)
    assert torch.equal(r1.x, r2.x) and torch.equal(r1.lam, r2.lam) and r1.nit == r2.nit


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [({"c": torch.zeros(2, 2, dtype=F64)}, "c must be a 1-D tensor"),
     ({"A": torch.zeros(1, 3, dtype=F64)}, "A must have shape (m, 2)"),
     ({"b": torch.zeros(2, dtype=F64)}, "b must have shape (1,)"),
     ({"x0": torch.zeros(3, dtype=F64)}, "x0 must have shape (2,)"),
     ({"H": torch.zeros(3, dtype=F64)}, "diagonal H has shape (3,)"),
     ({"H": torch.eye(3, dtype=F64)}, "dense H has shape (3, 3)"),
     ({"H": "identity"}, "H must be a float"),
     ({"b": None}, "A and b must be given together")],
)
def test_wrong_shapes_raise_one_line_value_errors(kwargs, needle):
    args = {"H": 1.0, "c": t(1.0, 1.0), "A": t(1.0, 1.0).reshape(1, 2), "b": t(1.0), "x0": None}
    args.update(kwargs)
    with pytest.raises(ValueError) as err:
        InteriorPointSolver().solve_qp(**args)
    assert needle in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize(("kwargs", "needle"), [({"schedule": "fast"}, "schedule='fast'"),
                                                ({"tol": -1.0}, "tol=-1.0"), ({"eta_theta": 2.0}, "eta_theta=2.0"),
                                                ({"max_iter": 0}, "max_iter=0")])
def test_bad_solver_settings_raise(kwargs, needle):
    with pytest.raises(ValueError, match=needle.replace("(", r"\(")):
        InteriorPointSolver(**kwargs)
