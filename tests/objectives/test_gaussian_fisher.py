"""The exact Gaussian Fisher against the dense Hessian of the mean KL (autograd), and its inverse against a dense
solve (numpy)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from capo_rl.modules import GaussianPolicy, RunningNorm
from capo_rl.objectives import CPOLoss
from capo_rl.objectives.base import detached_gaussian
from capo_rl.objectives.functional import fisher_vector_product, mean_kl
from capo_rl.objectives.gaussian_fisher import MAX_GRAM_ROWS, ExactGaussianFisher, GaussianFisherProduct


def _policy(obs_dim, action_dim, normalizer=None, learn_std=True, image=False):
    torch.manual_seed(3)
    shape = (1, 3, obs_dim // 3) if image else obs_dim
    policy = GaussianPolicy(shape, action_dim, hidden=(6, 5), activation="tanh", init_std=0.7, learn_std=learn_std,
                            mean_init="random", normalizer=normalizer)
    with torch.no_grad():
        policy.module[0].module.log_std.add_(torch.linspace(-0.3, 0.2, action_dim))
    return policy


def _dense_fisher(policy, obs):
    """The Hessian of the mean KL at the current parameters, by autograd on the flat parameter vector (float64)."""
    net = policy.module[0].module  # obs -> (loc, scale)
    named = [(name, p) for name, p in net.named_parameters() if p.requires_grad]
    assert [p for _, p in named] == [p for p in policy.parameters() if p.requires_grad]
    buffers = {name: b.double() for name, b in net.named_buffers()}
    flat0 = torch.cat([p.detach().reshape(-1) for _, p in named]).double()
    obs = obs.double()
    fixed = {name: p.detach().double() for name, p in net.named_parameters() if not p.requires_grad}

    def params_of(flat):
        out, i = {}, 0
        for name, p in named:
            out[name] = flat[i:i + p.numel()].reshape(p.shape)
            i += p.numel()
        return {**out, **fixed, **buffers}

    with torch.no_grad():
        loc0, scale0 = torch.func.functional_call(net, params_of(flat0), (obs,))
    old = torch.distributions.Independent(torch.distributions.Normal(loc0, scale0), 1)

    def kl(flat):
        loc, scale = torch.func.functional_call(net, params_of(flat), (obs,))
        return torch.distributions.kl_divergence(old, torch.distributions.Independent(
            torch.distributions.Normal(loc, scale), 1)).mean()

    return torch.autograd.functional.hessian(kl, flat0), [p for _, p in named]


@pytest.mark.parametrize("action_dim, learn_std, normalized, image", [(1, True, False, True), (3, True, True, False),
                                                                      (2, False, False, False)])
def test_the_operator_and_the_product_are_the_dense_kl_hessian_and_the_solve_its_inverse(action_dim, learn_std, normalized,
                                                                                          image):
    obs_dim, n, damping = 6, 9, 0.1
    norm = None
    if normalized:
        norm = RunningNorm((obs_dim,))
        norm.update(torch.randn(50, obs_dim) * 3 + 1)
    policy = _policy(obs_dim, action_dim, norm, learn_std, image)
    obs = torch.randn(n, 1, 3, obs_dim // 3) if image else torch.randn(n, obs_dim)
    dense, params = _dense_fisher(policy, obs)
    fisher = ExactGaussianFisher.of(policy, obs, params, damping)
    assert fisher is not None and fisher.dim == dense.shape[0]
    torch.manual_seed(11)
    for _ in range(3):
        v = torch.randn(fisher.dim)
        expected = (dense @ v.double() + damping * v.double()).float()
        torch.testing.assert_close(fisher.matvec(v), expected, rtol=1e-4, atol=1e-5)
        solved = np.linalg.solve(dense.numpy() + damping * np.eye(fisher.dim), v.double().numpy())
        torch.testing.assert_close(fisher.solve(v), torch.from_numpy(solved).float(), rtol=1e-3, atol=1e-4)
        # the undamped KL's form between solved directions, from the Gram alone (CAPO's step_length="undamped")
        pair = torch.stack([v, torch.randn(fisher.dim)])
        both = np.linalg.solve(dense.numpy() + damping * np.eye(fisher.dim), pair.double().numpy().T)
        expected_gram = torch.from_numpy(both.T @ dense.numpy() @ both)
        torch.testing.assert_close(fisher.solved_gram(pair), expected_gram, rtol=1e-3, atol=1e-6)
        torch.testing.assert_close(fisher.solved_gram(pair, fisher.u_rows(pair)), expected_gram, rtol=1e-3, atol=1e-6)
        # conjugate gradient's product on larger batches (GaussianFisherProduct): the same Hessian, undamped
        product = GaussianFisherProduct.of(policy, obs, params)
        torch.testing.assert_close(product(v), (dense @ v.double()).float(), rtol=1e-4, atol=1e-5)
        # the step length's v^T F v by one forward-mode pass (CAPO's g^T F g): the same dense Hessian's form
        assert product.quadratic_form(v) == pytest.approx(float(v.double() @ dense @ v.double()), rel=1e-4)


def test_a_policy_outside_its_reach_is_left_to_conjugate_gradient():
    policy = _policy(6, 2)
    params = [p for p in policy.parameters() if p.requires_grad]
    assert ExactGaussianFisher.of(policy, torch.randn(MAX_GRAM_ROWS // 2 + 1, 6), params, 0.1) is None  # Gram too big
    assert ExactGaussianFisher.of(policy, torch.randn(4, 6), params, 0.0) is None  # no damping: no exact inverse
    squashed = GaussianPolicy(6, 2, hidden=(4,), action_bounds=(-1.0, 1.0))
    assert ExactGaussianFisher.of(squashed, torch.randn(4, 6), list(squashed.parameters()), 0.1) is None


def test_capo_in_the_fisher_metric_takes_the_conjugate_gradient_step_with_the_exact_inverse(monkeypatch):
    """One CAPO update (metric="fisher", a binding cost row) on a two-hidden-layer policy: the exact operator's step
    equals the one conjugate gradient reaches with many iterations on Fisher-vector products."""
    import capo_rl.objectives.capo as capo_module
    from capo_rl.objectives import CAPOLoss
    from capo_rl.objectives.functional import flat_params

    def one_step(exact: bool, cg_iters: int = 10):
        policy = _policy(6, 1)
        gen = torch.Generator().manual_seed(5)
        obs = torch.randn(24, 5, 6, generator=gen)
        td = TensorDict({"observation": obs}, batch_size=[24, 5])
        with torch.no_grad():
            td = policy(td)
        td["next"] = TensorDict({"reward": -(td["action"] - obs[..., :1]) ** 2, "cost": td["action"].abs()},
                                batch_size=[24, 5])
        if not exact:
            monkeypatch.setattr(ExactGaussianFisher, "of", classmethod(lambda cls, *a, **k: None))
            monkeypatch.setattr(capo_module, "FISHER_CG_ITERS", cg_iters)
        loss = CAPOLoss(policy, cost_limit=0.5, delta=0.02, schedule="converged", metric="fisher")
        before = flat_params(loss.params_list)
        info = loss.step(td)
        monkeypatch.undo()
        return flat_params(loss.params_list) - before, info

    exact_step, info = one_step(True)
    cg_step, _ = one_step(False, cg_iters=200)
    assert info["solver_status"] == "SOLVED" and float(exact_step.norm()) > 0
    torch.testing.assert_close(exact_step, cg_step, rtol=2e-3, atol=2e-5)


def test_inverse_gram_and_quantile_rows_match_the_dense_fisher_and_autograd():
    """``V F^-1 V^T`` against a dense solve; the set-point rows read off the factors against autograd's gradients of
    ``mu_j(s) + z sigma_j``, and their ``U`` images against the per-vector product."""
    from capo_rl.objectives.action_bound import ActionQuantileBound

    n, damping, component, z = 9, 0.1, 1, 0.8
    policy = _policy(6, 2)
    obs = torch.randn(n, 6, generator=torch.Generator().manual_seed(4))
    dense, params = _dense_fisher(policy, obs)
    fisher = ExactGaussianFisher.of(policy, obs, params, damping)
    V = torch.randn(4, fisher.dim, generator=torch.Generator().manual_seed(5))
    inverse = np.linalg.solve(dense.numpy() + damping * np.eye(fisher.dim), V.double().numpy().T)
    torch.testing.assert_close(fisher.inverse_gram(V), torch.from_numpy(V.double().numpy() @ inverse),
                               rtol=1e-4, atol=1e-5)

    states = torch.tensor([0, 4, 7])
    rows, u = fisher.quantile_rows(states, component, z)
    td = TensorDict({"observation": obs[states]}, batch_size=[3])
    q = ActionQuantileBound(limit=0.0, z=z, component=component).quantiles(policy.get_dist(td))
    expected = torch.stack([torch.cat([g.reshape(-1) for g in torch.autograd.grad(q[i], params, retain_graph=True)])
                            for i in range(3)])
    torch.testing.assert_close(rows, expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(u, fisher.u_rows(rows), rtol=1e-5, atol=1e-6)
    out = torch.full((3, fisher.dim), float("nan"))
    fisher.quantile_rows(states, component, z, out=out)  # written in place, every entry
    torch.testing.assert_close(out, rows, rtol=0, atol=0)
    v = V[0]
    torch.testing.assert_close(fisher.solve(v, u=fisher.u_rows(v[None])[:, 0]), fisher.solve(v))


@pytest.mark.parametrize("z", [0.0, 0.7])
def test_capo_fisher_with_set_point_rows_takes_the_dense_oracle_step(monkeypatch, z):
    """A CAPO update (metric="fisher", schedule="converged") with three binding set-point rows: the step from the
    small span Gram (FisherSpan, rows from the Fisher's factors) equals eq. 20 solved in R^n with the dense KL
    Hessian and autograd's rows, and the step of the conjugate-gradient route (autograd rows, fisher_basis)."""
    import capo_rl.objectives.capo as capo_module
    from capo_rl.objectives import CAPOLoss
    from capo_rl.objectives.action_bound import ActionQuantileBound
    from capo_rl.objectives.functional import flat_params
    from capo_rl.optim import InteriorPointSolver

    delta = 0.02

    def batch(policy):
        gen = torch.Generator().manual_seed(5)
        obs = torch.randn(12, 4, 6, generator=gen)
        with torch.no_grad():
            td = policy(TensorDict({"observation": obs}, batch_size=[12, 4]))
        td["next"] = TensorDict({"reward": -(td["action"] - 10.0) ** 2, "cost": torch.zeros_like(td["action"])},
                                batch_size=[12, 4])
        return td

    def make():
        policy = _policy(6, 1)
        td = batch(policy)
        with torch.no_grad():  # just above the batch's highest quantile: the reward pushes the mean into it
            top = ActionQuantileBound(limit=0.0, z=z).quantiles(policy.get_dist(td)).max()
        bound = ActionQuantileBound(limit=float(top) + 0.005, z=z, rows=3)
        loss = CAPOLoss(policy, cost_limit=1.0, delta=delta, schedule="converged", metric="fisher",
                        action_bound=bound, baseline=True)
        return policy, loss, td

    within_kl = CAPOLoss._within_kl

    def one_step(exact: bool):
        policy, loss, td = make()
        # the QP's own step: the measured check of every image's quantile, tested on its own in
        # test_action_bound.py, shrinks it here (the nonlinear policy passes the bound its rows touch)
        monkeypatch.setattr(CAPOLoss, "_within_kl", lambda self, theta, step, old, td, mask, bound_allowed=None:
                            within_kl(self, theta, step, old, td, mask, None))
        if not exact:
            monkeypatch.setattr(ExactGaussianFisher, "of", classmethod(lambda cls, *a, **k: None))
            monkeypatch.setattr(capo_module, "FISHER_CG_ITERS", 200)
        before = flat_params(loss.params_list)
        info = loss.step(td)
        monkeypatch.undo()
        return flat_params(loss.params_list) - before, info

    step, info = one_step(True)
    cg_step, _ = one_step(False)
    assert info["solver_status"] == "SOLVED" and int(info["kl_backtracks"]) == 0
    assert float(info["bound_lambda"]) > 1e-3  # the set-point rows bind (3e-3 to 8e-3 measured)

    policy, loss, td = make()  # the oracle, in float64 on R^n
    td = loss.trajectories(td)
    g, P, J_C, _, mask = loss._gradients(td)
    bound_phi, rows = loss.action_bound.constraint_rows(policy, td, mask)
    obs = td.get("observation")[mask]
    dense, _ = _dense_fisher(policy, obs)
    H = dense + FISHER_DAMPING_TEST * torch.eye(dense.shape[0], dtype=torch.float64)
    g64 = g.double()
    A = torch.cat([P.double(), rows.double()])
    b = -torch.cat([(J_C - 1.0).double(), bound_phi])
    eta = (2 * delta / float(g64 @ torch.linalg.solve(H, g64))) ** 0.5
    oracle = InteriorPointSolver(schedule="converged").solve_qp(H, eta * g64, A, b, x0=torch.zeros_like(g64))
    assert oracle.status.name == "SOLVED"
    torch.testing.assert_close(step.double(), oracle.x, rtol=1e-3, atol=1e-5)
    torch.testing.assert_close(step, cg_step, rtol=2e-3, atol=2e-5)


FISHER_DAMPING_TEST = 0.1
"""CAPOLoss's default damping (capo_rl.objectives.capo.FISHER_DAMPING, TRPO's), spelled out for the dense oracle."""


# ---------------------------------------------------------------------------- the product for conjugate gradient
def test_the_product_stays_at_the_parameters_it_was_built_at():
    policy = _policy(6, 2)
    params = [p for p in policy.parameters() if p.requires_grad]
    obs = torch.randn(20, 6)
    dense, _ = _dense_fisher(policy, obs)
    product = GaussianFisherProduct.of(policy, obs, params)
    with torch.no_grad():  # a line search moves the policy after the product was made, before its first use
        for p in params:
            p.add_(0.5)
    v = torch.randn(product.dim)
    torch.testing.assert_close(product(v), (dense @ v.double()).float(), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("squashed", [False, True])
def test_the_loss_takes_the_product_for_a_gaussian_policy_and_the_double_backward_otherwise(squashed):
    """On an ``[I, T]`` batch with padding, the loss's product agrees with the masked KL's double backward, and a
    squashed policy (outside the product's reach) gets the double backward itself."""
    torch.manual_seed(5)
    policy = GaussianPolicy(6, 2, hidden=(4,), action_bounds=(-1.0, 1.0)) if squashed else _policy(6, 2)
    loss = CPOLoss(policy, cost_limit=1.0)
    td = policy(TensorDict({"observation": torch.randn(3, 5, 6)}, batch_size=[3, 5]))
    mask = torch.ones(3, 5, dtype=torch.bool)
    mask[1, 3:] = False
    td.set(("collector", "mask"), mask)
    old = detached_gaussian(loss.actor_network.get_dist(td))
    product = loss.fisher_product(td, mask, old)
    assert isinstance(product, GaussianFisherProduct) is not squashed
    v = torch.randn(sum(p.numel() for p in loss.params_list))
    expected = fisher_vector_product(lambda: mean_kl(old, policy.get_dist(td), mask), loss.params_list, v)
    torch.testing.assert_close(product(v), expected, rtol=1e-4, atol=1e-5)


def test_a_foreign_parameter_leaves_the_product_to_the_double_backward():
    policy = _policy(6, 2)
    stranger = torch.nn.Parameter(torch.zeros(3))
    params = [*policy.parameters(), stranger]
    assert GaussianFisherProduct.of(policy, torch.randn(4, 6), params) is None
    assert GaussianFisherProduct.of(policy, torch.randn(0, 6), list(policy.parameters())) is None
    with pytest.raises(ValueError, match="neither the mean network's nor log_std"):
        GaussianFisherProduct(policy.module[0].module.mean, policy.module[0].module.log_std, torch.randn(4, 6), params)
