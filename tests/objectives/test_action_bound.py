"""The smooth pathwise constraint ``mu(s) + z sigma(s) <= limit``: its quantile against sampling, its rows
against finite differences, CAPO with it against the closed-form bounded optimum, and its bad inputs."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from capo_rl.algos.config import config_for
from capo_rl.algos.trainer import read_rows, train
from capo_rl.modules import GaussianPolicy
from capo_rl.objectives import ActionQuantileBound, CAPOLoss
from capo_rl.objectives.functional import assign_flat_params, flat_params


def normal_cdf(z: float) -> float:
    return 0.5 * (1.0 + math.erf(z / math.sqrt(2.0)))


@pytest.mark.parametrize("bounds", [None, (-2.0, 3.0)], ids=["normal", "tanh_normal"])
@pytest.mark.parametrize("z", [0.0, 1.0, -0.5])
def test_the_quantile_has_the_probability_its_z_says(bounds, z):
    """A fraction Phi(z) of the policy's own samples lies below q(s), also through a TanhNormal's squashing."""
    torch.manual_seed(0)
    policy = GaussianPolicy(obs_dim=2, action_dim=2, hidden=(8,), init_mean=0.3, init_std=0.7, action_bounds=bounds)
    td = TensorDict({"observation": torch.randn(3, 2)}, batch_size=[3])
    dist = policy.get_dist(td)
    q = ActionQuantileBound(limit=1.0, z=z, component=1).quantiles(dist).detach()
    samples = dist.sample((200_000,))[..., 1]  # [N, 3]
    below = (samples <= q).double().mean(0)
    torch.testing.assert_close(below, torch.full((3,), normal_cdf(z), dtype=torch.float64), atol=4e-3, rtol=0)


def test_the_rows_are_the_gradients_of_the_highest_quantiles():
    torch.manual_seed(1)
    policy = GaussianPolicy(obs_dim=3, action_dim=1, hidden=(16, 16), init_std=0.5).double()
    td = TensorDict({"observation": torch.randn(4, 6, 3, dtype=torch.float64)}, batch_size=[4, 6])
    mask = torch.ones(4, 6, dtype=torch.bool)
    mask[2, 3:] = False
    bound = ActionQuantileBound(limit=0.2, z=1.5, rows=3)
    phi, rows = bound.constraint_rows(policy, td, mask)
    params = [p for p in policy.parameters() if p.requires_grad]
    theta = flat_params(params)

    def valid_quantiles() -> torch.Tensor:
        with torch.no_grad():
            return bound.quantiles(policy.get_dist(td))[mask]

    q = valid_quantiles()
    top = torch.topk(q, 3).indices
    torch.testing.assert_close(phi, q[top] - 0.2)  # the three highest valid quantiles, minus the limit
    direction = torch.randn(theta.numel(), dtype=torch.float64)
    eps = 1e-6
    assign_flat_params(params, theta + eps * direction)
    up = valid_quantiles()[top]
    assign_flat_params(params, theta - eps * direction)
    down = valid_quantiles()[top]
    assign_flat_params(params, theta)
    torch.testing.assert_close(rows @ direction, (up - down) / (2 * eps), rtol=1e-6, atol=1e-8)


def test_the_rows_from_the_callers_quantiles_are_the_rows_it_finds_itself_and_a_misshapen_one_is_refused():
    """CAPO passes ``quantiles(dist)[mask]`` of its batch's distribution (in the valid steps' row-major order, the
    order ``constraint_rows`` picks its rows in); a tensor of another shape is a one-line error, not wrong rows."""
    torch.manual_seed(2)
    policy = GaussianPolicy(obs_dim=3, action_dim=1, hidden=(8,), init_std=0.5).double()
    td = TensorDict({"observation": torch.randn(3, 5, 3, dtype=torch.float64)}, batch_size=[3, 5])
    mask = torch.ones(3, 5, dtype=torch.bool)
    mask[1, 2:] = False
    bound = ActionQuantileBound(limit=0.1, z=1.0, rows=4)
    phi, rows = bound.constraint_rows(policy, td, mask)
    given = bound.quantiles(policy.get_dist(td)).detach()
    phi_given, rows_given = bound.constraint_rows(policy, td, mask, given[mask])
    torch.testing.assert_close(phi_given, phi)
    torch.testing.assert_close(rows_given, rows)
    with pytest.raises(ValueError, match=r"quantiles has shape \(3, 5\)"):
        bound.constraint_rows(policy, td, mask, given)


def test_padding_is_never_bounded():
    policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=(4,), init_std=0.5)
    obs = torch.zeros(2, 3, 1)
    obs[1, 2] = 100.0  # a padded step with an extreme observation
    td = TensorDict({"observation": obs}, batch_size=[2, 3])
    mask = torch.ones(2, 3, dtype=torch.bool)
    mask[1, 2] = False
    phi, rows = ActionQuantileBound(limit=0.0, rows=10).constraint_rows(policy, td, mask)
    assert phi.shape == (5,) and rows.shape[0] == 5  # rows = min(10, valid steps)
    with torch.no_grad():
        valid_max = policy.get_dist(td).base_dist.loc[..., 0][mask].max()
    assert float(phi.max()) == pytest.approx(float(valid_max))


@pytest.mark.parametrize("schedule", ["paper", "converged"])
def test_capo_with_the_bound_settles_on_it_from_below(schedule):
    """Reward ``-(a - 5)^2`` wants mu = 5; the bound mu + 1.0 * 0.5 <= 3 caps it at mu = 2.5 (the cost never binds)."""
    torch.manual_seed(0)
    policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=(), init_mean=0.0, init_std=0.5, learn_std=False)
    loss = CAPOLoss(policy, cost_limit=1.0, schedule=schedule, baseline=True,
                    action_bound=ActionQuantileBound(limit=3.0, z=1.0, rows=4))
    means = []
    for _ in range(60):
        td = policy(TensorDict({"observation": torch.ones(64, 1, 1)}, batch_size=[64, 1]))
        a = td["action"]
        td["next"] = TensorDict({"reward": -(a - 5.0) ** 2, "cost": torch.zeros_like(a)}, batch_size=[64, 1])
        info = loss.step(td)
        means.append(float(policy.mean_of(torch.ones(1, 1))))
    assert max(means) <= 2.5 * 1.002, max(means)  # never above the bound (its gradient is exact)
    assert abs(sum(means[-10:]) / 10 - 2.5) <= 0.02 * 2.5, means[-10:]
    assert float(info["bound_quantile_max"]) == pytest.approx(means[-2] + 0.5, abs=1e-5)  # before the last step
    assert float(info["bound_lambda"]) > 0  # the bound is what holds it


@pytest.mark.parametrize("metric", ["euclidean", "fisher"])
def test_the_step_keeps_every_batch_image_under_the_bound_not_only_the_bounded_rows(metric):
    """``mu(s) = w s + b`` at ``s = -1`` and ``s = +1``, starting with ``w = -0.5``: the top quantile is at ``s = -1``,
    the reward ``-(a - 5)^2`` pulls both up, and one row bounds only ``s = -1``. A step that keeps ``mu(-1) <= 1``
    can carry ``mu(+1) = w + b`` past the limit (eq. 20 sees one row); the measured check of every image rejects
    it. The policy is linear in its parameters, so the quantiles after a step are exactly those checked."""
    torch.manual_seed(3)
    policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=(), init_mean=0.0, init_std=0.5, learn_std=False).double()
    with torch.no_grad():
        policy.module[0].module.mean[-1].weight.fill_(-0.5)
    obs = torch.tensor([-1.0, 1.0], dtype=torch.float64).repeat(32).reshape(64, 1, 1)
    loss = CAPOLoss(policy, cost_limit=1.0, metric=metric, baseline=True, delta=0.5,
                    action_bound=ActionQuantileBound(limit=1.0, z=0.0, rows=1))
    highest_after, either_side = [], []
    for _ in range(25):
        td = policy(TensorDict({"observation": obs}, batch_size=[64, 1]))
        a = td["action"]
        td["next"] = TensorDict({"reward": -(a - 5.0) ** 2, "cost": torch.zeros_like(a)}, batch_size=[64, 1])
        info = loss.step(td)
        highest_after.append(float(info["bound_quantile_after"]))
        with torch.no_grad():
            either_side.append(policy.mean_of(torch.tensor([[-1.0], [1.0]], dtype=torch.float64)).squeeze(-1).tolist())
        # the reported quantile is the policy's as the update leaves it (z = 0: the mean), measured on its own
        assert highest_after[-1] == pytest.approx(max(either_side[-1]), abs=1e-6)  # reported in float32
    assert max(highest_after) <= 1.0, highest_after  # at every image of every batch, not only the bounded row
    assert max(max(pair) for pair in either_side) <= 1.0  # the same, from the policy itself
    assert min(pair[1] for pair in either_side[-5:]) >= 0.9  # and it still learns: s = +1 rises to the bound


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"limit": math.inf}, "action bound limit=inf must be a finite number"),
    ({"limit": 1.0, "z": math.nan}, "action bound z=nan must be a finite number"),
    ({"limit": 1.0, "rows": 0}, "action bound rows=0 must be an integer >= 1"),
    ({"limit": 1.0, "component": -1}, "action bound component=-1 must be an integer >= 0"),
])
def test_bad_bounds_are_one_line_errors(kwargs, message):
    with pytest.raises(ValueError, match=message) as err:
        ActionQuantileBound(**kwargs)
    assert "\n" not in str(err.value)


def test_a_component_the_action_lacks_is_an_error():
    policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=())
    td = TensorDict({"observation": torch.ones(2, 1)}, batch_size=[2])
    with pytest.raises(ValueError, match="component=1 but the action has 1 component"):
        ActionQuantileBound(limit=1.0, component=1).quantiles(policy.get_dist(td))


def test_the_trainer_takes_the_bound_for_capo_only(tmp_path):
    with pytest.raises(ValueError, match="action_bound=2.0 is not used by algo 'cpo'"):
        config_for("cpo", "capo_rl/PendulumCost-v0", ["action_bound=2"])
    with pytest.raises(ValueError, match="action bound rows=0"):
        config_for("capo", "capo_rl/PendulumCost-v0", ["action_bound=2", "action_bound_rows=0"])
    cfg = config_for("capo", "capo_rl/PendulumCost-v0",
                     ["iterations=2", "trajectories_per_iteration=1", "max_episode_steps=20", "hidden=8",
                      "action_bound=0.5", "action_bound_z=1", "action_bound_rows=3", "init_std=0.2",
                      "learn_std=false", f"out={tmp_path / 'run'}"])
    train(cfg)
    rows = read_rows(tmp_path / "run")
    assert len(rows) == 2
    # the initial policy is the constant mu = 0 with sigma = 0.2: its quantile is 0.2 at every image
    assert rows[0]["algo/bound_quantile_max"] == pytest.approx(0.2, abs=1e-6)
    assert all(math.isfinite(r["algo/bound_lambda"]) for r in rows)
