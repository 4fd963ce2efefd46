"""The base of the policy-gradient losses: keys, the batch layout, ``g``, ``p_i``, ``J_C`` and the shared defaults.

The constants every loss shares live here (:data:`PAPER_GAMMA`, :data:`PAPER_DELTA`, :data:`GAE_LAMBDA`,
the critics' settings), so a loss module imports only this one and never another loss.

Batches are laid out ``[I, T]`` (``I`` trajectories; TorchRL's ``split_trajectories`` layout with the
``("collector", "mask")`` of valid steps; a batch without it counts every step).

Examples:
    >>> from capo_rl.objectives.base import PAPER_GAMMA, PolicyGradientLoss, cost_limits
    >>> PolicyGradientLoss.default_keys().reward, cost_limits([1.0, 2.0]).tolist(), PAPER_GAMMA
    ('reward', [1.0, 2.0], 0.99)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.collectors.utils import split_trajectories
from torchrl.objectives import LossModule

from capo_rl.objectives.functional import (
    discounted_returns,
    flat_grad,
    generalized_advantage,
    reward_to_go,
    score_function_surrogate,
)

PAPER_GAMMA = 0.99
"""Discount of every loss's returns and costs; the paper does not state it for its T-step episodes (a common default)."""
PAPER_DELTA = 0.05
"""KL bound delta: CAPO's imitation bound of eq. 16-17 (paper Sec. VI-B) and the trust-region size of TRPO and CPO
(Schulman et al. 2015, Sec. 8, used 0.01), so that the three are compared at one step size."""

ESTIMATORS = ("return", "reward_to_go", "gae")
"""``return``: the paper's Psi = the whole discounted return (eq. 4); ``reward_to_go``: causality;
``gae``: generalized advantage estimation with learned reward and cost critics (Schulman et al. 2016)."""

GAE_LAMBDA = 0.95
"""GAE's lambda (Schulman et al. 2016, "High-dimensional continuous control using GAE", Sec. 6: 0.92-0.99 work best)."""
VALUE_LR = 3e-4
"""Adam learning rate of the critics (Schulman et al. 2017, PPO, Table 3, MuJoCo)."""
VALUE_EPOCHS = 10
"""Epochs of critic fitting per :meth:`PolicyGradientLoss.fit_values` (PPO, Table 3, MuJoCo)."""
VALUE_MINIBATCH = 64
"""Steps per critic minibatch (PPO, Table 3, MuJoCo)."""


def positive_finite(name: str, value: float) -> float:
    """``value`` as a float if it is a positive finite number, else a one-line ValueError naming it.

    >>> positive_finite("delta", 0.05)
    0.05
    """
    if isinstance(value, bool) or not (isinstance(value, (int, float)) and value > 0 and math.isfinite(value)):
        raise ValueError(f"{name}={value!r} must be a positive finite number")
    return float(value)


