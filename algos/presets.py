"""The trainer's named starting points (``capo-rl train --preset NAME``), plain values in a light module.

:func:`capo_rl.algos.config.config_for` applies one over the :class:`~capo_rl.algos.config.TrainConfig`
defaults (then the per-algorithm overrides, then ``key=value``); this module imports nothing, so the
command line lists :data:`PRESET_NAMES` without importing torch.

Examples:
    >>> PRESET_NAMES
    ('paper', 'standard')
    >>> PRESETS["standard"]["steps_per_iteration"], PRESETS["standard"]["cost_measure"]
    (10000, 'episode')
    >>> PRESET_ALGO_FIELDS["standard"]["capo"]["schedule"], "cpo" in PRESET_ALGO_FIELDS["paper"]
    ('converged', False)
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

OMNISAFE_STEPS_PER_EPOCH = 20000
"""OmniSafe 0.5's on-policy ``steps_per_epoch`` (``omnisafe/configs/on-policy/CPO.yaml``)."""
PRESETS: Mapping[str, Mapping[str, Any]] = {
    # TrainConfig's defaults are the paper's (Sec. VI-B: five-layer ReLU MLP, I = 5 episodes, delta 0.05, the
    # whole discounted return as Psi, the discounted cost constrained)
    "paper": {},
    # continuous-control safe RL as OmniSafe 0.5 configures its on-policy algorithms (CPO.yaml, PPOLag.yaml):
    # 64x64 tanh MLPs, std 1 (log_std 0), GAE gamma 0.99 lambda 0.95, target KL 0.01 per action dimension, observation
    # normalization, standardized advantages averaged over steps, critics Adam 1e-3, 10 epochs of 128-step
    # minibatches, cost limit 25 on the undiscounted episode cost; the sampled action reaches the env as it is
    # (OmniSafe's and Safety-Gymnasium's way: MuJoCo clamps the control, Gymnasium's control cost charges the
    # sampled action, which drives the policy's std down; measured on HalfCheetah, 28 updates of 10000 steps:
    # clipped, std 0.75-0.94 and return -69; OmniSafe unclipped, std 0.36 and return 795); CAPO's eq. 20 in the Fisher metric (the
    # natural-gradient direction TRPO and CPO take; the Euclidean one learned far slower on HalfCheetah, see
    # docs/results/velocity.md); the policy mean's output layer random and 100x smaller (mean_init="small",
    # Andrychowicz et al. 2021; capo_rl.modules.policies.SMALL_HEAD_SCALE has the measurements), not the paper's
    # constant start (HalfCheetah learned slower) nor OmniSafe's full-size random one (Hopper stalled). Batches of
    # 10000 steps (OmniSafe's default is OMNISAFE_STEPS_PER_EPOCH; the side-by-side runs give both libraries 10000)
    "standard": {"steps_per_iteration": 10000, "iterations": 100, "hidden": (64, 64), "activation": "tanh",
                 "critic_hidden": (64, 64), "init_std": 1.0, "mean_init": "small", "estimator": "gae",
                 "gamma": 0.99, "gae_lambda": 0.95, "delta": 0.01, "delta_per_action_dim": True,
                 "normalize_observations": True, "clip_actions": False, "standardize_advantages": True,
                 "surrogate_mean": "step", "value_lr": 1e-3, "value_epochs": 10, "value_minibatch": 128,
                 "cost_measure": "episode", "cost_limit": 25.0, "metric": "fisher"},
}
"""Named starting points for :func:`config_for` (``capo-rl train --preset NAME``); ``key=value`` overrides win."""
PRESET_ALGO_FIELDS: Mapping[str, Mapping[str, Mapping[str, Any]]] = {
    # CPO's and CAPO's constraint in the standard preset (docs/results/velocity.md, "Holding the limit"): the cost
    # surrogate in episode-cost units, so that b^T D predicts the change of the constrained episode cost (its
    # per-step mean predicted ~1/1000 of it on 1000-step episodes and the constraint never bound); centred, unscaled
    # cost advantages (scaling would change those units); J_C corrected by the mean of the last five measured
    # prediction errors (Hopper's linear model under-predicted by +4 to +9 as its episodes grew longer); and a margin
    # of one standard error of the batch's mean episode cost (a step aimed at the limit itself lands above it half the
    # time). CAPO solves eq. 20 to tolerance: with the constraint binding at every update, the paper's ten fixed
    # interior-point steps barely leave the start at the boundary, and Hopper's return stayed at 68-124; and the KL
    # radius of feasible updates sized by how well the last one's predicted cost held (adaptive_delta: on Swimmer a
    # step predicted +8 to +12 added +90 to +123 to the episode cost; docs/results/velocity.md, "trust radius"); and a
    # recovery's violation scaled by the fraction of their predicted decrease the last five recoveries delivered
    # (recovery_window: 0.41x-0.84x on Walker2d, Hopper and Swimmer; docs/results/velocity.md, "Recovery steps")
    "standard": {
        "cpo": {"cost_units": "episode", "scale_cost_advantages": False, "cost_bias_window": 5, "cost_margin_se": 1.0,
                "adaptive_delta": True, "recovery_window": 5},
        "capo": {"cost_units": "episode", "scale_cost_advantages": False, "cost_bias_window": 5, "cost_margin_se": 1.0,
                 "adaptive_delta": True, "recovery_window": 5, "schedule": "converged"},
    },
    "paper": {},
}
"""Per-algorithm fields of a preset, applied over :data:`PRESETS` ``[preset]`` for that algorithm only."""
STANDARD_MAX_ENVS = 10
"""The most envs the standard preset steps side by side (:func:`side_by_side_envs`): its 10000-step batch holds ten
1000-step episodes, one per env. On HalfCheetah (CPO, 2026-12-25, ``python -m capo_rl.benchmarks.speed.rollout_speed``,
docs/results/speed.md) a batch of ten envs collected at 3.6x the rate of one, whose policy call (0.13 ms) is three
times the simulator's step; each env's episodes are the same in distribution as one env's in a row."""


def side_by_side_envs(steps: int, horizon: int, most: int = STANDARD_MAX_ENVS) -> int:
    """The largest ``n <= most`` that splits ``steps`` evenly into shares of at least one ``horizon``-step episode
    each (the trainer's rule, ``check_steps_per_iteration``); 1 where none does.

    >>> side_by_side_envs(10000, 1000), side_by_side_envs(2000, 1000), side_by_side_envs(3000, 1000)
    (10, 2, 3)
    >>> side_by_side_envs(500, 1000), side_by_side_envs(7001, 1000)
    (1, 1)
    """
    return max((n for n in range(1, most + 1) if steps % n == 0 and steps // n >= horizon), default=1)
PRESET_NAMES = tuple(PRESETS)
"""``capo-rl train --preset`` choices."""
