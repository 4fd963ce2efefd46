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

import contextlib
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.collectors.utils import split_trajectories
from torchrl.objectives import LossModule
from torchrl.objectives.utils import ValueEstimators
from torchrl.objectives.value import GAE, TD0Estimator, TDLambdaEstimator, ValueEstimatorBase

from capo_rl.objectives.critic_fit import StackedCriticFit
from capo_rl.objectives.functional import (
    discounted_returns,
    fisher_vector_product,
    flat_grad,
    mean_kl,
    reward_to_go,
    score_function_surrogate,
)
from capo_rl.objectives.gaussian_fisher import GaussianFisherProduct

PAPER_GAMMA = 0.99
"""Discount of every loss's returns and costs; the paper does not state it for its T-step episodes (a common default)."""
PAPER_DELTA = 0.05
"""KL bound delta: CAPO's imitation bound of eq. 16-17 (paper Sec. VI-B) and the trust-region size of TRPO and CPO
(Schulman et al. 2015, Sec. 8, used 0.01), so that the three are compared at one step size."""

CRITIC_ESTIMATORS = {"gae": ValueEstimators.GAE, "td0": ValueEstimators.TD0, "td_lambda": ValueEstimators.TDLambda}
"""The estimators with learned reward and cost critics, each torchrl's own value estimator
(:meth:`PolicyGradientLoss.make_value_estimator`): generalized advantage estimation (Schulman et al.
2016), the one-step TD error, and the TD(lambda) return minus the value."""
ESTIMATORS = ("return", "reward_to_go", *CRITIC_ESTIMATORS)
"""``return``: the paper's Psi = the whole discounted return (eq. 4); ``reward_to_go``: causality; then
:data:`CRITIC_ESTIMATORS`. The one list of estimator names (the trainer's config reads it)."""
_ESTIMATOR_CLASSES: dict[ValueEstimators, type[ValueEstimatorBase]] = {
    ValueEstimators.GAE: GAE, ValueEstimators.TD0: TD0Estimator, ValueEstimators.TDLambda: TDLambdaEstimator}
_VALUE_KEYS = {"reward": "value", "cost": "cost_value"}
"""The :class:`PolicyGradientLoss._AcceptedKeys` field naming each estimator's critic output."""
ADVANTAGE_KEYS = {"reward": ("advantage", "value_target"), "cost": ("cost_advantage", "cost_value_target")}
"""Where the reward and cost estimators write their advantages and value targets (torchrl's names for the reward)."""

GAE_LAMBDA = 0.95
"""GAE's lambda (Schulman et al. 2016, "High-dimensional continuous control using GAE", Sec. 6: 0.92-0.99 work best)."""
VALUE_LR = 3e-4
"""Adam learning rate of the critics (Schulman et al. 2017, PPO, Table 3, MuJoCo)."""
VALUE_EPOCHS = 10
"""Epochs of critic fitting per :meth:`PolicyGradientLoss.fit_values` (PPO, Table 3, MuJoCo)."""
VALUE_MINIBATCH = 64
"""Steps per critic minibatch (PPO, Table 3, MuJoCo)."""
SURROGATE_MEANS = ("trajectory", "step")
"""How the per-step score terms are averaged: ``trajectory`` = summed over each trajectory's steps and
averaged over trajectories (the gradient of the expected discounted return, paper eq. 4); ``step`` =
averaged over the batch's valid steps (PPO's and OmniSafe's convention: with standardized advantages a
gradient whose scale does not grow with the episode length)."""
COST_UNITS = ("surrogate", "episode")
"""What a change of the cost surrogates measures, i.e. the units of ``b^T x`` in the constraint ``c + b^T x <= 0``:

- ``surrogate``: the surrogate as :data:`SURROGATE_MEANS` makes it. With ``surrogate_mean="trajectory"`` and the
  ``return`` estimator on whole episodes this is the discounted episode cost ``J_C`` (the paper's eq. 18), the units
  of ``c``. With ``surrogate_mean="step"`` it is a *per-step* mean of cost advantages while ``c = J_C - d`` is a
  per-episode cost, which is how OmniSafe 0.5's CPO sets it up (``loss_cost = (ratio * adv_c).mean()`` against
  ``Metrics/EpCost - cost_limit``); on 1000-step episodes its ``b^T x`` then predicts about a thousandth of the
  change the step makes.
- ``episode``: the change of the mean *episode* cost: the centred per-step cost advantages summed over the batch's
  valid steps and divided by the episodes that ended in it (by the rows ``I`` when none ended). For a discount near
  1 the mean cost advantage under the new policy is the change of the per-step cost rate (the performance
  difference lemma, Kakade & Langford 2002, as ``gamma -> 1``), so this is that rate times the mean episode length:
  the undiscounted episode cost's change, the units of ``c`` under ``cost_measure="episode"``. The advantages are
  centred, never scaled (a scale would change the units again)."""

