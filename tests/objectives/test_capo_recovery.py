"""CAPO's recovery step (``recovery="kl_bound"``): against scipy on the small problem, and CPO's step on a policy.

Oracle: the trust-region problem CPO solves (Achiam et al. 2017, eq. 10-14), here with ``m`` rows and solved by
scipy's SLSQP: ``min c^T y s.t. 1/2 ||y||^2 <= delta, R y <= b``; where that set is empty, the shortest point of
``R y <= b`` (scipy again) scaled to the bound's radius.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from capo_rl.objectives import CAPOLoss
from capo_rl.objectives.capo import FISHER_DAMPING, ReducedQP, kl_bounded_step
from capo_rl.objectives.functional import flat_params
from capo_rl.optim import InteriorPointSolver

from .test_capo_fisher import DELTA, exact_fisher, setup

F64 = torch.float64


def trust_region_oracle(c: np.ndarray, R: np.ndarray, b: np.ndarray, delta: float) -> np.ndarray:
    """``argmin c^T y`` over ``1/2 ||y||^2 <= delta`` and ``R y <= b`` by SLSQP; CPO's recovery where that is empty."""
    shortest = minimize(lambda y: 0.5 * y @ y, np.zeros(c.size), jac=lambda y: y, method="SLSQP",
                        constraints=[{"type": "ineq", "fun": lambda y: b - R @ y, "jac": lambda y: -R}],
                        options={"ftol": 1e-14, "maxiter": 500}).x
    if 0.5 * shortest @ shortest >= delta:
        return shortest * np.sqrt(2 * delta / (shortest @ shortest))
    cons = [{"type": "ineq", "fun": lambda y: b - R @ y, "jac": lambda y: -R},
            {"type": "ineq", "fun": lambda y: delta - 0.5 * y @ y, "jac": lambda y: -y}]
    return minimize(lambda y: c @ y, shortest, jac=lambda y: c, method="SLSQP", constraints=cons,
                    options={"ftol": 1e-14, "maxiter": 500}).x


def random_problem(seed: int, rows: int, violation: float):
    """``r = 5`` coordinates, ``rows`` constraints all violated at 0 by ``violation`` times their row norm; ``c`` of
    the length eq. 17 gives (``1/2 ||c||^2 = delta``) and pointing against the rows, so the free step makes it worse."""
    gen = np.random.default_rng(seed)
    R = gen.standard_normal((rows, 5))
    c = R.sum(axis=0) + 0.5 * gen.standard_normal(5)  # descending c raises every row: reward and cost in conflict
    delta = 0.3
    c = c * np.sqrt(2 * delta) / np.linalg.norm(c)
    b = -violation * np.linalg.norm(R, axis=1)
    return c, R, b, delta


@pytest.mark.parametrize("rows", [1, 2, 3])
@pytest.mark.parametrize("violation", [0.1, 0.3, 2.0], ids=["slight", "moderate", "beyond_the_bound"])
def test_the_recovery_step_is_the_trust_region_optimum(rows, violation):
    """Where the bound's ball meets every linearized row the step is the best point of that intersection (CPO's
    feasible case, ``m`` rows); where it does not, the shortest step into the rows scaled to the ball's edge."""
    c, R, b, delta = random_problem(seed=10 * rows + int(10 * violation), rows=rows, violation=violation)
    qp = ReducedQP(torch.tensor(c, dtype=F64), torch.tensor(R, dtype=F64), torch.tensor(b, dtype=F64), lambda y: y)
    res, scale, note = kl_bounded_step(qp, InteriorPointSolver(schedule="converged"), delta,
                                       lambda y: 0.5 * float(y @ y))
    expected = trust_region_oracle(c, R, b, delta)
    y = res.x.numpy()
    assert 0.5 * y @ y <= delta * (1 + 1e-9)
    radius = np.sqrt(2 * delta)
    np.testing.assert_allclose(y, expected, atol=3e-3 * radius)
    if violation == 2.0:  # no point of the ball meets the rows: all of it goes to the constraints
        assert scale == 0.0 and "shortest step" in note
        assert abs(np.linalg.norm(y) - radius) < 1e-9 * radius
    else:
        assert 0.0 < scale < 1.0 and "eta scaled" in note
        assert np.all(R @ y <= b + 1e-9)  # every linearized constraint met
        assert c @ y <= c @ expected + 1e-3 * radius * np.linalg.norm(c)  # and the objective within 0.1% of the best


