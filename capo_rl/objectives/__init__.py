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

Examples:
    >>> from capo_rl.objectives import CAPOLoss, CPOCase, PGLoss
    >>> CAPOLoss.default_keys().cost, PGLoss.default_keys().mask, CPOCase.INFEASIBLE_RECOVERY.name
    ('cost', ('collector', 'mask'), 'INFEASIBLE_RECOVERY')
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the eager imports, for type checkers and IDEs
    from capo_rl.objectives.base import PolicyGradientLoss
    from capo_rl.objectives.capo import CAPOLoss
    from capo_rl.objectives.cpo import CPOCase, CPOLoss
    from capo_rl.objectives.pg import PGLoss
    from capo_rl.objectives.ppo_lag import PPOLagLoss
    from capo_rl.objectives.trpo import TRPOLoss

_MODULE_OF = {"CAPOLoss": "capo", "CPOCase": "cpo", "CPOLoss": "cpo", "PGLoss": "pg", "PPOLagLoss": "ppo_lag",
              "PolicyGradientLoss": "base", "TRPOLoss": "trpo"}
"""Exported name -> the submodule that defines it (PEP 562 lazy attributes)."""

__all__ = ["CAPOLoss", "CPOCase", "CPOLoss", "PGLoss", "PPOLagLoss", "PolicyGradientLoss", "TRPOLoss"]


def __getattr__(name: str) -> Any:
    """Import the submodule that defines ``name`` on first access."""
    if name not in _MODULE_OF:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_MODULE_OF[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