STANDARDIZE_EPS = 1e-8
"""Added to the standard deviation when advantages are standardized (OmniSafe's ``1e-8``)."""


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
                 gae_lambda: float = GAE_LAMBDA, value_lr: float = VALUE_LR, value_epochs: int = VALUE_EPOCHS,
                 value_minibatch: int = VALUE_MINIBATCH, standardize_advantages: bool = False,
                 scale_cost_advantages: bool = True,
                 surrogate_mean: str = "trajectory", cost_units: str = "surrogate"):
        """Args beyond the actor, ``gamma``, ``estimator`` and ``baseline`` (the critic ones: critic estimators only).

        Args:
            value_network: observation -> ``"state_value"`` (the reward critic).
            cost_value_network: observation -> ``"state_cost_value"``, one column per cost.
            gae_lambda: GAE's lambda, in ``[0, 1]``.
            value_lr: the critics' Adam learning rate (the optimizer is owned by the loss).
            value_epochs: epochs of critic fitting per update.
            value_minibatch: steps per critic minibatch.
            standardize_advantages: shift and scale each batch's per-step advantages (reward and each cost)
                to mean 0 and standard deviation 1 over its valid steps; per-step estimators only.
            scale_cost_advantages: with ``standardize_advantages``, whether the cost advantages are scaled too
                (``False``: only centred, as OmniSafe 0.5's buffer does with ``standardized_cost_adv``:
                ``adv_c - mean(adv_c)``, ``omnisafe/common/buffer/onpolicy_buffer.py``; the reward's are
                standardized either way).
            surrogate_mean: one of :data:`SURROGATE_MEANS`; ``step`` needs a per-step estimator.
            cost_units: one of :data:`COST_UNITS`: the units of the cost surrogates (and of ``b^T x``); ``episode``
                needs a per-step estimator and cost advantages that are not scaled.
        """
        super().__init__()
        self.baseline = baseline
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator={estimator!r} is not one of {ESTIMATORS}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma={gamma!r} must lie in [0, 1]")
        if not 0.0 <= gae_lambda <= 1.0:
            raise ValueError(f"gae_lambda={gae_lambda!r} must lie in [0, 1]")
        if not value_lr > 0:
            raise ValueError(f"value_lr={value_lr!r} must be positive")
        for name, value in (("value_epochs", value_epochs), ("value_minibatch", value_minibatch)):
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ValueError(f"{name}={value!r} must be an integer >= 1")
        if surrogate_mean not in SURROGATE_MEANS:
            raise ValueError(f"surrogate_mean={surrogate_mean!r} is not one of {SURROGATE_MEANS}")
        if estimator == "return" and (surrogate_mean == "step" or standardize_advantages):
            raise ValueError("surrogate_mean='step' and standardize_advantages=True need a per-step estimator "
                             f"(reward_to_go or one of {tuple(CRITIC_ESTIMATORS)}), not estimator='return'")
        if cost_units not in COST_UNITS:
            raise ValueError(f"cost_units={cost_units!r} is not one of {COST_UNITS}")
        if cost_units == "episode" and (estimator == "return" or (standardize_advantages and scale_cost_advantages)):
            raise ValueError("cost_units='episode' needs a per-step estimator and cost advantages that are only centred "
                             f"(got estimator={estimator!r}, standardize_advantages={standardize_advantages}, "
                             f"scale_cost_advantages={scale_cost_advantages})")
        self.cost_units = cost_units
        self.cost_gradient_scale: torch.Tensor | None = None
        """Per constraint, a factor in ``(0, 1]`` on the cost row ``p_i`` that CPO and CAPO constrain with (and on the
        line search's cost change): the pooled split-half signal fraction (:mod:`capo_rl.objectives.signal_fraction`)
        the trainer sets before each update (``cost_signal_window``); ``None``: the rows as estimated."""
        self.measure_cost_signal = False
        """Whether CPO's and CAPO's :meth:`step` report the split-half terms of their cost rows (the trainer's
        ``cost_signal_window`` sets it)."""
        self._advantage_memo: dict[tuple[int, int | None], tuple[TensorDictBase, Any]] | None = None
        self.value_epochs, self.value_minibatch = value_epochs, value_minibatch
        self.standardize_advantages = bool(standardize_advantages)
        self.scale_cost_advantages = bool(scale_cost_advantages)
        self.surrogate_mean = surrogate_mean
        self.actor_network = actor_network
        self.gamma = gamma
        self.estimator = estimator
        self.gae_lambda = gae_lambda
        self.value_lr = value_lr
        self.value_network = self.cost_value_network = None
        self.value_optimizer = None
        self._cost_value_estimator = None
        if estimator in CRITIC_ESTIMATORS:
            if value_network is None or cost_value_network is None:
                raise ValueError(f"estimator={estimator!r} needs both value_network and cost_value_network")
            lmbda = {} if estimator == "td0" else {"lmbda": gae_lambda}
            self.make_value_estimator(CRITIC_ESTIMATORS[estimator], value_network=value_network,
                                      cost_value_network=cost_value_network, **lmbda)
        self._set_in_keys()

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams: Any) -> PolicyGradientLoss:
        """Weight the score function by learned critics' advantages, computed by torchrl's own estimators.

        ``value_type`` is ``ValueEstimators.GAE`` (default), ``TD0`` or ``TDLambda``; ``hyperparams`` go to
        torchrl's ``GAE`` / ``TD0Estimator`` / ``TDLambdaEstimator`` (``lmbda``, ``average_gae``, ...), with
        ``gamma`` the loss's and ``lmbda`` :data:`GAE_LAMBDA` by default. Two more keywords name the critics
        (kept from an earlier call when left out): ``value_network`` (observation -> ``"state_value"``) and
        ``cost_value_network`` (observation -> ``"state_cost_value"``, one column per cost). One estimator
        serves the reward (``"advantage"``) and one all the costs (``"cost_advantage"``); the loss owns an
        Adam optimizer for both critics and fits them in each ``step`` (:meth:`fit_values`). Returns the loss.

        Examples:
            >>> import torch
            >>> from tensordict.nn import TensorDictModule
            >>> from torchrl.objectives import ValueEstimators
            >>> from capo_rl.modules import GaussianPolicy
            >>> from capo_rl.objectives import CAPOLoss
            >>> policy = GaussianPolicy(obs_dim=3, action_dim=1, hidden=(8,))
            >>> critic = TensorDictModule(torch.nn.Linear(3, 1), in_keys=["observation"], out_keys=["state_value"])
            >>> cost_critic = TensorDictModule(torch.nn.Linear(3, 1), in_keys=["observation"],
            ...                                out_keys=["state_cost_value"])
            >>> loss = CAPOLoss(policy, cost_limit=1.0).make_value_estimator(
            ...     ValueEstimators.TDLambda, value_network=critic, cost_value_network=cost_critic, lmbda=0.9)
            >>> loss.estimator, type(loss.value_estimator).__name__, loss.gae_lambda
            ('td_lambda', 'TDLambdaEstimator', 0.9)
        """
        value_type = ValueEstimators.GAE if value_type is None else value_type
        if value_type not in _ESTIMATOR_CLASSES:
            raise NotImplementedError(f"value_type={value_type} is not supported by {type(self).__name__}: "
                                      f"use one of {', '.join(v.name for v in _ESTIMATOR_CLASSES)}")
        value_network = hyperparams.pop("value_network", self.value_network)
        cost_value_network = hyperparams.pop("cost_value_network", self.cost_value_network)
        if value_network is None or cost_value_network is None:
            raise ValueError(f"make_value_estimator({value_type.name}) needs value_network and cost_value_network")
        gamma = float(hyperparams.setdefault("gamma", self.gamma))
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma={gamma!r} must lie in [0, 1]")
        if value_type is ValueEstimators.TD0:
            if "lmbda" in hyperparams:
                raise ValueError(f"lmbda={hyperparams['lmbda']!r} is not a parameter of TD0 (use GAE or TDLambda)")
        else:
            lmbda = float(hyperparams.setdefault("lmbda", self.gae_lambda))
            if not 0.0 <= lmbda <= 1.0:
                raise ValueError(f"lmbda={lmbda!r} must lie in [0, 1]")
            self.gae_lambda = lmbda
        if value_type is ValueEstimators.TDLambda:
            # torchrl 0.15's vectorized TD(lambda) fails on [I, T, 1] batches (IndexError in its filter
            # padding): its recursive form computes the same lambda-return
            hyperparams.setdefault("vectorized", False)
        self.gamma = gamma  # the returns, J_C and the advantages share one discount
        self._value_estimator, self._cost_value_estimator = (
            _ESTIMATOR_CLASSES[value_type](value_network=net, **hyperparams) for net in (value_network, cost_value_network))
        self._set_estimator_keys()
        self.value_type = value_type
        self.estimator = next(name for name, v in CRITIC_ESTIMATORS.items() if v is value_type)
        self.value_network, self.cost_value_network = value_network, cost_value_network
        critic_params = [p for net in (value_network, cost_value_network) for p in net.parameters() if p.requires_grad]
        # critics without trainable parameters (fixed baselines) are evaluated, never fitted
        # PyTorch's default (single-tensor) Adam: the fused kernel was 15% faster here (0.72 s against 0.85 s for 790
        # minibatch steps) but gave a spawned worker other last digits than the main process, and a sweep's runs
        # must not depend on --workers (tests/benchmarks/test_suite.py)
        self.value_optimizer = torch.optim.Adam(critic_params, lr=self.value_lr) if critic_params else None
        self._set_in_keys()
        return self

    def _critics(self) -> list[tuple[TensorDictModule, NestedKey]]:
        if self.estimator not in CRITIC_ESTIMATORS:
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
        ``cost_surrogate_<i>`` per constraint (the limits' count; one for a loss without limits, which reads
        whatever costs the batch has)."""
        limits = getattr(self, "cost_limit", None)
        costs = 1 if limits is None else int(limits.numel())
        return ["loss_objective", "return_mean", "cost_value", *(f"cost_surrogate_{i}" for i in range(costs))]

    def _set_estimator_keys(self) -> None:
        """Point the reward and cost estimators at the loss's current keys (after ``make_value_estimator`` and
        every ``set_keys``): the signal, the critic's output, and :data:`ADVANTAGE_KEYS` for what they write."""
        for kind, estimator in (("reward", self._value_estimator), ("cost", self._cost_value_estimator)):
            if estimator is None:
                continue
            advantage, target = ADVANTAGE_KEYS[kind]
            estimator.set_keys(reward=getattr(self.tensor_keys, kind), value=getattr(self.tensor_keys, _VALUE_KEYS[kind]),
                               advantage=advantage, value_target=target, done="done", terminated="terminated")

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """torchrl's hook after ``set_keys``: the new keys reach the estimators and the loss's ``in_keys``."""
        self._set_estimator_keys()
        self._set_in_keys()

    @property
    def params_list(self) -> list[torch.Tensor]:
        """The actor's trainable parameters, in a fixed order (the flat-vector layout)."""
        return [p for p in self.actor_network.parameters() if p.requires_grad]

    def fisher_product(self, td: TensorDictBase, mask: torch.Tensor,
                       old: torch.distributions.Distribution) -> Callable[[torch.Tensor], torch.Tensor]:
        """``v -> F v``, the Hessian of the batch's masked mean KL from ``old`` (the batch's own policy, detached) at
        the current parameters, which must be ``old``'s: the Fisher information (eq. 15).

        A :class:`~capo_rl.modules.GaussianPolicy` gets
        :class:`~capo_rl.objectives.gaussian_fisher.GaussianFisherProduct` (its graph built once, the Fisher at the
        parameters of this call); any other actor the KL's double backward at each product
        (:func:`~capo_rl.objectives.functional.fisher_vector_product`)."""
        params = self.params_list
        keys = list(getattr(self.actor_network, "in_keys", ()))
        fast = (GaussianFisherProduct.of(self.actor_network, td.get(keys[0])[mask], params)
                if len(keys) == 1 else None)
        if fast is not None:
            return fast
        return lambda v: fisher_vector_product(lambda: mean_kl(old, self.actor_network.get_dist(td), mask), params, v)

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
        """Psi per trajectory (``return``) or per step (``reward_to_go``, the critic estimators), for an ``[I, T]`` signal.

        The critic estimators need the batch ``td`` and ``which`` signal: ``None`` for the reward, ``i`` for cost ``i``.
        """
        if self.estimator in CRITIC_ESTIMATORS:
            if td is None:
                raise ValueError(f"estimator={self.estimator!r} needs the batch to evaluate the critics")
            w = self._advantages(td, mask, which)[0]
        elif self.estimator == "return":
            w = discounted_returns(signal, mask, self.gamma)
        else:
            w = reward_to_go(signal, mask, self.gamma)
        # baseline: subtract the batch mean over trajectories (unbiased; not in the paper's eq. 4)
        w = w - w.mean(0, keepdim=True) if self.baseline else w
        if self.standardize_advantages:
            valid = w[mask]
            w = w - valid.mean()
            if which is None or self.scale_cost_advantages:
                w = w / (valid.std(correction=0) + STANDARDIZE_EPS)
            w = w * mask
        return w

    def _surrogate_weights(self, signal: torch.Tensor, mask: torch.Tensor, td: TensorDictBase | None = None,
                           which: int | None = None) -> torch.Tensor:
        """:meth:`_weights`, rescaled so that a trajectory-averaged surrogate averages over steps (``surrogate_mean="step"``).

        The surrogates here sum each trajectory's steps and average over the ``I`` trajectories; scaling
        per-step weights by ``I / (valid steps)`` turns that into the mean over the valid steps. A cost's weights
        under ``cost_units="episode"`` are scaled by ``I / (episodes ended)`` instead: the sum over the valid steps
        per episode (:data:`COST_UNITS`).
        """
        weights = self._weights(signal, mask, td, which)
        if which is not None and self.cost_units == "episode":
            return weights * (mask.shape[0] / self._episodes_ended(td, mask))
        if self.surrogate_mean == "trajectory":
            return weights
        return weights * (mask.shape[0] / mask.sum().clamp_min(1))

    def _episodes_ended(self, td: TensorDictBase | None, mask: torch.Tensor) -> float:
        """The episodes that end in the batch (``("next", "done")`` at a valid step); the rows ``I`` if none ends."""
        done = None if td is None else td.get(("next", "done"), None)
        ended = 0 if done is None else int((done.reshape(mask.shape) & mask).sum())
        return float(ended if ended > 0 else mask.shape[0])

    # ------------------------------------------------------------------ critics (CRITIC_ESTIMATORS)
    def _evaluate_critic(self, source: TensorDictBase, which: int | None) -> torch.Tensor:
        """The reward (``None``) or cost-``which`` critic on ``source``, shaped like its batch (with grad)."""
        net, key = self._critics()[0 if which is None else 1]
        out = net(source.select(*net.in_keys).copy()).get(key).reshape(*source.batch_size, -1)
        return out[..., 0 if which is None else which]

    def _estimator_input(self, td: TensorDictBase, mask: torch.Tensor, kind: str) -> TensorDictBase:
        """The ``[I, T]`` batch as torchrl's value estimators read it, for the ``reward`` or the ``cost`` critic.

        ``("next", "done")`` is set at every row's last valid step (and on the padding), so that no
        recursion crosses a trajectory's end; ``("next", "terminated")`` is the batch's own flag (without
        one, each trajectory's last valid step terminates). A trajectory end that is not a termination (a
        time limit, or the batch's cut) is a truncation: its advantage bootstraps from ``V`` of the next
        observation, which the batch must then hold under ``"next"``. The flags are broadcast to the
        signal's columns (torchrl's estimators want one shape for reward, value and flags).
        """
        net = self._critics()[0 if kind == "reward" else 1][0]
        next_valid = torch.cat([mask[..., 1:], torch.zeros_like(mask[..., :1])], dim=-1)
        last = mask & ~next_valid
        flag = td.get(("next", self.tensor_keys.terminated), None)
        terminated = last if flag is None else flag.reshape(td.batch_size).bool() & mask
        done = terminated | last | ~mask
        signal = td.get(("next", getattr(self.tensor_keys, kind))).reshape(*td.batch_size, -1)
        nxt = td.get("next")
        inputs = {key: td.get(key) for key in net.in_keys}
        next_inputs = {}
        for key in net.in_keys:
            value = nxt.get(key, None)
            if value is None:  # only terminations end the rows: V(s_{t+1}) is never used at an end
                if bool((last & ~terminated).any()):
                    raise ValueError(f"a truncated trajectory needs the next observation ('next', {key!r}) to bootstrap")
                value = torch.cat([td.get(key)[:, 1:], td.get(key)[:, -1:]], dim=1)
            next_inputs[key] = value
        columns = signal.shape[-1]
        flags = {name: f.unsqueeze(-1).expand(*td.batch_size, columns)
                 for name, f in (("done", done), ("terminated", terminated))}
        return TensorDict({**inputs, "next": TensorDict({**next_inputs, getattr(self.tensor_keys, kind): signal, **flags},
                                                        batch_size=td.batch_size)}, batch_size=td.batch_size)

    def _advantages(self, td: TensorDictBase, mask: torch.Tensor,
                    which: int | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The advantages and value targets of the reward (``which=None``) or cost ``which``, both ``[I, T]``
        (zero on padding), by torchrl's estimator with the current critic (no gradient); inside
        :meth:`one_estimate_per_batch`, once per batch and signal."""
        memo = self._advantage_memo
        if memo is not None and (hit := memo.get((id(td), which))) is not None and hit[0] is td:
            return hit[1]
        kind = "reward" if which is None else "cost"
        estimator = self._value_estimator if which is None else self._cost_value_estimator
        with torch.no_grad():
            out = estimator(self._estimator_input(td, mask, kind))
        advantage, target = (out.get(key).reshape(*td.batch_size, -1)[..., 0 if which is None else which] * mask
                             for key in ADVANTAGE_KEYS[kind])
        if memo is not None:  # the batch is held with its result, so that its id is not reused while the memo lives
            memo[(id(td), which)] = (td, (advantage, target))
        return advantage, target

    @contextlib.contextmanager
    def one_estimate_per_batch(self) -> Iterator[None]:
        """Within: the critics' advantages and value targets of each batch and signal are computed once and shared
        (the gradients, the line search's weights and the critics' targets read the same ones), until
        :meth:`fit_values` changes the critics. A CPO update on a 10000-step batch computed them six times, 22 ms
        each (2026-12-25, one thread); the numbers are the same."""
        outer = self._advantage_memo
        self._advantage_memo = {} if outer is None else outer
        try:
            yield
        finally:
            self._advantage_memo = outer

    def fit_values(self, td: TensorDictBase) -> TensorDictBase:
        """Fit the critics to the batch's value targets (computed once with the current critics).

        ``value_epochs`` epochs of Adam on minibatches of ``value_minibatch`` valid steps (defaults
        :data:`VALUE_EPOCHS`, :data:`VALUE_MINIBATCH`), mean squared error; MLP critics in one stacked pass
        (:class:`~capo_rl.objectives.critic_fit.StackedCriticFit`). Called by each loss's ``step``
        after the policy update's advantages, never by ``forward``.
        Returns ``value_loss`` and ``cost_value_loss`` (before fitting); empty without critics.
        """
        td = self.trajectories(td)
        if self.estimator not in CRITIC_ESTIMATORS:
            return TensorDict({}, batch_size=[])
        mask = self._mask(td)
        _, cost = self._signals(td)
        which_all = [None, *range(cost.shape[0])]
        targets = [self._advantages(td, mask, w)[1] for w in which_all]
        if self._advantage_memo is not None:  # the fit below changes the critics
            self._advantage_memo.clear()
        idx = mask.reshape(-1).nonzero().squeeze(-1)
        flat = td.reshape(-1)[idx]  # the valid steps, one batch dimension
        targets = [t.reshape(-1)[idx] for t in targets]
        with torch.no_grad():
            before = [((self._evaluate_critic(flat, w) - t) ** 2).mean() for w, t in zip(which_all, targets, strict=True)]
        # the minibatch loop on plain tensors, each critic's network called once per minibatch (its TensorDict
        # wrapper cost more than the 64x64 networks themselves: 1.4 s against 0.8 s per 10k-step batch, measured)
        (reward_net, reward_key), (cost_net, cost_key) = self._critics()
        reward_fn, cost_fn = _on_tensors(reward_net, reward_key), _on_tensors(cost_net, cost_key)
        reward_inputs = [flat.get(k) for k in reward_net.in_keys]
        cost_inputs = [flat.get(k) for k in cost_net.in_keys]
        reward_target, cost_target = targets[0], torch.stack(targets[1:], dim=-1)
        # both MLP critics in one stacked pass where they qualify (capo_rl.objectives.critic_fit: 0.24 s against
        # 0.65 s for 790 minibatch steps, measured), else the loop below
        stacked = (StackedCriticFit.of([reward_fn, cost_fn], self.value_optimizer)
                   if len(reward_inputs) == len(cost_inputs) == 1 and self.value_optimizer is not None else None)
        if (stacked is not None and stacked.out_widths == [1, cost_target.shape[-1]]
                and stacked.fit([reward_inputs[0], cost_inputs[0]], [reward_target.unsqueeze(-1), cost_target],
                                self.value_epochs, self.value_minibatch)):
            return self._fitted(before)
        for _ in range(self.value_epochs if self.value_optimizer is not None else 0):
            for chunk in torch.randperm(idx.numel(), device=idx.device).split(self.value_minibatch):
                value = reward_fn(*(x[chunk] for x in reward_inputs)).reshape(chunk.numel(), -1)[:, 0]
                cost_value = cost_fn(*(x[chunk] for x in cost_inputs)).reshape(chunk.numel(), -1)
                # the sum over the critics' columns of each column's mean squared error
                loss = ((value - reward_target[chunk]) ** 2).mean() + ((cost_value - cost_target[chunk]) ** 2).mean(0).sum()
                self.value_optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.value_optimizer.step()
        return self._fitted(before)

    @staticmethod
    def _fitted(before: Sequence[torch.Tensor]) -> TensorDictBase:
        return TensorDict({"value_loss": before[0].detach(), "cost_value_loss": torch.stack(list(before[1:])).detach()},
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
        ``cost_surrogate_<i>`` = the cost surrogates (gradients ``p_i``, eq. 18; not named ``loss_*``: TorchRL's
        ``Trainer`` and most loops minimise the sum of the ``loss_*`` entries, and the costs are constraints); detached
        ``return_mean`` and ``cost_value`` (``J_C(pi_n)`` per constraint).
        """
        tensordict = self.trajectories(tensordict)
        mask = self._mask(tensordict)
        reward, cost = self._signals(tensordict)
        log_prob, _ = self._log_prob(tensordict)
        sw = self._surrogate_weights
        out = {"loss_objective": -score_function_surrogate(log_prob, sw(reward, mask, tensordict), mask),
               "return_mean": discounted_returns(reward, mask, self.gamma).mean().detach(),
               "cost_value": torch.stack([discounted_returns(c, mask, self.gamma).mean() for c in cost]).detach()}
        for i, c in enumerate(cost):
            out[f"cost_surrogate_{i}"] = score_function_surrogate(log_prob, sw(c, mask, tensordict, i), mask)
        return TensorDict(out, batch_size=[])

    def _gradients(self, td: TensorDictBase, cost_value: torch.Tensor | Sequence[float] | None = None):
        """``g`` (of the minimized ``J``), ``P`` (rows ``p_i``), ``J_C`` (:meth:`_cost_value`) and the current distribution."""
        require_autograd(type(self).__name__)
        params = self.params_list
        mask = self._mask(td)
        reward, cost = self._signals(td)
        log_prob, dist = self._log_prob(td)
        sw = self._surrogate_weights
        g = -flat_grad(score_function_surrogate(log_prob, sw(reward, mask, td), mask), params,
                       retain_graph=True)
        rows = [flat_grad(score_function_surrogate(log_prob, sw(c, mask, td, i), mask), params,
                          retain_graph=True) for i, c in enumerate(cost)]
        return g, torch.stack(rows), self._cost_value(cost, mask, cost_value), dist, mask

    def _scaled_cost_rows(self, P: torch.Tensor) -> torch.Tensor:
        """``P`` with row ``i`` times :attr:`cost_gradient_scale` ``[i]``; ``P`` itself when that is ``None``."""
        if self.cost_gradient_scale is None:
            return P
        scale = torch.as_tensor(self.cost_gradient_scale, dtype=P.dtype, device=P.device).reshape(-1)
        if scale.numel() != P.shape[0] or not bool(((scale > 0) & (scale <= 1)).all()):
            raise ValueError(f"cost_gradient_scale={scale.tolist()} must be {P.shape[0]} number(s) in (0, 1], one per "
                             "cost row")
        return P * scale.unsqueeze(1)

    def _cost_value(self, cost: torch.Tensor, mask: torch.Tensor,
                    measured: torch.Tensor | Sequence[float] | None = None) -> torch.Tensor:
        """``J_C`` per constraint: ``measured`` when given (e.g. the trainer's mean undiscounted episode cost, the
        Safety-Gymnasium / OmniSafe convention), else the batch's mean discounted trajectory cost."""
        if measured is None:
            return torch.stack([discounted_returns(c, mask, self.gamma).mean() for c in cost]).detach()
        value = torch.as_tensor(measured, dtype=torch.float32).reshape(-1)
        if value.numel() != cost.shape[0] or not bool(torch.isfinite(value).all()):
            raise ValueError(f"cost_value={measured!r} must be {cost.shape[0]} finite number(s), one per cost signal")
        return value.to(cost.device)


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


def _on_tensors(net: TensorDictModuleBase, out_key: str):
    """``net`` as a function of its input tensors (in ``in_keys`` order) returning ``out_key``: a plain
    ``TensorDictModule``'s own module, else a call through a TensorDict (any other critic a user passes)."""
    if isinstance(net, TensorDictModule) and not isinstance(net, TensorDictSequential) and len(net.out_keys) == 1:
        return net.module

    def through_tensordict(*inputs: torch.Tensor) -> torch.Tensor:
        td = TensorDict(dict(zip(net.in_keys, inputs, strict=True)), batch_size=inputs[0].shape[:1])
        return net(td).get(out_key)

    return through_tensordict