def test_a_step_already_inside_the_bound_is_kept():
    """A violated row that eq. 20's own step repairs within the bound: nothing to change (``scale = 1``)."""
    qp = ReducedQP(torch.tensor([0.1, 0.0], dtype=F64), torch.tensor([[0.0, 1.0]], dtype=F64),
                   torch.tensor([-0.2], dtype=F64), lambda y: y)
    solver = InteriorPointSolver(schedule="converged")
    res, scale, note = kl_bounded_step(qp, solver, 1.0, lambda y: 0.5 * float(y @ y))
    assert scale == 1.0 and note == ""
    torch.testing.assert_close(res.x, qp.solve(solver).x)


@pytest.mark.parametrize("case", ["intersecting", "beyond_the_bound"])
def test_capo_recovers_as_cpo_does_in_the_fisher_metric(case):
    """A linear-Gaussian policy whose batch violates the cost limit so far that eq. 20's step at eq. 17's eta
    leaves the KL bound (``F`` the closed form, damped as the step's metric is). With ``recovery="kl_bound"`` CAPO
    takes CPO's step, ``max -g^T D`` over ``1/2 D^T H D <= delta`` and ``p^T D <= -(J_C - d)``, or CPO's pure
    recovery ``-sqrt(2 delta / p^T H^-1 p) H^-1 p``; the rule it replaced (``scale``) shrinks the constraint's part
    of the step with the reward's and predicts a smaller decrease."""
    _, _, td, g, P, J_C = setup(cost_limit=1e6)
    H = exact_fisher(td) + FISHER_DAMPING * np.eye(3)
    p = P[0]
    Hp = np.linalg.solve(H, p)
    reach = np.sqrt(2 * DELTA * (p @ Hp))  # the largest decrease of p^T D inside the bound
    excess = 0.8 * reach if case == "intersecting" else 3.0 * reach
    L = np.linalg.cholesky(H)  # y = L^T D: the bound is 1/2 ||y||^2 <= delta
    Linv = np.linalg.inv(L)
    y = trust_region_oracle(Linv @ g, (Linv @ p)[None], np.array([-excess]), DELTA)
    expected = np.linalg.solve(L.T, y)
    steps, predicted, messages = {}, {}, {}
    for rule in ("kl_bound", "scale"):
        policy, loss, td, *_ = setup(cost_limit=J_C - excess)
        loss.recovery = rule
        theta = flat_params(loss.params_list).double().numpy()
        info = loss.step(td)
        steps[rule] = flat_params(loss.params_list).double().numpy() - theta
        predicted[rule] = float(info["predicted_cost"][0])
        messages[rule] = info["solver_message"]
        assert bool(info["recovery"]) and float(info["kl"]) <= DELTA * (1 + 1e-4)
    np.testing.assert_allclose(steps["kl_bound"], expected, rtol=0, atol=5e-3 * np.linalg.norm(expected))
    if case == "beyond_the_bound":
        np.testing.assert_allclose(steps["kl_bound"], -np.sqrt(2 * DELTA / (p @ Hp)) * Hp, rtol=0,
                                   atol=1e-3 * np.linalg.norm(expected))
        assert predicted["kl_bound"] <= J_C - reach * (1 - 1e-3)  # the largest decrease the bound allows
    else:
        assert "eta scaled" in messages["kl_bound"]
        assert predicted["kl_bound"] <= J_C - excess + 1e-6 * abs(J_C)  # the linearized limit reached
    assert predicted["kl_bound"] < predicted["scale"] - 1e-2 * reach


@pytest.mark.parametrize("metric", ["euclidean", "fisher"])
def test_the_paper_schedule_recovers_too(metric):
    """The paper schedule (ten fixed interior-point steps) on a batch far above its limit: a recovery step is taken,
    inside the KL bound, and lowers the linearized cost (its shortest-step QP is solved to tolerance: from eta = 0
    the fixed steps' Newton system was singular and no step was taken)."""
    _, _, td, g, P, J_C = setup(cost_limit=1e6)
    policy, loss, td, *_ = setup(cost_limit=J_C - 5.0)
    loss = CAPOLoss(policy, cost_limit=J_C - 5.0, delta=DELTA, schedule="paper", metric=metric)
    info = loss.step(td)
    assert float(info["step_norm"]) > 0 and "recovery" in info["solver_message"], info["solver_message"]
    assert float(info["kl"]) <= DELTA * (1 + 1e-4) and float(info["predicted_cost"][0]) < J_C
