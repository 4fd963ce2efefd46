"""Shared machinery of the trust-region losses (TRPO, CPO): natural-gradient solves, importance-weighted
surrogates and the backtracking line search.

Every trust-region update here has the same shape: solve ``H x = v`` by conjugate gradient with ``H`` the
damped Fisher ``F + damping I`` applied as Fisher-vector products, scale a step to the KL bound ``delta``,
then backtrack it until the importance-weighted surrogates and the measured mean KL accept it.

Sign convention (as in :mod:`capo_rl.objectives.base`): ``g`` is the gradient of the *minimized*
``J = -J_reward``; a descent step is ``-x`` with ``x = H^{-1} g``.

Examples:
    >>> import torch
    >>> from capo_rl.objectives.trust_region import backtracking_line_search, importance_surrogate
    >>> log_prob = torch.zeros(2, 1); mask = torch.ones(2, 1, dtype=torch.bool)
    >>> importance_surrogate(log_prob, log_prob, torch.tensor([1.0, 3.0]), mask).item()  # ratio 1: mean Psi
    2.0
    >>> theta = torch.zeros(1)
    >>> res = backtracking_line_search(lambda v: theta.copy_(v), torch.zeros(1), torch.ones(1),
    ...                                accept=lambda: bool(theta.item() <= 0.5), decay=0.5, max_steps=5)
    >>> res.accepted, res.fraction, res.backtracks, theta.item()
    (True, 0.5, 1, 0.5)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule

from capo_rl.objectives.base import (
    GAE_LAMBDA,
    PAPER_DELTA,
    PAPER_GAMMA,
    PolicyGradientLoss,
    detached_gaussian,
    positive_finite,
)
from capo_rl.objectives.functional import assign_flat_params, flat_params, mean_kl
from capo_rl.objectives.signal_fraction import cost_signal_terms
from capo_rl.optim import conjugate_gradient
from capo_rl.optim.cg import CGResult, MatVec

DEFAULT_DAMPING = 0.1
"""Damping of the Fisher-vector products, ``H = F + damping I`` (Schulman et al. 2015, App. C; also the
reference code of Achiam et al. 2017)."""
DEFAULT_CG_ITERS = 10
"""Conjugate-gradient iterations for ``H x = g`` (Schulman et al. 2015, App. C: k = 10)."""
DEFAULT_BACKTRACK_DECAY = 0.8
"""Step-fraction decay of the backtracking line search (Achiam et al. 2017 reference code)."""
DEFAULT_BACKTRACK_STEPS = 15
"""Tries of the backtracking line search, the full step included (0.8^14 ~ 4% of the full step)."""
CURVATURE_FLOOR = 1e-12
"""``x^T H x`` (or ``g^T H^{-1} g``) below this means the direction is (numerically) zero: no step."""


# ---------------------------------------------------------------------------- pure functions
def natural_direction(hvp: MatVec, v: torch.Tensor, cg_iters: int = DEFAULT_CG_ITERS) -> CGResult:
    """``H^{-1} v`` by conjugate gradient (:func:`capo_rl.optim.conjugate_gradient`) on ``hvp``."""
    return conjugate_gradient(hvp, v, max_iter=cg_iters)


def importance_surrogate(log_prob: torch.Tensor, old_log_prob: torch.Tensor, weights: torch.Tensor,
                         mask: torch.Tensor) -> torch.Tensor:
    """Mean over trajectories of ``ratio * Psi``, the importance-weighted surrogate.

    ``weights`` ``[I]`` (one ``Psi_i`` per trajectory): the trajectory ratio
    ``prod_t pi(a_t|s_t) / pi_old(a_t|s_t)``; ``[I, T]`` (reward-to-go): per-step ratios, summed over
    ``t``. At ``log_prob == old_log_prob`` its gradient is the score-function estimate of
    :func:`capo_rl.objectives.functional.score_function_surrogate`.
    """
    w = weights.detach()
    log_ratio = (log_prob - old_log_prob.detach()) * mask
    if w.ndim == log_prob.ndim - 1:
        return (log_ratio.sum(-1).exp() * w).mean()
    return (log_ratio.exp() * mask * w).sum(-1).mean()


@dataclass
class LineSearchResult:
    """Outcome of :func:`backtracking_line_search`.

    Attributes:
        accepted: whether some fraction of the step was accepted (else the start is restored).
        fraction: the accepted fraction of the full step (0 when none was).
        backtracks: how many times the step was shrunk before acceptance (``max_steps`` when none was).
    """

    accepted: bool
    fraction: float
    backtracks: int


def backtracking_line_search(assign: Callable[[torch.Tensor], object], theta_old: torch.Tensor,
                             full_step: torch.Tensor, accept: Callable[[], bool],
                             decay: float = DEFAULT_BACKTRACK_DECAY,
                             max_steps: int = DEFAULT_BACKTRACK_STEPS) -> LineSearchResult:
    """Try ``theta_old + decay^k full_step`` for ``k = 0 .. max_steps - 1``; keep the first that ``accept()``s.

    ``assign(theta)`` writes the parameters; ``accept()`` judges the parameters just written. When no
    fraction is accepted, ``theta_old`` is written back.
    """
    for k in range(max_steps):
        fraction = decay**k
        assign(theta_old + fraction * full_step)
        if accept():
            return LineSearchResult(True, fraction, k)
    assign(theta_old)
    return LineSearchResult(False, 0.0, max_steps)


# ---------------------------------------------------------------------------- the shared loss
@dataclass
class _TrustRegionBatch:
    """What a trust-region step needs from one batch, computed once at ``theta_old``."""

    g: torch.Tensor
    P: torch.Tensor
    J_C: torch.Tensor
    old: torch.distributions.Distribution
    old_log_prob: torch.Tensor
    mask: torch.Tensor
    reward_weights: torch.Tensor
    cost_weights: list[torch.Tensor]
    theta_old: torch.Tensor
    hvp: MatVec
    fitted: TensorDictBase | None = None
    """The critics' fit (``value_loss``, ``cost_value_loss``), reported with the step's diagnostics."""
    cost_scale: torch.Tensor | None = None
    """The factors ``P``'s rows were scaled by (:attr:`PolicyGradientLoss.cost_gradient_scale`), which scale the
    line search's cost changes too; ``None``: unscaled."""
    signal: dict[str, torch.Tensor] | None = None
    """The split-half terms of the unscaled cost rows (:func:`~capo_rl.objectives.signal_fraction.cost_signal_terms`),
    where :attr:`PolicyGradientLoss.measure_cost_signal` asks for them."""


