"""CAPO with ``metric="fisher"``: eq. 20 with the KL's quadratic model, against the damped natural gradient and
the one-row projection in the Fisher metric, both in closed form for a linear-Gaussian policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from capo_rl.modules import GaussianPolicy
from capo_rl.objectives import CAPOLoss
from capo_rl.objectives.capo import FISHER_DAMPING
from capo_rl.objectives.functional import flat_params
from capo_rl.objectives.gaussian_fisher import ExactGaussianFisher

SIGMA = 0.5
DELTA = 0.02


def anisotropic_batch(policy: GaussianPolicy, n: int = 512) -> TensorDict:
    """One-step episodes with observations of scales 1 and 3 (so F is far from a multiple of I)."""
    gen = torch.Generator().manual_seed(3)
    obs = torch.randn(n, 1, 2, generator=gen) * torch.tensor([1.0, 3.0])
    td = TensorDict({"observation": obs}, batch_size=[n, 1])
    with torch.no_grad():
        td = policy(td)
    a = td["action"]
    td["next"] = TensorDict({"reward": -(a - 1.0 - obs[..., :1]) ** 2, "cost": a}, batch_size=[n, 1])
    return td


def exact_fisher(td: TensorDict) -> np.ndarray:
    """The Hessian of the mean KL of a fixed-std Gaussian with mean w^T x + b: E[[x, 1][x, 1]^T] / sigma^2."""
    x = td["observation"].reshape(-1, 2).double().numpy()
    feats = np.concatenate([x, np.ones((x.shape[0], 1))], axis=1)
    return feats.T @ feats / feats.shape[0] / SIGMA ** 2


def setup(cost_limit: float, damping: float = FISHER_DAMPING, step_length: str = "damped"):
    torch.manual_seed(0)
    policy = GaussianPolicy(obs_dim=2, action_dim=1, hidden=(), init_mean=0.0, init_std=SIGMA, learn_std=False)
    loss = CAPOLoss(policy, cost_limit=cost_limit, delta=DELTA, schedule="converged", metric="fisher", damping=damping,
                    step_length=step_length)
    td = anisotropic_batch(policy)
    g, P, J_C, _, _ = loss._gradients(td)
    return policy, loss, td, g.double().numpy(), P.double().numpy(), float(J_C[0])


def test_the_free_step_is_the_damped_natural_gradient():
    policy, loss, td, g, P, _ = setup(cost_limit=1e6)  # the constraint never binds
    H = exact_fisher(td) + FISHER_DAMPING * np.eye(3)
    natural = np.linalg.solve(H, g)
    eta = np.sqrt(2 * DELTA / (g @ natural))
    theta = flat_params(loss.params_list).double().numpy()
    info = loss.step(td)
    step = flat_params(loss.params_list).double().numpy() - theta
    np.testing.assert_allclose(step, -eta * natural, rtol=2e-3, atol=1e-7)
    euclid = -np.sqrt(2 * DELTA / (g @ exact_fisher(td) @ g)) * g
    assert np.linalg.norm(step - euclid) > 0.3 * np.linalg.norm(euclid)  # a different direction from eq. 20's
    assert int(info["kl_backtracks"]) == 0 and float(info["kl"]) <= DELTA * (1 + 1e-4)


@pytest.mark.parametrize("damping", [1.0, 10.0, 1000.0])
def test_the_damping_turns_the_free_step_from_the_natural_gradient_towards_the_gradient(damping):
    """``F + damping I``: the step is ``-eta (F + damping I)^-1 g`` at any damping (dense oracle), and as the damping
    passes the Fisher's eigenvalues (3.7, 4.2 and 37 here) the direction turns from ``F^-1 g`` to ``g``."""
    policy, loss, td, g, P, _ = setup(cost_limit=1e6, damping=damping)
    H = exact_fisher(td) + damping * np.eye(3)
    natural = np.linalg.solve(H, g)
    eta = np.sqrt(2 * DELTA / (g @ natural))
    theta = flat_params(loss.params_list).double().numpy()
    loss.step(td)
    step = flat_params(loss.params_list).double().numpy() - theta
    np.testing.assert_allclose(step, -eta * natural, rtol=2e-3, atol=1e-7)
    # 1 - cos(step, -g), as a share of the undamped natural gradient's (0.038 on this batch): from it at a damping
    # under the eigenvalues to the gradient's own direction far above them
    turn = 1 - float(-step @ g / np.linalg.norm(step) / np.linalg.norm(g))
    undamped = np.linalg.solve(exact_fisher(td), g)
    share = turn / (1 - float(undamped @ g / np.linalg.norm(undamped) / np.linalg.norm(g)))
    low, high = {1.0: (0.9, 1.0), 10.0: (0.4, 0.8), 1000.0: (0.0, 0.01)}[damping]
    assert low < share < high