def require_autograd(loss_name: str) -> None:
    """A one-line error when a loss's ``step`` runs under ``torch.no_grad()`` (it differentiates its surrogates).

    >>> with torch.no_grad():
    ...     require_autograd("CAPOLoss")
    Traceback (most recent call last):
    ...
    RuntimeError: CAPOLoss.step differentiates the policy's surrogates: call it outside torch.no_grad() / inference_mode()
    """
    if not torch.is_grad_enabled() or torch.is_inference_mode_enabled():
        raise RuntimeError(f"{loss_name}.step differentiates the policy's surrogates: "
                           "call it outside torch.no_grad() / inference_mode()")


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
            terminated: termination flag, read under ``"next"`` (``gae`` only; a truncation is not a
                termination). Without it, each trajectory's last valid step counts as terminal.
                Defaults to ``"terminated"``.
            value: the reward critic's output. Defaults to ``"state_value"``.
            cost_value: the cost critic's output, trailing dim ``m``. Defaults to ``"state_cost_value"``.
        """

        action: NestedKey = "action"
        reward: NestedKey = "reward"
        cost: NestedKey = "cost"
        mask: NestedKey = ("collector", "mask")
        terminated: NestedKey = "terminated"
        value: NestedKey = "state_value"
        cost_value: NestedKey = "state_cost_value"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, actor_network: TensorDictModule, gamma: float, estimator: str, baseline: bool = False,
                 value_network: TensorDictModule | None = None, cost_value_network: TensorDictModule | None = None,
                 gae_lambda: float = GAE_LAMBDA, value_lr: float = VALUE_LR):
        """Args beyond the actor, ``gamma``, ``estimator`` and ``baseline`` (``gae`` only).

        Args:
            value_network: observation -> ``"state_value"`` (the reward critic).
            cost_value_network: observation -> ``"state_cost_value"``, one column per cost.
            gae_lambda: GAE's lambda, in ``[0, 1]``.
            value_lr: the critics' Adam learning rate (the optimizer is owned by the loss).
        """
        super().__init__()
        self.baseline = baseline
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator={estimator!r} is not one of {ESTIMATORS}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma={gamma!r} must lie in [0, 1]")
        if estimator == "gae" and (value_network is None or cost_value_network is None):
            raise ValueError("estimator='gae' needs both value_network and cost_value_network")
        if not 0.0 <= gae_lambda <= 1.0:
            raise ValueError(f"gae_lambda={gae_lambda!r} must lie in [0, 1]")
        if not value_lr > 0:
            raise ValueError(f"value_lr={value_lr!r} must be positive")
        self.actor_network = actor_network
        self.gamma = gamma
        self.estimator = estimator
        self.gae_lambda = gae_lambda
        self.value_network = value_network if estimator == "gae" else None
        self.cost_value_network = cost_value_network if estimator == "gae" else None
        self.value_optimizer = None
        if estimator == "gae":
            critic_params = [p for net in (value_network, cost_value_network) for p in net.parameters()
                             if p.requires_grad]
            self.value_optimizer = torch.optim.Adam(critic_params, lr=value_lr)
        self._set_in_keys()

    def _critics(self) -> list[tuple[TensorDictModule, NestedKey]]:
        if self.estimator != "gae":
            return []
        return [(self.value_network, self.tensor_keys.value), (self.cost_value_network, self.tensor_keys.cost_value)]

    def _set_in_keys(self):
        keys = [self.tensor_keys.action, ("next", self.tensor_keys.reward), ("next", self.tensor_keys.cost),
                *self.actor_network.in_keys]
        for net, _ in self._critics():
            keys += [*net.in_keys, *(("next", k) if isinstance(k, str) else ("next", *k) for k in net.in_keys)]
        self._in_keys = list(dict.fromkeys(keys))

    @property
    def in_keys(self):
        return self._in_keys

    @property
    def out_keys(self):
        """What ``forward`` writes: :meth:`all_out_keys`, or the subset chosen with ``select_out_keys``."""
        selected = self.__dict__.get("_out_keys_apparent")  # where tensordict's select_out_keys keeps a selection
        return list(selected) if selected is not None else self.all_out_keys()

    @out_keys.setter
    def out_keys(self, keys) -> None:  # tensordict's select_out_keys / reset_out_keys set it
        keys = list(keys)
        unknown = [k for k in keys if k not in self.all_out_keys()]
        if unknown:
            raise ValueError(f"out_keys {unknown} are not written by {type(self).__name__} (it writes {self.all_out_keys()})")
        self.__dict__.pop("_out_keys_apparent", None)
        if keys != self.all_out_keys():
            self.__dict__["_out_keys_apparent"] = keys

    def all_out_keys(self) -> list[str]:
        """Every entry ``forward`` writes: ``loss_objective``, ``return_mean``, ``cost_value`` and one
        ``loss_cost_<i>`` per constraint (the limits' count; one for a loss without limits, which reads
        whatever costs the batch has)."""
        limits = getattr(self, "cost_limit", None)
        costs = 1 if limits is None else int(limits.numel())
        return ["loss_objective", "return_mean", "cost_value", *(f"loss_cost_{i}" for i in range(costs))]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._set_in_keys()

    @property
    def params_list(self) -> list[torch.Tensor]:
        """The actor's trainable parameters, in a fixed order (the flat-vector layout)."""
        return [p for p in self.actor_network.parameters() if p.requires_grad]

    # ------------------------------------------------------------------ estimates
    def trajectories(self, td: TensorDictBase) -> TensorDictBase:
        """The batch as ``[I, T]`` trajectories: an ``[I, T]`` batch as it is; a flat ``[B]`` batch (what a
        torchrl ``Collector`` yields) split at its episode boundaries by torchrl's ``split_trajectories``
        (``("collector", "traj_ids")``, else ``("next", "done")``), padded, with ``("collector", "mask")``.

        A trajectory the batch cuts off (no ``done`` at its last step) counts as truncated: ``gae``
        bootstraps it from ``V`` of its next observation, the Monte-Carlo estimators sum what it has.
        """
        if td.batch_dims == 2:
            return td
        if td.batch_dims != 1:
            raise ValueError(f"expected a [I, T] batch of trajectories or a flat [B] collector batch, "
                             f"got batch_size {tuple(td.batch_size)}")
        has_ids = td.get(("collector", "traj_ids"), None) is not None
        return split_trajectories(td, trajectory_key=("collector", "traj_ids") if has_ids else None,
                                  done_key=None if has_ids else ("next", "done"))

    def _mask(self, td: TensorDictBase) -> torch.Tensor:
        mask = td.get(self.tensor_keys.mask, None)
        if mask is None:
            return torch.ones(td.batch_size, dtype=torch.bool, device=td.device)
        return mask.reshape(td.batch_size)

    def _weights(self, signal: torch.Tensor, mask: torch.Tensor, td: TensorDictBase | None = None,
                 which: int | None = None) -> torch.Tensor:
        """Psi per trajectory (``return``) or per step (``reward_to_go``, ``gae``), for an ``[I, T]`` signal.

        ``gae`` needs the batch ``td`` and ``which`` critic: ``None`` for the reward, ``i`` for cost ``i``.
        """
        if self.estimator == "gae":
            if td is None:
                raise ValueError("estimator='gae' needs the batch to evaluate the critics")
            w = self._advantages(td, signal, mask, which)[0]
        elif self.estimator == "return":
            w = discounted_returns(signal, mask, self.gamma)
        else:
            w = reward_to_go(signal, mask, self.gamma)
        # baseline: subtract the batch mean over trajectories (unbiased; not in the paper's eq. 4)
        return w - w.mean(0, keepdim=True) if self.baseline else w

    # ------------------------------------------------------------------ critics (estimator="gae")
    def _critic_values(self, td: TensorDictBase, which: int | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``V(s_t)`` and ``V(s_{t+1})`` as ``[I, T]`` (with grad) for the reward (``None``) or cost ``which``.

        ``V(s_{t+1})`` is ``None`` when the batch has no next observation under ``"next"``.
        """
        nxt = td.get("next")
        net = self._critics()[0 if which is None else 1][0]
        has_next = all(nxt.get(k, None) is not None for k in net.in_keys)
        return self._evaluate_critic(td, which), (self._evaluate_critic(nxt, which) if has_next else None)

    def _evaluate_critic(self, source: TensorDictBase, which: int | None) -> torch.Tensor:
        """The reward (``None``) or cost-``which`` critic on ``source``, shaped like its batch (with grad)."""
        net, key = self._critics()[0 if which is None else 1]
        out = net(source.select(*net.in_keys).copy()).get(key).reshape(*source.batch_size, -1)
        return out[..., 0 if which is None else which]

    def _advantages(self, td: TensorDictBase, signal: torch.Tensor, mask: torch.Tensor,
                    which: int | None) -> tuple[torch.Tensor, torch.Tensor]:
        """GAE advantages and the critic's detached values ``V(s_t)``, both ``[I, T]``, with the current critic."""
        with torch.no_grad():
            value, next_value = self._critic_values(td, which)
        terminated = td.get(("next", self.tensor_keys.terminated), None)
        if terminated is None:  # no flags: every trajectory ends in a termination at its last valid step
            nxt_valid = torch.cat([mask[..., 1:], torch.zeros_like(mask[..., :1])], dim=-1)
            terminated = mask & ~nxt_valid
        else:
            terminated = terminated.reshape(td.batch_size).bool()
        if next_value is None:  # V(s_{t+1}) from the row's next entry; a trajectory end must then terminate
            if bool((mask & ~terminated & ~torch.cat([mask[..., 1:], torch.zeros_like(mask[..., :1])], -1)).any()):
                raise ValueError("a truncated trajectory needs the next observation under 'next' to bootstrap")
            next_value = torch.cat([value[..., 1:], torch.zeros_like(value[..., :1])], dim=-1)
        adv = generalized_advantage(signal, value, next_value, terminated, mask, self.gamma, self.gae_lambda)
        return adv, value

    def fit_values(self, td: TensorDictBase) -> TensorDictBase:
        """Fit the critics to the batch's GAE value targets (``A + V``, computed once with the current critics).

        ``VALUE_EPOCHS`` epochs of Adam on minibatches of ``VALUE_MINIBATCH`` valid steps, mean squared
        error. Called by each loss's ``step`` after the policy update's advantages, never by ``forward``.
        Returns ``value_loss`` and ``cost_value_loss`` (before fitting); empty unless ``estimator="gae"``.
        """
        td = self.trajectories(td)
        if self.estimator != "gae":
            return TensorDict({}, batch_size=[])
        mask = self._mask(td)
        reward, cost = self._signals(td)
        which_all = [None, *range(cost.shape[0])]
        targets = [sum(self._advantages(td, s, mask, w)) for s, w in zip([reward, *cost], which_all, strict=True)]
        targets = [t.detach() for t in targets]
        idx = mask.reshape(-1).nonzero().squeeze(-1)
        flat = td.reshape(-1)[idx]  # the valid steps, one batch dimension
        targets = [t.reshape(-1)[idx] for t in targets]
        with torch.no_grad():
            before = [((self._evaluate_critic(flat, w) - t) ** 2).mean() for w, t in zip(which_all, targets, strict=True)]
        flat = flat.select(*{k: None for net, _ in self._critics() for k in net.in_keys})
        for _ in range(VALUE_EPOCHS):
            for chunk in torch.randperm(idx.numel(), device=idx.device).split(VALUE_MINIBATCH):
                part = flat[chunk]
                loss = sum(((self._evaluate_critic(part, w) - t[chunk]) ** 2).mean()
                           for w, t in zip(which_all, targets, strict=True))
                self.value_optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.value_optimizer.step()
        return TensorDict({"value_loss": before[0].detach(), "cost_value_loss": torch.stack(before[1:]).detach()},
                          batch_size=[])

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
        tensordict = self.trajectories(tensordict)
        mask = self._mask(tensordict)
        reward, cost = self._signals(tensordict)
        log_prob, _ = self._log_prob(tensordict)
        out = {"loss_objective": -score_function_surrogate(log_prob, self._weights(reward, mask, tensordict), mask),
               "return_mean": discounted_returns(reward, mask, self.gamma).mean().detach(),
               "cost_value": torch.stack([discounted_returns(c, mask, self.gamma).mean() for c in cost]).detach()}
        for i, c in enumerate(cost):
            out[f"loss_cost_{i}"] = score_function_surrogate(log_prob, self._weights(c, mask, tensordict, i), mask)
        return TensorDict(out, batch_size=[])

    def _gradients(self, td: TensorDictBase):
        """``g`` (of the minimized ``J``), ``P`` (rows ``p_i``), ``J_C`` and the current distribution."""
        require_autograd(type(self).__name__)
        params = self.params_list
        mask = self._mask(td)
        reward, cost = self._signals(td)
        log_prob, dist = self._log_prob(td)
        g = -flat_grad(score_function_surrogate(log_prob, self._weights(reward, mask, td), mask), params,
                       retain_graph=True)
        rows = [flat_grad(score_function_surrogate(log_prob, self._weights(c, mask, td, i), mask), params,
                          retain_graph=True) for i, c in enumerate(cost)]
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