class TrustRegionLoss(PolicyGradientLoss):
    """A :class:`PolicyGradientLoss` with the damped-Fisher solve and the KL line search (TRPO, CPO).

    Its constructor is the one TRPO uses as it is and CPO extends with its ``cost_limit``, so the
    trust-region settings, their defaults and their checks are written once, here.

    Args:
        actor_network: a probabilistic actor with ``get_dist`` (a (squashed) Gaussian policy).
        delta: KL trust-region size (default: CAPO's :data:`~capo_rl.objectives.base.PAPER_DELTA`).
        gamma: discount of returns and costs.
        estimator: ``"return"``, ``"reward_to_go"`` or ``"gae"``.
        baseline: subtract the batch-mean return (and cost) (variance reduction).
        damping: Fisher damping, ``H = F + damping I``.
        cg_iters: conjugate-gradient iterations.
        backtrack_decay: line-search step decay, in ``(0, 1)``.
        backtrack_steps: line-search tries, ``>= 1``.
        value_network, cost_value_network, gae_lambda: the critics and lambda of ``estimator="gae"``
            (see :class:`~capo_rl.objectives.base.PolicyGradientLoss`); the critics are fitted after each step.
    """

    def __init__(self, actor_network: TensorDictModule, delta: float = PAPER_DELTA, gamma: float = PAPER_GAMMA,
                 estimator: str = "return", baseline: bool = False, damping: float = DEFAULT_DAMPING,
                 cg_iters: int = DEFAULT_CG_ITERS, backtrack_decay: float = DEFAULT_BACKTRACK_DECAY,
                 backtrack_steps: int = DEFAULT_BACKTRACK_STEPS,
                 value_network: TensorDictModule | None = None, cost_value_network: TensorDictModule | None = None,
                 gae_lambda: float = GAE_LAMBDA, **advantage_options: Any):
        super().__init__(actor_network, gamma, estimator, baseline, value_network=value_network,
                         cost_value_network=cost_value_network, gae_lambda=gae_lambda,
                         **advantage_options)
        delta = positive_finite("delta", delta)
        if not (damping >= 0 and math.isfinite(damping)):
            raise ValueError(f"damping={damping!r} must be a non-negative finite number")
        if not (isinstance(cg_iters, int) and cg_iters >= 1):
            raise ValueError(f"cg_iters={cg_iters!r} must be an integer >= 1")
        if not 0.0 < backtrack_decay < 1.0:
            raise ValueError(f"backtrack_decay={backtrack_decay!r} must lie in (0, 1)")
        if not (isinstance(backtrack_steps, int) and backtrack_steps >= 1):
            raise ValueError(f"backtrack_steps={backtrack_steps!r} must be an integer >= 1")
        self.delta = delta
        self.damping = damping
        self.cg_iters = cg_iters
        self.backtrack_decay = backtrack_decay
        self.backtrack_steps = backtrack_steps

    def _prepare(self, td: TensorDictBase, cost_value: torch.Tensor | Sequence[float] | None = None) -> _TrustRegionBatch:
        """Gradients, the detached old policy and log-probs, the Psi weights and ``v -> H v`` at ``theta_old``."""
        with self.one_estimate_per_batch():  # the gradients' weights, the line search's and the critics' targets
            return self._prepare_batch(td, cost_value)

    def _prepare_batch(self, td: TensorDictBase,
                       cost_value: torch.Tensor | Sequence[float] | None = None) -> _TrustRegionBatch:
        params = self.params_list
        g, P, J_C, dist, mask = self._gradients(td, cost_value)
        old = detached_gaussian(dist)
        with torch.no_grad():
            old_log_prob = self._log_prob(td)[0].detach()
        reward, cost = self._signals(td)

        fisher = self.fisher_product(td, mask, old)

        def hvp(v: torch.Tensor) -> torch.Tensor:
            return fisher(v) + self.damping * v

        signal = (cost_signal_terms(self, td, P, lambda v: natural_direction(hvp, v, self.cg_iters).x, cost_value)
                  if self.measure_cost_signal else None)  # before the critics' fit
        scaled = self._scaled_cost_rows(P)
        batch = _TrustRegionBatch(g=g, P=scaled, J_C=J_C, old=old, old_log_prob=old_log_prob, mask=mask,
                                 reward_weights=self._surrogate_weights(reward, mask, td).detach(),
                                 cost_weights=[self._surrogate_weights(c, mask, td, i).detach()
                                               for i, c in enumerate(cost)],
                                 theta_old=flat_params(params), hvp=hvp, signal=signal,
                                 cost_scale=None if scaled is P else self.cost_gradient_scale)
        batch.fitted = self.fit_values(td)  # after the weights, which use the old critics
        return batch

    @torch.no_grad()
    def _evaluate(self, td: TensorDictBase, batch: _TrustRegionBatch) -> tuple[float, list[float], float]:
        """At the current parameters: the reward surrogate, the cost surrogates and the mean KL to ``pi_old``."""
        log_prob, dist = self._log_prob(td)
        reward = float(importance_surrogate(log_prob, batch.old_log_prob, batch.reward_weights, batch.mask))
        costs = [float(importance_surrogate(log_prob, batch.old_log_prob, w, batch.mask)) for w in batch.cost_weights]
        return reward, costs, float(mean_kl(batch.old, dist, batch.mask))

    def _line_search(self, td: TensorDictBase, batch: _TrustRegionBatch, full_step: torch.Tensor,
                     accept: Callable[[float, list[float], float], bool]) -> tuple[LineSearchResult, float]:
        """Backtrack ``full_step``; ``accept(reward_gain, cost_changes, kl)`` judges each try.

        Returns the search's result and the mean KL measured at the parameters it leaves.
        """
        params = self.params_list
        reward0, costs0, _ = self._evaluate(td, batch)
        last_kl = [0.0]

        def judge() -> bool:
            reward, costs, kl = self._evaluate(td, batch)
            last_kl[0] = kl
            if not (math.isfinite(reward) and math.isfinite(kl) and all(math.isfinite(c) for c in costs)):
                return False
            changes = [c - c0 for c, c0 in zip(costs, costs0, strict=True)]
            if batch.cost_scale is not None:  # the surrogate's change, shrunk as the rows the step was chosen with
                changes = [change * float(k) for change, k in zip(changes, batch.cost_scale.reshape(-1), strict=True)]
            return accept(reward - reward0, changes, kl)

        res = backtracking_line_search(lambda v: assign_flat_params(params, v), batch.theta_old, full_step, judge,
                                       self.backtrack_decay, self.backtrack_steps)
        return res, (last_kl[0] if res.accepted else 0.0)
