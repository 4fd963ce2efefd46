"""TRPO (Schulman et al. 2015) as a TorchRL loss module: the unconstrained trust-region baseline.

One :meth:`TRPOLoss.step` per batch: the natural gradient ``x = H^{-1} g`` by conjugate gradient on
damped Fisher-vector products, the full step ``-sqrt(2 delta / x^T H x) x`` and a backtracking line search
that keeps the first fraction that improves the importance-weighted reward surrogate with a measured mean
KL ``<= delta``. Costs are read and reported (``cost_value``) but ignored by the update.

``g`` is the gradient of the minimized ``J = -J_reward`` (see :mod:`capo_rl.objectives.base`).

Examples:
    The one-step "press" bandit (reward ``-(a - 2)^2``): TRPO heads for the unconstrained optimum mu = 2.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> from capo_rl.modules import GaussianPolicy
    >>> from capo_rl.objectives.trpo import TRPOLoss
    >>> _ = torch.manual_seed(0)
    >>> policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=(), init_mean=0.5, init_std=0.3, learn_std=False)
    >>> loss = TRPOLoss(policy, gamma=1.0, baseline=True)
    >>> for _ in range(5):
    ...     with torch.no_grad():
    ...         td = policy(TensorDict({"observation": torch.ones(256, 1, 1)}, batch_size=[256, 1]))
    ...     a = td["action"]
    ...     td["next"] = TensorDict({"reward": -(a - 2) ** 2, "cost": a}, batch_size=[256, 1])
    ...     info = loss.step(td)
    >>> info["solver_status"], bool(info["kl"] <= 0.05), policy.mean_of(torch.ones(1, 1)).item() > 0.8
    ('ACCEPTED', True, True)
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase

from capo_rl.objectives.trust_region import CURVATURE_FLOOR, TrustRegionLoss, natural_direction


class TRPOLoss(TrustRegionLoss):
    """Trust-region policy optimization (Schulman et al. 2015), reward only.

    Its constructor is :class:`~capo_rl.objectives.trust_region.TrustRegionLoss`'s, unchanged: the actor,
    then ``delta``, ``gamma``, ``estimator``, ``baseline``, ``damping``, ``cg_iters``, ``backtrack_decay``,
    ``backtrack_steps`` and the critics of ``estimator="gae"``, each with its default there.
    """

    def step(self, tensordict: TensorDictBase, cost_value: torch.Tensor | Sequence[float] | None = None) -> TensorDictBase:
        """One TRPO update of the actor's parameters from a batch; returns its diagnostics.

        ``cost_value``: ``J_C`` per constraint measured by the caller (e.g. the mean undiscounted episode
        cost, Safety-Gymnasium's convention); ``None``: the batch's mean discounted trajectory cost.

        Diagnostics: ``kl`` (measured after the step), ``cost_value``, ``step_norm``, ``step_fraction``,
        ``backtracks``, ``xHx`` and the non-tensor ``solver_status`` (``ACCEPTED``, ``LINE_SEARCH_FAILED``,
        ``ZERO_GRADIENT`` or ``NUMERICAL_ERROR``) and ``solver_message``.
        """
        tensordict = self.trajectories(tensordict)
        batch = self._prepare(tensordict, cost_value)
        g = batch.g
        if not bool(torch.isfinite(g).all()):
            return self._report(batch, "NUMERICAL_ERROR", "g is not finite: no step taken")
        cg = natural_direction(batch.hvp, g, self.cg_iters)
        x = cg.x
        xHx = float(x @ batch.hvp(x))
        if not (math.isfinite(xHx) and bool(torch.isfinite(x).all())):
            return self._report(batch, "NUMERICAL_ERROR", f"x^T H x = {xHx} is not finite: no step taken")
        if xHx <= CURVATURE_FLOOR:
            return self._report(batch, "ZERO_GRADIENT", "x^T H x is (numerically) zero: no step taken", xHx=xHx)
        full_step = -math.sqrt(2.0 * self.delta / xHx) * x
        res, kl = self._line_search(tensordict, batch, full_step,
                                    lambda gain, _costs, kl: gain > 0 and kl <= self.delta)
        if not res.accepted:
            return self._report(batch, "LINE_SEARCH_FAILED", f"no step of {self.backtrack_steps} improved the "
                                "surrogate within the KL bound: no step taken", xHx=xHx, backtracks=res.backtracks)
        return self._report(batch, "ACCEPTED", f"accepted after {res.backtracks} backtrack(s); CG: {cg.message}",
                            xHx=xHx, kl=kl, step=res.fraction * full_step, fraction=res.fraction,
                            backtracks=res.backtracks)

    @staticmethod
    def _report(batch, status: str, message: str, xHx: float = 0.0, kl: float = 0.0, step: torch.Tensor | None = None,
                fraction: float = 0.0, backtracks: int = 0) -> TensorDict:
        out = TensorDict({"kl": torch.tensor(kl), "cost_value": batch.J_C.float(),
                          "step_norm": torch.tensor(0.0 if step is None else float(step.norm())),
                          "step_fraction": torch.tensor(fraction), "backtracks": torch.tensor(backtracks),
                          "xHx": torch.tensor(xHx), **batch.fitted}, batch_size=[])
        out.set_non_tensor("solver_status", status)
        out.set_non_tensor("solver_message", message)
        return out