@pytest.mark.parametrize("exact", [True, False])
def test_the_undamped_step_length_spends_the_kl_bound_in_the_kl_itself(exact, monkeypatch):
    """``step_length="undamped"``: the direction stays ``H^-1 g`` (H = F + 10 I), the length puts the KL's own quadratic
    model, ``1/2 D^T F D`` (the exact KL of this linear Gaussian), at delta; the damped rule spends part of delta on
    the damping (here 71% of it). With the exact Fisher's solve and with conjugate gradient's."""
    if not exact:
        monkeypatch.setattr(ExactGaussianFisher, "of", classmethod(lambda cls, *a, **k: None))
    steps, kls = {}, {}
    for rule in ("damped", "undamped"):
        policy, loss, td, g, P, _ = setup(cost_limit=1e6, damping=10.0, step_length=rule)
        theta = flat_params(loss.params_list).double().numpy()
        info = loss.step(td)
        steps[rule] = flat_params(loss.params_list).double().numpy() - theta
        kls[rule] = float(info["kl"])
    F = exact_fisher(td)
    natural = np.linalg.solve(F + 10.0 * np.eye(3), g)
    eta = np.sqrt(2 * DELTA / (natural @ F @ natural))  # the oracle: 1/2 (eta H^-1 g)^T F (eta H^-1 g) = delta
    np.testing.assert_allclose(steps["undamped"], -eta * natural, rtol=2e-3, atol=1e-7)
    assert 0.5 * steps["undamped"] @ F @ steps["undamped"] == pytest.approx(DELTA, rel=5e-3)
    assert kls["undamped"] == pytest.approx(DELTA, rel=5e-3)
    # the damped rule's KL, in closed form: eta^2 / 2 n^T F n with eta = sqrt(2 delta / g^T n), n = H^-1 g
    damped_kl = DELTA * (natural @ F @ natural) / (g @ natural)
    assert kls["damped"] == pytest.approx(damped_kl, rel=5e-3) and damped_kl < 0.3 * DELTA
    cosine = steps["damped"] @ steps["undamped"] / np.linalg.norm(steps["damped"]) / np.linalg.norm(steps["undamped"])
    assert cosine == pytest.approx(1.0, abs=1e-6)  # one direction, two lengths


def test_the_undamped_step_length_needs_the_fisher_metric():
    policy = GaussianPolicy(obs_dim=2, action_dim=1, hidden=(), init_std=SIGMA, learn_std=False)
    with pytest.raises(ValueError, match="^step_length='undamped' needs metric='fisher'"):
        CAPOLoss(policy, cost_limit=1.0, step_length="undamped")
    with pytest.raises(ValueError, match=r"^step_length='long' is not one of \('damped', 'undamped'\)$"):
        CAPOLoss(policy, cost_limit=1.0, metric="fisher", step_length="long")


def test_a_binding_row_projects_the_step_in_the_fisher_metric():
    """min eta g^T D + 1/2 D^T H D s.t. p^T D <= b: D = -H^-1 (eta g + nu p), nu = max(0, (-eta p^T H^-1 g - b) / p^T H^-1 p)."""
    _, _, td, g, P, J_C = setup(cost_limit=1e6)
    H = exact_fisher(td) + FISHER_DAMPING * np.eye(3)
    natural = np.linalg.solve(H, g)
    eta = np.sqrt(2 * DELTA / (g @ natural))
    p = P[0]
    free_move = float(p @ (-eta * natural))  # how far the free step moves the linearized cost
    assert free_move > 0
    limit = J_C + 0.3 * free_move  # feasible now, but the free step would cross it
    policy, loss, td, g, P, J_C = setup(cost_limit=limit)
    b = limit - J_C
    Hp = np.linalg.solve(H, p)
    nu = max(0.0, (-eta * (p @ natural) - b) / (p @ Hp))
    expected = -(eta * natural + nu * Hp)
    theta = flat_params(loss.params_list).double().numpy()
    info = loss.step(td)
    step = flat_params(loss.params_list).double().numpy() - theta
    assert nu > 0
    np.testing.assert_allclose(step, expected, rtol=5e-3, atol=1e-6)
    assert float(p @ step) <= b * (1 + 1e-3)  # on the linearized boundary, not across it
    assert float(info["lambda"][0]) > 0


@pytest.mark.parametrize("exact", [True, False])
def test_a_recovery_step_keeps_the_undamped_length(exact, monkeypatch):
    """A start just past the limit (``phi > 0``): eq. 20's step at the undamped ``eta`` is the one-row projection in
    ``H = F + 10 I`` (closed form, as above) and its KL, measured, is its ``1/2 D^T F D`` under delta, so the recovery
    keeps that ``eta`` (no scaling into the bound in the damped model, which would have cut it to 0.62 of itself)."""
    if not exact:
        monkeypatch.setattr(ExactGaussianFisher, "of", classmethod(lambda cls, *a, **k: None))
    _, _, _, _, _, J_C = setup(cost_limit=1e6)
    limit = J_C - 1e-4
    policy, loss, td, g, P, J_C = setup(cost_limit=limit, damping=10.0, step_length="undamped")
    F = exact_fisher(td)
    H = F + 10.0 * np.eye(3)
    natural, Hp, p = np.linalg.solve(H, g), np.linalg.solve(H, P[0]), P[0]
    eta = np.sqrt(2 * DELTA / (natural @ F @ natural))
    b = limit - J_C
    nu = max(0.0, (-eta * (p @ natural) - b) / (p @ Hp))
    expected = -(eta * natural + nu * Hp)
    theta = flat_params(loss.params_list).double().numpy()
    info = loss.step(td)
    step = flat_params(loss.params_list).double().numpy() - theta
    assert bool(info["recovery"]) and nu > 0
    np.testing.assert_allclose(step, expected, rtol=5e-3, atol=1e-6)
    assert float(info["eta_step"]) == pytest.approx(float(info["eta"]), rel=1e-6)
    assert float(info["kl"]) == pytest.approx(0.5 * expected @ F @ expected, rel=1e-2) and float(info["kl"]) < DELTA


def test_an_unknown_metric_is_a_one_line_error():
    policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=())
    with pytest.raises(ValueError, match=r"metric='riemann' is not one of \('euclidean', 'fisher'\)"):
        CAPOLoss(policy, cost_limit=1.0, metric="riemann")
