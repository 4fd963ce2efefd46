"""CAPO's update step: continuous in the constraint data, and inside the KL bound as measured."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from capo_rl.modules import GaussianPolicy
from capo_rl.objectives import CAPOLoss
from capo_rl.objectives.capo import KL_RTOL, inner_start, solve_in_span
from capo_rl.optim import InteriorPointSolver, SolverStatus

from .press_bandit import press_batch

NEIGHBOUR_GAP = 1e-3
"""Neighbouring limits of the sweeps (the issue's acceptance: <= 10% change in step length between them)."""
MAX_RELATIVE_CHANGE = 0.10


def capo_subproblem(schedule: str, c: torch.Tensor, P: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The step CAPOLoss.step takes on eq. 20 (H = I): the solver from inner_start, in the span of c and P."""
    res = solve_in_span(InteriorPointSolver(schedule=schedule), c, P, b, x0=inner_start(c, P, b))
    assert res.status in (SolverStatus.SOLVED, SolverStatus.ITERATION_LIMIT), res.message
    return res.x


@pytest.mark.parametrize("schedule", ["paper", "converged"])
@pytest.mark.parametrize("scale", [2.0, 0.5, -0.3], ids=["free", "cut", "infeasible_start"])
def test_solving_in_the_span_is_solving_in_the_whole_space(schedule, scale):
    """The iterates never leave span(c, P): the reduced solve returns the full-space solver's step (the
    paper schedule's ten fixed steps included), its multipliers and its status."""
    generator = torch.Generator().manual_seed(7)
    d = 300
    c = torch.randn(d, generator=generator, dtype=torch.float64)
    P = torch.randn(4, d, generator=generator, dtype=torch.float64)
    b = (P @ -c).abs() * scale + (0.05 if scale > 0 else -0.05)  # scale < 0: every row violated at D = 0
    solver = InteriorPointSolver(schedule=schedule)
    x0 = inner_start(c, P, b)
    full = solver.solve_qp(1.0, c, P, b, x0=x0)
    reduced = solve_in_span(solver, c, P, b, x0=x0)
    assert reduced.status == full.status and reduced.nit == full.nit
    torch.testing.assert_close(reduced.x, full.x, atol=1e-9 * float(full.x.norm()), rtol=0)
    torch.testing.assert_close(reduced.lam, full.lam, atol=1e-9 * (1 + float(full.lam.abs().max())), rtol=0)


def one_row_case() -> tuple[torch.Tensor, torch.Tensor]:
    """The issue's case: H = I, a free step -c of length 1 with p^T (-c) = 0.713 (|p| = 1)."""
    c = torch.zeros(6, dtype=torch.float64)
    c[0] = -1.0
    p = torch.zeros(6, dtype=torch.float64)
    p[0], p[1] = 0.713, (1 - 0.713 ** 2) ** 0.5
    return c, p[None]


@pytest.mark.parametrize("slack", [1e-3, 0.02, -0.05], ids=["at_boundary", "near_boundary", "recovery"])
def test_the_paper_schedule_stalls_where_the_constraint_binds_and_the_converged_one_slides_along_it(slack):
    """Why the standard preset solves eq. 20 to tolerance: with the row binding at the start (a small slack, or a
    violated row), the paper's ten fixed interior-point steps from :func:`inner_start` stay near the boundary point
    they start from and make under a third of the objective's decrease that the exact projection makes (closed
    form: D = -c - max(0, (p^T(-c) - b) / |p|^2) p); both keep the row."""
    c, P = one_row_case()
    p, b = P[0], torch.tensor([slack], dtype=torch.float64)
    exact = -c - max(0.0, (float(p @ -c) - slack) / float(p @ p)) * p
    paper, converged = (capo_subproblem(schedule, c, P, b) for schedule in ("paper", "converged"))
    torch.testing.assert_close(converged, exact, atol=1e-6, rtol=0)

    def decrease(step: torch.Tensor) -> float:  # of the eq. 20 objective c^T D + 1/2 |D|^2 from D = 0
        return -float(c @ step + 0.5 * step @ step)

    assert decrease(paper) < decrease(exact) / 3, (decrease(paper), decrease(exact))
    assert float(p @ paper) <= slack + 1e-6 and float(p @ converged) <= slack + 1e-6


@pytest.mark.parametrize("schedule", ["paper", "converged"])
def test_the_step_length_is_continuous_as_one_limit_crosses_the_free_step(schedule):
    c, P = one_row_case()
    limits = np.arange(0.60, 0.80, NEIGHBOUR_GAP)
    lengths = np.array([float(capo_subproblem(schedule, c, P, torch.tensor([b], dtype=torch.float64)).norm())
                        for b in limits])
    changes = np.abs(np.diff(lengths)) / lengths[:-1]
    assert changes.max() <= MAX_RELATIVE_CHANGE, (limits[changes.argmax()], changes.max())
    # the case the issue measured: b = 0.712 vs 0.714 gave 0.091 vs 1.0 with the old start at 0
    near = {round(b, 3): n for b, n in zip(limits, lengths, strict=True)}
    assert near[0.712] > 0.95 and near[0.714] > 0.95


def test_the_converged_step_matches_the_one_row_closed_form_through_the_boundary():
    """Independent oracle: min 1/2|D|^2 + c^T D s.t. p^T D <= b has D = -c - max(0, (p^T(-c) - b) / |p|^2) p."""
    c, P = one_row_case()
    p = P[0]
    for b in np.arange(0.60, 0.80, 0.01):
        expected = -c - max(0.0, (float(p @ -c) - b) / float(p @ p)) * p
        got = capo_subproblem("converged", c, P, torch.tensor([b], dtype=torch.float64))
        torch.testing.assert_close(got, expected, atol=1e-6, rtol=0)


@pytest.mark.parametrize("schedule", ["paper", "converged"])
def test_the_step_length_is_continuous_for_a_random_four_row_case(schedule):
    generator = torch.Generator().manual_seed(4)
    d = 20
    c = torch.randn(d, generator=generator, dtype=torch.float64)
    c = c / c.norm()
    P = torch.randn(4, d, generator=generator, dtype=torch.float64)
    towards = (P @ -c).clamp_min(0.0)  # how far the free step moves towards each row
    # scale every limit from above the free step (s = 1.5) down to a tenth of it: first no row, then one,
    # then several cut the free step; neighbouring limits differ by at most NEIGHBOUR_GAP
    scales = np.arange(0.1, 1.5, NEIGHBOUR_GAP / float(towards.max()))
    lengths = np.array([float(capo_subproblem(schedule, c, P, towards * s + 0.05).norm()) for s in scales])
    changes = np.abs(np.diff(lengths)) / lengths[:-1]
    assert changes.max() <= MAX_RELATIVE_CHANGE, changes.max()
    assert lengths.max() > 0.99 and lengths.min() < 0.9  # the sweep does cross the boundary


def _independent_kl(old_loc, old_scale, policy, observation) -> float:
    """Mean KL(pi_old || pi_new) over the batch's observations, by torch.distributions (not the loss's own code)."""
    with torch.no_grad():
        new = policy.get_dist(TensorDict({"observation": observation}, batch_size=observation.shape[:-1]))
        old = torch.distributions.Normal(old_loc, old_scale)
        kl = torch.distributions.kl_divergence(old, torch.distributions.Normal(new.mean, new.stddev))
    return float(kl.sum(-1).mean())


def test_every_accepted_step_is_inside_the_kl_bound_as_measured():
    """A hidden layer and a learned std make the KL's quadratic model (eq. 17) undershoot: the safeguard shrinks those steps."""
    torch.manual_seed(0)
    delta = 0.05
    policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=(16,), init_mean=0.5, init_std=0.3, learn_std=True)
    loss = CAPOLoss(policy, cost_limit=1.0, delta=delta, schedule="paper")
    backtracked = 0
    for _ in range(30):
        batch = press_batch(policy, 128)
        observation = batch["observation"]
        with torch.no_grad():
            before = policy.get_dist(TensorDict({"observation": observation}, batch_size=observation.shape[:-1]))
            loc, scale = before.mean.clone(), before.stddev.clone()
        info = loss.step(batch)
        assert _independent_kl(loc, scale, policy, observation) <= delta * (1 + KL_RTOL)
        if int(info["kl_backtracks"]) > 0:
            backtracked += 1
            assert "to keep the measured KL <= delta" in info["solver_message"]
    assert backtracked >= 1  # the case exists: without the safeguard these steps passed delta


def test_step_under_no_grad_is_a_clear_error():
    policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=(), init_mean=0.5, init_std=0.3, learn_std=False)
    loss = CAPOLoss(policy, cost_limit=1.0)
    batch = press_batch(policy, 8)
    with torch.no_grad(), pytest.raises(RuntimeError, match=r"^CAPOLoss.step differentiates .* outside torch.no_grad"):
        loss.step(batch)
