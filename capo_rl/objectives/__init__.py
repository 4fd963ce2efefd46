"""Policy-optimization losses (CAPO and its baselines) as TorchRL loss modules, one loss per module.

Each is a TorchRL ``LossModule`` with a pure ``forward`` and an explicit ``step(batch)`` update:

| class (module) | method |
|---|---|
| :class:`CAPOLoss` (``capo``) | constraint-aware policy optimization (the paper's Algorithm 1) |
| :class:`PGLoss` (``pg``) | vanilla policy gradient, constant rate (the paper's "vanilla RL") |
| :class:`TRPOLoss` (``trpo``) | trust-region policy optimization (ignores costs) |
| :class:`CPOLoss` (``cpo``) | constrained policy optimization (Achiam et al. 2017), cases in :class:`CPOCase` |
| :class:`PPOLagLoss` (``ppo_lag``) | clipped PPO on a Lagrangian of reward and cost |

What they share lives in :mod:`~capo_rl.objectives.base` (keys, estimates, the shared constants) and
:mod:`~capo_rl.objectives.trust_region` (TRPO's and CPO's solve and line search); a loss module never
imports another loss. The names below are loaded on first use, so importing one loss module (say
``capo_rl.objectives.capo``) loads only that loss and what it shares.

**Summing the** ``loss_*`` **entries of** ``forward`` **is not CAPO** (nor CPO, TRPO): it is a
policy-gradient step on a fixed lambda = 1 penalty. The constrained update happens only in ``step``.

Examples:
    >>> from capo_rl.objectives import CAPOLoss, CPOCase, PGLoss
    >>> CAPOLoss.default_keys().cost, PGLoss.default_keys().mask, CPOCase.INFEASIBLE_RECOVERY.name
    ('cost', ('collector', 'mask'), 'INFEASIBLE_RECOVERY')

    A TorchRL user's loop: a ``Collector``'s flat batches (episode boundaries inside, the last
    episode cut off) go straight into ``loss.step``, with torchrl's GAE on learned reward and cost
    critics. Any of the five losses takes the place of ``CAPOLoss`` here.

    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl.collectors import Collector
    >>> from torchrl.objectives import ValueEstimators
    >>> from capo_rl.algos.env_factory import make_env
    >>> from capo_rl.modules import GaussianPolicy
    >>> _ = torch.manual_seed(0)
    >>> env, _ = make_env("capo_rl/PendulumCost-v0", max_episode_steps=100, seed=0)  # writes ("next", "cost")
    >>> policy = GaussianPolicy(obs_dim=3, action_dim=1, hidden=(32,), init_std=0.5)
    >>> critic = TensorDictModule(torch.nn.Linear(3, 1), in_keys=["observation"], out_keys=["state_value"])
    >>> cost_critic = TensorDictModule(torch.nn.Linear(3, 1), in_keys=["observation"], out_keys=["state_cost_value"])
    >>> loss = CAPOLoss(policy, cost_limit=5.0, delta=0.05).make_value_estimator(
    ...     ValueEstimators.GAE, value_network=critic, cost_value_network=cost_critic, lmbda=0.95)
    >>> collector = Collector(env, policy, frames_per_batch=250, total_frames=500, auto_register_policy_transforms=False)
    >>> metrics = []
    >>> for batch in collector:  # flat [250] batches: 2.5 episodes each
    ...     info = loss.step(batch)  # one CAPO update, then one fit of both critics
    ...     metrics.append({"kl": float(info["kl"]), "lambda": info["lambda"].tolist(),
    ...                     "status": info["solver_status"], "value_loss": float(info["value_loss"])})
    >>> collector.shutdown()
    >>> len(metrics), all(m["kl"] <= 0.05 * (1 + 1e-4) for m in metrics), metrics[1]["value_loss"] < metrics[0]["value_loss"]
    (2, True, True)
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the eager imports, for type checkers and IDEs
    from capo_rl.objectives.action_bound import ActionQuantileBound
    from capo_rl.objectives.base import PolicyGradientLoss
    from capo_rl.objectives.capo import CAPOLoss
    from capo_rl.objectives.cpo import CPOCase, CPOLoss
    from capo_rl.objectives.pg import PGLoss
    from capo_rl.objectives.ppo_lag import PPOLagLoss
    from capo_rl.objectives.trpo import TRPOLoss

_MODULE_OF = {"ActionQuantileBound": "action_bound", "CAPOLoss": "capo", "CPOCase": "cpo", "CPOLoss": "cpo",
              "PGLoss": "pg", "PPOLagLoss": "ppo_lag", "PolicyGradientLoss": "base", "TRPOLoss": "trpo"}
"""Exported name -> the submodule that defines it (PEP 562 lazy attributes)."""

__all__ = ["ActionQuantileBound", "CAPOLoss", "CPOCase", "CPOLoss", "PGLoss", "PPOLagLoss", "PolicyGradientLoss", "TRPOLoss"]


def __getattr__(name: str) -> Any:
    """Import the submodule that defines ``name`` on first access."""
    if name not in _MODULE_OF:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_MODULE_OF[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
