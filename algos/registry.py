"""The algorithms the trainer knows: each name's loss class and the :class:`~capo_rl.algos.config.TrainConfig` fields it uses.

One table, :data:`ALGORITHMS`, read by the config (its ``algo`` choices and the check that no field
an algorithm ignores was set), the trainer (which passes a loss exactly its fields) and the paper
sweep (which gives each algorithm only its fields):

| algo | loss | fields |
|---|---|---|
| ``capo`` | :class:`~capo_rl.objectives.capo.CAPOLoss` | cost_limit, delta, schedule, action_bound, action_bound_z, |
| | | action_bound_rows, metric, damping, step_length, recovery, + :data:`ADVANTAGE_FIELDS` |
| ``pg`` | :class:`~capo_rl.objectives.pg.PGLoss` | lr, max_grad_norm, + :data:`ADVANTAGE_FIELDS` |
| ``trpo`` | :class:`~capo_rl.objectives.trpo.TRPOLoss` | delta, damping, + :data:`ADVANTAGE_FIELDS` |
| ``cpo`` | :class:`~capo_rl.objectives.cpo.CPOLoss` | cost_limit, delta, damping, + :data:`ADVANTAGE_FIELDS` |
| ``ppo_lag`` | :class:`~capo_rl.objectives.ppo_lag.PPOLagLoss` | cost_limit, lr, max_grad_norm, lr_decay, |
| | | + :data:`ADVANTAGE_FIELDS` |

:data:`ADVANTAGE_FIELDS` (every loss): gamma, estimator, baseline, gae_lambda, value_lr, value_epochs,
value_minibatch, standardize_advantages, scale_cost_advantages, surrogate_mean, cost_units.

A field listed for no algorithm (``seed``, ``hidden``, ``iterations``, ...) belongs to the trainer and
is used by every algorithm; :data:`LOSS_FIELDS` are those listed for some algorithm. ``cost_limit`` is
both: the constrained losses take it, and the trainer measures every algorithm's feasibility against it.

Examples:
    >>> from capo_rl.algos.registry import ALGORITHMS, unused_fields
    >>> ALGORITHMS["pg"].loss.__name__, ALGORITHMS["pg"].fields[:4]
    ('PGLoss', ('lr', 'max_grad_norm', 'gamma', 'estimator'))
    >>> unused_fields("trpo")[:6]  # cost_limit: the trainer reports feasibility against it for every algorithm
    ('schedule', 'action_bound', 'action_bound_z', 'action_bound_rows', 'metric', 'step_length')
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from capo_rl.algos.choices import ALGOS, check_listed
from capo_rl.objectives.base import PolicyGradientLoss
from capo_rl.objectives.capo import CAPOLoss
from capo_rl.objectives.cpo import CPOLoss
from capo_rl.objectives.pg import PGLoss
from capo_rl.objectives.ppo_lag import PPOLagLoss
from capo_rl.objectives.trpo import TRPOLoss


@dataclass(frozen=True)
class Algorithm:
    """One trainable algorithm.

    Attributes:
        loss: the loss class, built as ``loss(actor, **{f: getattr(cfg, f) for f in fields})``.
        fields: the config fields passed to ``loss`` by keyword, each one a parameter of its constructor.
    """

    loss: type[PolicyGradientLoss]
    fields: tuple[str, ...]


ADVANTAGE_FIELDS = ("gamma", "estimator", "baseline", "gae_lambda", "value_lr", "value_epochs", "value_minibatch",
                    "standardize_advantages", "scale_cost_advantages", "surrogate_mean", "cost_units")
"""The fields every loss takes (:class:`~capo_rl.objectives.base.PolicyGradientLoss`'s options: discount,
estimator, critics, advantage scaling)."""
ALGORITHMS: Mapping[str, Algorithm] = {
    "capo": Algorithm(CAPOLoss, ("cost_limit", "delta", "schedule", "action_bound", "action_bound_z",
                                 "action_bound_rows", "metric", "damping", "step_length", "recovery",
                                 *ADVANTAGE_FIELDS)),
    "pg": Algorithm(PGLoss, ("lr", "max_grad_norm", *ADVANTAGE_FIELDS)),
    "trpo": Algorithm(TRPOLoss, ("delta", "damping", *ADVANTAGE_FIELDS)),
    "cpo": Algorithm(CPOLoss, ("cost_limit", "delta", "damping", *ADVANTAGE_FIELDS)),
    "ppo_lag": Algorithm(PPOLagLoss, ("cost_limit", "lr", "max_grad_norm", "lr_decay", *ADVANTAGE_FIELDS)),
}
"""algo name -> its loss class and config fields (the only table of algorithms)."""
check_listed("ALGOS", ALGOS, tuple(ALGORITHMS))  # the names, in the table's order, as the command line lists them
LOSS_FIELDS = tuple(dict.fromkeys(name for algorithm in ALGORITHMS.values() for name in algorithm.fields))
"""Every config field some loss uses; the other fields belong to the trainer (every algorithm uses them)."""


REPORTED_FOR_EVERY_ALGORITHM = ("cost_limit",)
"""Loss fields the trainer uses with every algorithm: each metric row's ``feasible`` compares the batch's
``J_C`` with ``cost_limit``, so an unconstrained learner (pg, trpo) is judged against the same limit."""


def unused_fields(algo: str) -> tuple[str, ...]:
    """The :data:`LOSS_FIELDS` that neither ``algo``'s loss nor the trainer uses (setting one is an error in the config)."""
    used = (*ALGORITHMS[algo].fields, *REPORTED_FOR_EVERY_ALGORITHM)
    return tuple(name for name in LOSS_FIELDS if name not in used)


def loss_options(algo: str, cfg: Any) -> dict[str, Any]:
    """The keyword arguments of ``algo``'s loss: exactly its :attr:`Algorithm.fields`, read from ``cfg``."""
    return {name: getattr(cfg, name) for name in ALGORITHMS[algo].fields}
