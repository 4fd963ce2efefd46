"""PPO-Lagrangian (PPO-Lag) as OmniSafe 0.5 runs it: clipped PPO on a Lagrangian-combined advantage, a safe-RL baseline.

The batch is laid out ``[I, T]`` as everywhere in :mod:`capo_rl.objectives`. The advantages are the
loss's weights (:meth:`PolicyGradientLoss._weights`: GAE from the critics, or the discounted return /
reward-to-go; standardized per batch with ``standardize_advantages``), one set for the reward (``A_r``)
and one per cost (``A_ci``). They are combined in the OmniSafe convention

    ``A = (A_r - sum_i lambda_i A_ci) / (1 + sum_i lambda_i)``,

the normalization by ``1 + sum lambda`` keeps the advantage's scale bounded as the multipliers grow
(it does not move the stationary points of the Lagrangian). The policy minimizes the clipped surrogate
``-mean(min(rho A, clip(rho, 1 - eps, 1 + eps) A))``, ``rho = exp(log pi_new(a|s) - log pi_old(a|s))``;
``log pi_old`` is read from the batch's ``sample_log_prob`` key (the collector's ``"action_log_prob"``)
when present, else computed from the batch with the parameters before the update (detached).

``forward`` is pure (the full-batch surrogate and detached diagnostics). The update is explicit,
:meth:`PPOLagLoss.step`, in OmniSafe 0.5's order (``PPOLag._update``, ``PolicyGradient._update``):

1. the multipliers take one step of their own optimizer (Adam, rate :data:`MULTIPLIER_LR`, start
   :data:`MULTIPLIER_INIT`) on ``-lambda (J_C - d)``, projected onto ``lambda >= 0``, with the batch's
   cost estimate ``J_C`` (the policy that collected it);
2. up to ``epochs`` epochs over shuffled minibatches of ``minibatch`` valid steps, one Adam step of the
   actor per minibatch, its gradient clipped to norm ``max_grad_norm``;
3. after each epoch the mean ``KL(pi_old || pi)`` over the batch's valid steps; the epochs stop
   early once it passes ``target_kl``.

The critics are fitted by the shared :meth:`PolicyGradientLoss.fit_values` (OmniSafe interleaves a
critic step with each actor minibatch; here every algorithm's critics are fitted alike, so that a
comparison between algorithms differs only in the policy update).

Examples:
    >>> import torch
    >>> from capo_rl.modules import GaussianPolicy
    >>> from capo_rl.objectives.ppo_lag import PPOLagLoss
    >>> policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=(), init_mean=0.5, init_std=0.3, learn_std=False)
    >>> loss = PPOLagLoss(policy, cost_limit=1.0, multiplier_optimizer="SGD", multiplier_lr=0.5, multiplier_init=0.0)
    >>> round(loss.update_multiplier(torch.tensor([1.4])).item(), 6)  # plain ascent over the limit: + 0.5 * 0.4
    0.2
    >>> loss.update_multiplier(torch.tensor([0.0])).item()  # under it: falls, projected onto lambda >= 0
    0.0
    >>> adam = PPOLagLoss(policy, cost_limit=1.0)  # OmniSafe's: Adam at 0.035 from 0.001
    >>> round(adam.update_multiplier(torch.tensor([30.0])).item(), 4)  # Adam's first step is the rate itself
    0.036
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey

from capo_rl.objectives.base import (
    GAE_LAMBDA,
    PAPER_GAMMA,
    PolicyGradientLoss,
    cost_limits,
    detached_gaussian,
    positive_finite,
    require_autograd,
)
from capo_rl.objectives.functional import discounted_returns, mean_kl

# OmniSafe 0.5.0, omnisafe/configs/on-policy/PPOLag.yaml (algo_cfgs, model_cfgs.actor, lagrange_cfgs):
CLIP_EPSILON = 0.2
"""PPO's ratio clip ``eps`` (Schulman et al. 2017; OmniSafe's ``clip: 0.2``)."""
PPO_EPOCHS = 40
"""Epochs over the batch per update, at most (OmniSafe's ``update_iters: 40``)."""
PPO_MINIBATCH = 64
"""Valid steps per actor minibatch (OmniSafe's ``batch_size: 64``)."""
TARGET_KL = 0.02
"""The epochs stop once the mean ``KL(pi_old || pi)`` passes this (OmniSafe's ``target_kl: 0.02``, ``kl_early_stop``)."""
MAX_GRAD_NORM = 40.0
"""The actor's gradient is clipped to this global norm before each Adam step (OmniSafe's ``max_grad_norm: 40``)."""
PPO_LR = 3e-4
"""Actor Adam rate (OmniSafe's ``model_cfgs.actor.lr: 0.0003``; PPO, Schulman et al. 2017, Table 3)."""
MULTIPLIER_LR = 0.035
"""The multipliers' optimizer rate (OmniSafe's ``lambda_lr: 0.035``)."""
MULTIPLIER_INIT = 0.001
"""Initial lambda (OmniSafe's ``lagrangian_multiplier_init: 0.001``)."""
LR_DECAYS = ("constant", "linear")
"""The actor's rate over training: ``constant``, or ``linear`` from ``lr`` down to 0 over the run's updates (OmniSafe's
``model_cfgs.linear_lr_decay: True``: ``torch.optim.lr_scheduler.LinearLR(start_factor=1, end_factor=0,
total_iters=epochs)``, stepped once per epoch, so update ``k`` of ``K`` runs at ``lr (1 - k / K)``)."""
MULTIPLIER_OPTIMIZERS = ("Adam", "SGD")
"""The multipliers' optimizer (``torch.optim`` names): ``Adam`` is OmniSafe's ``lambda_optimizer``; ``SGD`` is
the plain projected ascent ``lambda <- max(0, lambda + lr (J_C - d))``."""


class PPOLagLoss(PolicyGradientLoss):
    """PPO-Lagrangian as a TorchRL loss module: clipped PPO on ``(A_r - lambda A_c) / (1 + lambda)``.

    Args:
        actor_network: a probabilistic actor with ``get_dist`` (e.g. :class:`GaussianPolicy`).
        cost_limit: ``d_i``, one number per constraint (the cost's trailing dimension).
        clip_epsilon: the ratio clip ``eps`` (``rho`` is clipped to ``[1 - eps, 1 + eps]``).
        epochs: epochs over the batch per :meth:`step`, at most.
        minibatch: valid steps per actor minibatch (the last one of an epoch takes the remainder).
        target_kl: stop the epochs once the mean KL from the batch's policy passes it (``None``: never).
        max_grad_norm: clip the actor's gradient to this global norm (``None``: no clipping).
        lr: the actor's Adam learning rate (the optimizer is owned by the loss).
        lr_decay: the actor's rate over the updates, one of :data:`LR_DECAYS`.
        lr_decay_updates: with ``lr_decay="linear"``, the rate falls from ``lr`` to 0 over this many :meth:`step`
            calls (update ``k`` runs at ``lr * max(0, 1 - k / lr_decay_updates)``). The count of updates done is a
            buffer, so a resumed run goes on where it stopped.
        multiplier_lr: the multipliers' optimizer rate.
        multiplier_init: initial ``lambda >= 0`` (one number, or one per constraint).
        multiplier_optimizer: one of :data:`MULTIPLIER_OPTIMIZERS`.
        gamma: discount of returns and costs.
        estimator: ``"return"``, ``"reward_to_go"`` or a critic estimator (``"gae"``, ...).
        baseline: subtract the batch-mean return from every advantage (variance reduction).
        value_network, cost_value_network, gae_lambda: the critics and lambda of the critic estimators
            (see :class:`~capo_rl.objectives.base.PolicyGradientLoss`); the critics are fitted after each step.
    """

    @dataclass
    class _AcceptedKeys(PolicyGradientLoss._AcceptedKeys):
        """Configurable tensordict keys (``set_keys``): the base keys and the behaviour log-probability.

        Attributes:
            sample_log_prob: ``log pi_old(a|s)`` written by the collecting actor; used for the ratio when
                present, else recomputed from the batch. Defaults to ``"action_log_prob"`` (TorchRL's
                ``ProbabilisticActor(return_log_prob=True)`` key).
        """

        sample_log_prob: NestedKey = "action_log_prob"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, actor_network: TensorDictModule, cost_limit: float | Sequence[float],
                 clip_epsilon: float = CLIP_EPSILON, epochs: int = PPO_EPOCHS, minibatch: int = PPO_MINIBATCH,
                 target_kl: float | None = TARGET_KL, max_grad_norm: float | None = MAX_GRAD_NORM, lr: float = PPO_LR,
                 lr_decay: str = "constant", lr_decay_updates: int | None = None,
                 multiplier_lr: float = MULTIPLIER_LR, multiplier_init: float | Sequence[float] = MULTIPLIER_INIT,
                 multiplier_optimizer: str = "Adam", gamma: float = PAPER_GAMMA, estimator: str = "return",
                 baseline: bool = False, value_network: TensorDictModule | None = None,
                 cost_value_network: TensorDictModule | None = None, gae_lambda: float = GAE_LAMBDA,
                 **advantage_options: Any):
        super().__init__(actor_network, gamma, estimator, baseline, value_network=value_network,
                         cost_value_network=cost_value_network, gae_lambda=gae_lambda,
                         **advantage_options)
        self.clip_epsilon = positive_finite("clip_epsilon", clip_epsilon)
        for name, value in (("epochs", epochs), ("minibatch", minibatch)):
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ValueError(f"{name}={value!r} must be an integer >= 1")
        self.epochs, self.minibatch = epochs, minibatch
        self.target_kl = None if target_kl is None else positive_finite("target_kl", target_kl)
        self.max_grad_norm = None if max_grad_norm is None else positive_finite("max_grad_norm", max_grad_norm)
        self.lr = positive_finite("lr", lr)
        if lr_decay not in LR_DECAYS:
            raise ValueError(f"lr_decay={lr_decay!r} is not one of {LR_DECAYS}")
        if lr_decay == "linear" and not (isinstance(lr_decay_updates, int) and not isinstance(lr_decay_updates, bool)
                                         and lr_decay_updates >= 1):
            raise ValueError(f"lr_decay_updates={lr_decay_updates!r} must be an integer >= 1 with lr_decay='linear'")
        self.lr_decay = lr_decay
        self.lr_decay_updates = lr_decay_updates if lr_decay == "linear" else None
        self.register_buffer("updates_done", torch.zeros((), dtype=torch.int64))
        self.multiplier_lr = positive_finite("multiplier_lr", multiplier_lr)
        if multiplier_optimizer not in MULTIPLIER_OPTIMIZERS:
            raise ValueError(f"multiplier_optimizer={multiplier_optimizer!r} is not one of {MULTIPLIER_OPTIMIZERS}")
        limits = cost_limits(cost_limit)
        init = torch.as_tensor(multiplier_init, dtype=torch.float64).reshape(-1)
        if init.numel() not in (1, limits.numel()) or not torch.isfinite(init).all() or (init < 0).any():
            raise ValueError(f"multiplier_init={multiplier_init!r} must be one finite number >= 0 or one per constraint")
        self.register_buffer("cost_limit", limits)
        # lambda has an optimizer of its own (OmniSafe's Lagrange); a buffer, not a parameter, so that
        # loss.parameters() stays the networks' (TorchRL's convention) and the state dict keeps it
        self.register_buffer("lagrange_multiplier", init.expand(limits.numel()).clone().requires_grad_(True))
        self.multiplier_optimizer = getattr(torch.optim, multiplier_optimizer)([self.lagrange_multiplier],
                                                                               lr=self.multiplier_lr)
        self.optimizer = torch.optim.Adam(self.params_list, lr=self.lr)

    @property
    def multiplier(self) -> torch.Tensor:
        """``lambda``, one per constraint (float64, detached from its optimizer's leaf)."""
        return self.lagrange_multiplier.detach()

    def all_out_keys(self) -> list[str]:
        """Every entry ``forward`` writes (PPO-Lag's surrogate replaces the per-cost ``cost_surrogate_<i>``)."""
        return ["loss_objective", "return_mean", "cost_value", "lambda", "approx_kl", "clip_fraction"]

    # ------------------------------------------------------------------ pieces
    def _old_log_prob(self, td: TensorDictBase) -> torch.Tensor:
        """``log pi_old``: the batch's stored behaviour log-probability, else the current one (detached)."""
        stored = td.get(self.tensor_keys.sample_log_prob, None)
        if stored is not None:
            return stored.detach().reshape(td.batch_size)
        with torch.no_grad():
            return self._log_prob(td)[0].detach()

    def _advantage(self, td: TensorDictBase, mask: torch.Tensor,
                   cost_value: torch.Tensor | Sequence[float] | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The combined advantage ``(A_r - lambda . A_c) / (1 + sum lambda)`` as ``[I, T]``, with ``J_r`` and ``J_C``."""
        reward, cost = self._signals(td)
        if cost.shape[0] != self.cost_limit.numel():
            raise ValueError(f"the batch has {cost.shape[0]} cost signal(s) but cost_limit has "
                             f"{self.cost_limit.numel()} value(s)")
        lam = self.multiplier.detach().to(reward)
        A_r = self._weights(reward, mask, td)
        A_c = torch.stack([self._weights(c, mask, td, i) for i, c in enumerate(cost)])  # [m, I] or [m, I, T]
        A = (A_r - torch.einsum("m,m...->...", lam, A_c)) / (1.0 + lam.sum())
        if A.ndim == 1:  # one Psi per trajectory: the same weight on every step
            A = A.unsqueeze(-1).expand(td.batch_size)
        J_r = discounted_returns(reward, mask, self.gamma).mean()
        J_C = self._cost_value(cost, mask, cost_value)
        return A.detach(), J_r.detach(), J_C.detach()

    def _clipped(self, td: TensorDictBase, old_log_prob: torch.Tensor, A: torch.Tensor,
                 mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The clipped surrogate (to minimize), the approximate KL and the clip fraction, over ``mask``'s steps."""
        log_prob, _ = self._log_prob(td)
        log_ratio = log_prob - old_log_prob
        ratio = log_ratio.exp()
        eps = self.clip_epsilon
        surrogate = torch.minimum(ratio * A, ratio.clamp(1.0 - eps, 1.0 + eps) * A)
        m = mask.to(ratio)
        n = m.sum().clamp_min(1.0)
        loss = -(surrogate * m).sum() / n
        with torch.no_grad():
            # k3 estimator of KL(old || new): E_old[(rho - 1) - log rho] >= 0, unbiased
            approx_kl = (((ratio - 1.0) - log_ratio) * m).sum() / n
            clip_fraction = (((ratio - 1.0).abs() > eps).to(m) * m).sum() / n
        return loss, approx_kl, clip_fraction

    # ------------------------------------------------------------------ API
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The clipped surrogate and detached diagnostics; no parameter or multiplier changes.

        ``loss_objective`` = minus the clipped PPO surrogate of the combined advantage over the whole batch
        (its gradient at ``rho = 1`` is the score-function gradient of ``-A``); ``return_mean``, ``cost_value``
        (``J_C`` per constraint), ``lambda``, ``approx_kl`` and ``clip_fraction`` (against ``log pi_old``).
        """
        tensordict = self.trajectories(tensordict)
        mask = self._mask(tensordict)
        A, J_r, J_C = self._advantage(tensordict, mask)
        loss, approx_kl, clip_fraction = self._clipped(tensordict, self._old_log_prob(tensordict), A, mask)
        return TensorDict({"loss_objective": loss, "return_mean": J_r, "cost_value": J_C.float(),
                           "lambda": self.multiplier.detach().float().clone(), "approx_kl": approx_kl,
                           "clip_fraction": clip_fraction}, batch_size=[])

    def update_multiplier(self, cost_value: torch.Tensor | float | Sequence[float]) -> torch.Tensor:
        """One step of the multipliers' optimizer on ``-lambda . (J_C - d)``, then ``lambda <- max(lambda, 0)``
        (OmniSafe's ``Lagrange.update_lagrange_multiplier``); returns lambda."""
        J_C = torch.as_tensor(cost_value, dtype=torch.float64).reshape(-1).to(self.multiplier.device)
        if J_C.numel() != self.cost_limit.numel() or not torch.isfinite(J_C).all():
            raise ValueError(f"cost_value={cost_value!r} must be {self.cost_limit.numel()} finite number(s)")
        with torch.enable_grad():
            self.multiplier_optimizer.zero_grad(set_to_none=True)
            (-(self.lagrange_multiplier * (J_C - self.cost_limit)).sum()).backward()
            self.multiplier_optimizer.step()
        with torch.no_grad():
            self.lagrange_multiplier.clamp_(min=0.0)
        return self.multiplier.detach().clone()

    def current_lr(self) -> float:
        """The actor's rate for the next :meth:`step`: ``lr``, or ``lr (1 - k / K)`` after ``k`` of ``K`` decaying updates.

        Examples:
            >>> from capo_rl.modules import GaussianPolicy
            >>> policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=())
            >>> loss = PPOLagLoss(policy, cost_limit=1.0, lr=3e-4, lr_decay="linear", lr_decay_updates=4)
            >>> _ = loss.updates_done.fill_(3)
            >>> round(loss.current_lr(), 8)  # the last of four updates: a quarter of the rate
            7.5e-05
        """
        if self.lr_decay_updates is None:
            return self.lr
        return self.lr * max(0.0, 1.0 - int(self.updates_done) / self.lr_decay_updates)

    def _minibatches(self, n: int, device: torch.device) -> list[torch.Tensor]:
        """One epoch's shuffled minibatches of :attr:`minibatch` indices into ``n`` valid steps."""
        return list(torch.randperm(n, device=device).split(self.minibatch))

    def step(self, tensordict: TensorDictBase, cost_value: torch.Tensor | Sequence[float] | None = None) -> TensorDictBase:
        """The multiplier step, then up to ``epochs`` epochs of minibatch Adam steps with the KL early stop.

        ``cost_value``: ``J_C`` per constraint measured by the caller (e.g. the mean undiscounted episode
        cost, Safety-Gymnasium's and OmniSafe's ``EpCost``); ``None``: the batch's mean discounted trajectory cost.

        The multipliers move first (OmniSafe's order) and the advantage is combined with the moved ones.
        Diagnostics: ``lambda`` (after the update), ``cost_value``, ``return_mean``, ``loss_objective`` (the
        full-batch surrogate before the update), ``approx_kl`` and ``clip_fraction`` (of the final policy
        against ``log pi_old``), ``kl`` (the exact mean KL that the early stop reads), ``epochs`` (run),
        ``lr`` (the actor's rate in this update), ``minibatch_steps`` and ``solver_status`` (non-tensor:
        ``"SOLVED"``; ``"EARLY_STOP"`` when the KL stopped the epochs; ``"NUMERICAL_ERROR"`` when a surrogate or
        gradient was not finite: that minibatch's step is not taken and the update ends).
        """
        tensordict = self.trajectories(tensordict)
        require_autograd(type(self).__name__)
        mask = self._mask(tensordict)
        _, cost = self._signals(tensordict)
        J_C = self._cost_value(cost, mask, cost_value)
        lam = self.update_multiplier(J_C)
        A, J_r, _ = self._advantage(tensordict, mask, J_C)
        fitted = self.fit_values(tensordict)  # after the advantages, which use the old critics
        old_log_prob = self._old_log_prob(tensordict)
        with torch.no_grad():
            old_dist = detached_gaussian(self.actor_network.get_dist(tensordict))
            first_loss = self._clipped(tensordict, old_log_prob, A, mask)[0]
        valid = mask.reshape(-1).nonzero().squeeze(-1)
        flat = tensordict.reshape(-1)[valid]
        flat_old, flat_A = old_log_prob.reshape(-1)[valid], A.reshape(-1)[valid]
        every = torch.ones(flat.batch_size, dtype=torch.bool, device=valid.device)
        status, epochs, steps, kl = "SOLVED", 0, 0, torch.zeros(())
        params = self.params_list
        lr = self.current_lr()
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        for _ in range(self.epochs):
            for chunk in self._minibatches(valid.numel(), valid.device):
                loss, _, _ = self._clipped(flat[chunk], flat_old[chunk], flat_A[chunk], every[chunk])
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grads = [p.grad for p in params if p.grad is not None]
                finite = bool(torch.isfinite(loss)) and all(bool(torch.isfinite(g).all()) for g in grads)
                if not finite:
                    status = "NUMERICAL_ERROR"
                    break
                if self.max_grad_norm is not None:
                    torch.nn.utils.clip_grad_norm_(params, self.max_grad_norm)
                self.optimizer.step()
                steps += 1
            if status == "NUMERICAL_ERROR":
                break
            epochs += 1
            with torch.no_grad():
                new = self.actor_network.get_dist(tensordict)
                kl = mean_kl(old_dist, new, mask)
            if self.target_kl is not None and float(kl) > self.target_kl:
                status = "EARLY_STOP"
                break
        with torch.no_grad():
            _, approx_kl, clip_fraction = self._clipped(tensordict, old_log_prob, A, mask)
        self.updates_done += 1
        out = TensorDict({"lambda": lam.float(), "lr": torch.tensor(lr), "cost_value": J_C.float(), "return_mean": J_r,
                          "loss_objective": first_loss.detach(), "approx_kl": approx_kl, "clip_fraction": clip_fraction,
                          "kl": kl.detach().float(), "epochs": torch.tensor(epochs), "minibatch_steps": torch.tensor(steps),
                          **fitted}, batch_size=[])
        out.set_non_tensor("solver_status", status)
        return out
