"""TRPO and CPO: the CPO cases against closed forms (and a generic NLP solver), the press bandit."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from capo_rl.objectives.cpo import CPOCase, CPOLoss, cpo_subproblem
from capo_rl.objectives.functional import flat_params
from capo_rl.objectives.trpo import TRPOLoss
from capo_rl.objectives.trust_region import importance_surrogate
from tests.objectives.press_bandit import LIMIT, mean_action, press_batch, press_policy

DELTA = 0.05
H_NP = np.array([[3.0, 0.5, 0.2], [0.5, 2.0, 0.3], [0.2, 0.3, 1.0]])  # a small explicit SPD "Fisher"
H_T = torch.tensor(H_NP)
G_NP = np.array([1.0, -0.5, 0.3])


def solve(g: np.ndarray, b: np.ndarray, c: float):
    return cpo_subproblem(torch.tensor(g), torch.tensor(b), c, lambda v: H_T @ v, DELTA)


def trpo_step(g: np.ndarray) -> np.ndarray:
    x = np.linalg.solve(H_NP, g)
    return -math.sqrt(2 * DELTA / (g @ x)) * x


def nlp_optimum(g: np.ndarray, b: np.ndarray, c: float) -> np.ndarray:
    """``min g^T D  s.t.  c + b^T D <= 0, 1/2 D^T H D <= delta`` by SLSQP: an oracle independent of the dual."""
    cons = [{"type": "ineq", "fun": lambda D: -(c + b @ D), "jac": lambda D: -b},
            {"type": "ineq", "fun": lambda D: DELTA - 0.5 * D @ H_NP @ D, "jac": lambda D: -H_NP @ D}]
    best = None
    for x0 in (np.zeros(3), -np.linalg.solve(H_NP, b) * 0.01, trpo_step(g) * 0.5):
        res = minimize(lambda D: g @ D, x0, jac=lambda D: g, constraints=cons, method="SLSQP",
                       options={"ftol": 1e-14, "maxiter": 500})
        ok = c + b @ res.x <= 1e-8 and 0.5 * res.x @ H_NP @ res.x <= DELTA + 1e-8
        if ok and (best is None or g @ res.x < g @ best):
            best = res.x
    assert best is not None
    return best


def test_feasible_unconstrained_trpo_step():
    b = np.array([0.2, 0.1, -0.4])
    sol = solve(G_NP, b, c=-10.0)
    assert sol.case is CPOCase.FEASIBLE_UNCONSTRAINED_TRPO_STEP
    np.testing.assert_allclose(sol.step.numpy(), trpo_step(G_NP), rtol=1e-10)
    assert sol.nu == 0.0


def test_zero_cost_gradient_is_the_trpo_step():
    sol = solve(G_NP, np.zeros(3), c=-0.01)
    assert sol.case is CPOCase.FEASIBLE_ZERO_COST_GRADIENT_TRPO_STEP
    np.testing.assert_allclose(sol.step.numpy(), trpo_step(G_NP), rtol=1e-10)


def test_infeasible_recovery_step():
    b = np.array([0.2, 0.1, -0.4])
    sol = solve(G_NP, b, c=10.0)
    assert sol.case is CPOCase.INFEASIBLE_RECOVERY
    p = np.linalg.solve(H_NP, b)
    np.testing.assert_allclose(sol.step.numpy(), -math.sqrt(2 * DELTA / (b @ p)) * p, rtol=1e-10)


def test_feasible_boundary_step_meets_both_constraints_with_equality():
    """Improving J raises the cost (b ~ -g) and the TRPO step would cross the limit: the dual step."""
    b = -G_NP + np.array([0.1, 0.2, -0.1])
    c = -0.02
    x, p = np.linalg.solve(H_NP, G_NP), np.linalg.solve(H_NP, b)
    q, r, s = G_NP @ x, G_NP @ p, b @ p
    assert c + b @ trpo_step(G_NP) > 0 and c * c / s <= 2 * DELTA  # the preconditions of the case
    sol = solve(G_NP, b, c)
    assert sol.case is CPOCase.FEASIBLE_BOUNDARY_DUAL_STEP and sol.nu > 0
    D = sol.step.numpy()
    assert abs(0.5 * D @ H_NP @ D - DELTA) <= 1e-7  # on the trust-region boundary ...
    assert abs(c + b @ D) <= 1e-7  # ... and on the linearized constraint boundary
    lam = math.sqrt((q - r * r / s) / (2 * DELTA - c * c / s))  # closed form (Achiam et al. 2017, App. 10.2)
    nu = (lam * c - r) / s
    np.testing.assert_allclose([sol.lam, sol.nu], [lam, nu], rtol=1e-6)
    np.testing.assert_allclose(D, -(x + nu * p) / lam, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(D, nlp_optimum(G_NP, b, c), atol=1e-5)


def test_feasible_boundary_case_with_an_inactive_constraint_is_the_trpo_step():
    b = G_NP + np.array([0.1, 0.0, 0.1])  # improving J lowers the cost: the constraint does not bind
    sol = solve(G_NP, b, c=-0.02)
    assert sol.case is CPOCase.FEASIBLE_BOUNDARY_DUAL_STEP and sol.nu == 0.0
    np.testing.assert_allclose(sol.step.numpy(), trpo_step(G_NP), rtol=1e-6)


def test_infeasible_dual_recovery_returns_to_the_linearized_feasible_set():
    b = np.array([0.5, 0.8, -0.3])
    c = 0.05
    s = b @ np.linalg.solve(H_NP, b)
    assert c * c / s <= 2 * DELTA
    sol = solve(G_NP, b, c)
    assert sol.case is CPOCase.INFEASIBLE_DUAL_RECOVERY
    D = sol.step.numpy()
    assert c + b @ D <= 1e-7 and 0.5 * D @ H_NP @ D <= DELTA + 1e-7
    np.testing.assert_allclose(D, nlp_optimum(G_NP, b, c), atol=1e-5)


def test_importance_surrogate_gradient_is_the_score_function_estimate():
    torch.manual_seed(0)
    log_prob = torch.randn(5, 3, requires_grad=True)
    mask = torch.ones(5, 3, dtype=torch.bool)
    psi = torch.randn(5)
    grad = torch.autograd.grad(importance_surrogate(log_prob, log_prob.detach(), psi, mask), log_prob)[0]
    torch.testing.assert_close(grad, psi[:, None].expand(5, 3) / 5)


def test_bad_settings_raise():
    policy = press_policy()
    with pytest.raises(ValueError, match="delta=0"):
        TRPOLoss(policy, delta=0)
    with pytest.raises(ValueError, match="damping=-1"):
        TRPOLoss(policy, damping=-1)
    with pytest.raises(ValueError, match="cg_iters=0"):
        CPOLoss(policy, cost_limit=LIMIT, cg_iters=0)
    with pytest.raises(ValueError, match="backtrack_decay=1"):
        CPOLoss(policy, cost_limit=LIMIT, backtrack_decay=1)
    with pytest.raises(ValueError, match="exactly one constraint"):
        CPOLoss(policy, cost_limit=[1.0, 2.0])


def test_steps_report_diagnostics_and_forward_is_pure():
    torch.manual_seed(3)
    policy = press_policy()
    loss = CPOLoss(policy, cost_limit=LIMIT, gamma=1.0, baseline=True)
    td = press_batch(policy, 64)
    before = flat_params(loss.params_list).clone()
    loss(td)
    assert torch.equal(before, flat_params(loss.params_list))
    info = loss.step(td)
    assert {"lambda", "nu", "kl", "cost_value", "step_norm"} <= set(info.keys())
    assert info["case"] in CPOCase.__members__ and info["solver_status"] == "ACCEPTED"
    assert float(info["kl"]) <= DELTA and float(info["step_norm"]) > 0
    info = TRPOLoss(policy, gamma=1.0).step(td)
    assert {"kl", "cost_value", "step_norm"} <= set(info.keys())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cpo_learns_the_constrained_optimum_of_the_press_bandit(seed):
    torch.manual_seed(seed)
    policy = press_policy()
    loss = CPOLoss(policy, cost_limit=LIMIT, delta=DELTA, gamma=1.0, baseline=True)
    history = []
    for _ in range(40):
        loss.step(press_batch(policy, 256))
        history.append(mean_action(policy))
    tail = np.array(history[-10:])
    assert abs(tail.mean() - LIMIT) <= 0.05 * LIMIT, history[-10:]  # within 5% of mu* = 1
    assert history[-1] <= 1.05 * LIMIT, history[-10:]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_trpo_heads_for_the_unconstrained_optimum(seed):
    torch.manual_seed(seed)
    policy = press_policy()
    loss = TRPOLoss(policy, delta=DELTA, gamma=1.0, baseline=True)
    for _ in range(30):
        loss.step(press_batch(policy, 256))
    assert mean_action(policy) > 1.5 * LIMIT


def test_parallel_gradients_give_the_finite_boundary_step():
    """g = -2 b (a one-dimensional problem: A = q - r^2/s = 0, lambda* = 0): D = -(c/s) p, not a blow-up."""
    b = np.array([0.5, 0.8, -0.3])
    c = -0.01
    sol = solve(-2.0 * b, b, c)
    p = np.linalg.solve(H_NP, b)
    assert sol.case is CPOCase.FEASIBLE_BOUNDARY_DUAL_STEP
    np.testing.assert_allclose(sol.step.numpy(), -(c / (b @ p)) * p, rtol=1e-6, atol=1e-9)
