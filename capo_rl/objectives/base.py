"""The base of the policy-gradient losses: keys, the batch layout, ``g``, ``p_i`` and ``J_C``.

Batches are laid out ``[I, T]`` (``I`` trajectories; TorchRL's ``split_trajectories`` layout with the
``("collector", "mask")`` of valid steps; a batch without it counts every step).

Examples:
    >>> from capo_rl.objectives.base import PolicyGradientLoss, cost_limits
    >>> PolicyGradientLoss.default_keys().reward, cost_limits([1.0, 2.0]).tolist()
    ('reward', [1.0, 2.0])
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from capo_rl.objectives.functional import (
    discounted_returns,
    flat_grad,
    reward_to_go,
    score_function_surrogate,
)

ESTIMATORS = ("return", "reward_to_go")
"""``return``: the paper's Psi = the whole discounted return (eq. 4); ``reward_to_go``: causality."""


def cost_limits(cost_limit: float | Sequence[float]) -> torch.Tensor:
    """``d_i`` as a float64 vector; a clear error for an empty or non-finite limit."""
    limits = torch.as_tensor(cost_limit, dtype=torch.float64).reshape(-1)
    if limits.numel() == 0 or not torch.isfinite(limits).all():
        raise ValueError(f"cost_limit={cost_limit!r} must be one or more finite numbers")
    return limits


class PolicyGradientLoss(LossModule):
    """Keys, score-function estimates and batch bookkeeping shared by every loss here.

    Subclasses add an explicit ``step(tensordict)`` (the update) and keep ``forward`` pure.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (``set_keys``).

        Attributes:
            action: the action taken. Defaults to ``"action"``.
            reward: reward, read under ``"next"``. Defaults to ``"reward"``.
            cost: constraint cost(s), read under ``"next"``; trailing dim ``m`` for several.
                Defaults to ``"cost"``.
            mask: valid-step mask of a ``[I, T]`` batch. Defaults to ``("collector", "mask")``.
        """

        action: NestedKey = "action"
        reward: NestedKey = "reward"
        cost: NestedKey = "cost"
        mask: NestedKey = ("collector", "mask")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, actor_network: TensorDictModule, gamma: float, estimator: str, baseline: bool = False):
        super().__init__()
        self.baseline = baseline
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator={estimator!r} is not one of {ESTIMATORS}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma={gamma!r} must lie in [0, 1]")
        self.actor_network = actor_network
        self.gamma = gamma
        self.estimator = estimator
        self._set_in_keys()

    def _set_in_keys(self):
        keys = [self.tensor_keys.action, ("next", self.tensor_keys.reward), ("next", self.tensor_keys.cost),
                *self.actor_network.in_keys]
        self._in_keys = list(dict.fromkeys(keys))

    @property
    def in_keys(self):
        return self._in_keys

    @property
    def out_keys(self):
        return ["loss_objective", "return_mean", "cost_value"]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._set_in_keys()

    @property
    def params_list(self) -> list[torch.Tensor]:
        """The actor's trainable parameters, in a fixed order (the flat-vector layout)."""
        return [p for p in self.actor_network.parameters() if p.requires_grad]

    # ------------------------------------------------------------------ estimates
    def _mask(self, td: TensorDictBase) -> torch.Tensor:
        mask = td.get(self.tensor_keys.mask, None)
        if mask is None:
            return torch.ones(td.batch_size, dtype=torch.bool, device=td.device)
        return mask.reshape(td.batch_size)

    def _weights(self, signal: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Psi per trajectory (``return``) or per step (``reward_to_go``), for an ``[I, T]`` signal."""
        w = discounted_returns(signal, mask, self.gamma) if self.estimator == "return" else \
            reward_to_go(signal, mask, self.gamma)
        # baseline: subtract the batch mean over trajectories (unbiased; not in the paper's eq. 4)
        return w - w.mean(0, keepdim=True) if self.baseline else w

    def _signals(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Reward ``[I, T]`` and costs ``[m, I, T]`` from the batch."""
        if td.batch_dims != 2:
            raise ValueError(f"expected a [I, T] batch of trajectories, got batch_size {tuple(td.batch_size)}")
        reward = td.get(("next", self.tensor_keys.reward)).reshape(td.batch_size)
        cost = td.get(("next", self.tensor_keys.cost))
        cost = cost.reshape(*td.batch_size, -1).movedim(-1, 0)
        return reward, cost

    def _log_prob(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.distributions.Distribution]:
        dist = self.actor_network.get_dist(td)
        # the stored action is data: detach it (a reparametrized sample would cancel the score)
        return dist.log_prob(td.get(self.tensor_keys.action).detach()).reshape(td.batch_size), dist

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Surrogates whose gradients are the score-function estimates; no parameter changes.

        ``loss_objective`` = minus the reward surrogate (its gradient is ``g``, eq. 4),
        ``loss_cost_<i>`` = the cost surrogates (gradients ``p_i``, eq. 18); detached
        ``return_mean`` and ``cost_value`` (``J_C(pi_n)`` per constraint).
        """
        mask = self._mask(tensordict)
        reward, cost = self._signals(tensordict)
        log_prob, _ = self._log_prob(tensordict)
        out = {"loss_objective": -score_function_surrogate(log_prob, self._weights(reward, mask), mask),
               "return_mean": discounted_returns(reward, mask, self.gamma).mean().detach(),
               "cost_value": torch.stack([discounted_returns(c, mask, self.gamma).mean() for c in cost]).detach()}
        for i, c in enumerate(cost):
            out[f"loss_cost_{i}"] = score_function_surrogate(log_prob, self._weights(c, mask), mask)
        return TensorDict(out, batch_size=[])

    def _gradients(self, td: TensorDictBase):
        """``g`` (of the minimized ``J``), ``P`` (rows ``p_i``), ``J_C`` and the current distribution."""
        params = self.params_list
        mask = self._mask(td)
        reward, cost = self._signals(td)
        log_prob, dist = self._log_prob(td)
        g = -flat_grad(score_function_surrogate(log_prob, self._weights(reward, mask), mask), params, retain_graph=True)
        rows = [flat_grad(score_function_surrogate(log_prob, self._weights(c, mask), mask), params, retain_graph=True)
                for c in cost]
        J_C = torch.stack([discounted_returns(c, mask, self.gamma).mean() for c in cost]).detach()
        return g, torch.stack(rows), J_C, dist, mask


def detached_gaussian(dist: torch.distributions.Distribution) -> torch.distributions.Distribution:
    """A copy of a (squashed) Gaussian with its parameters detached: the expert pi_n of eq. 13."""
    base = dist
    while isinstance(base, torch.distributions.TransformedDistribution):
        base = base.base_dist
    if isinstance(base, torch.distributions.Independent):
        inner = base.base_dist
        return torch.distributions.Independent(
            torch.distributions.Normal(inner.loc.detach(), inner.scale.detach()), base.reinterpreted_batch_ndims)
    if isinstance(base, torch.distributions.Normal):
        return torch.distributions.Normal(base.loc.detach(), base.scale.detach())
    raise TypeError(f"CAPO needs a (squashed) Gaussian policy, got {type(dist).__name__}")
