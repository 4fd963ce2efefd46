"""Policy-optimization losses (CAPO and its baselines) as TorchRL loss modules.

Each is a TorchRL ``LossModule`` with a pure ``forward`` and an explicit ``step(batch)`` update:

| class | method |
|---|---|
| :class:`CAPOLoss` | constraint-aware policy optimization (the paper's Algorithm 1) |
| :class:`PGLoss` | vanilla policy gradient, constant rate (the paper's "vanilla RL") |
| :class:`TRPOLoss` | trust-region policy optimization (ignores costs) |
| :class:`CPOLoss` | constrained policy optimization (Achiam et al. 2017), cases in :class:`CPOCase` |
| :class:`PPOLagLoss` | clipped PPO on a Lagrangian of reward and cost |

Examples:
    >>> from capo_rl.objectives import CAPOLoss, CPOCase, PGLoss
    >>> CAPOLoss.default_keys().cost, PGLoss.default_keys().mask, CPOCase.INFEASIBLE_RECOVERY.name
    ('cost', ('collector', 'mask'), 'INFEASIBLE_RECOVERY')
"""

from capo_rl.objectives.base import PolicyGradientLoss
from capo_rl.objectives.capo import CAPOLoss, PGLoss
from capo_rl.objectives.cpo import CPOCase, CPOLoss
from capo_rl.objectives.ppo_lag import PPOLagLoss
from capo_rl.objectives.trpo import TRPOLoss

__all__ = ["CAPOLoss", "CPOCase", "CPOLoss", "PGLoss", "PPOLagLoss", "PolicyGradientLoss",
           "TRPOLoss"]
