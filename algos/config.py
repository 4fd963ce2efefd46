"""The training configuration: one typed dataclass, per-algorithm overrides and ``key=value`` parsing.

A run is resolved in three layers, later ones winning: the :class:`TrainConfig` defaults (the
paper's settings where it states them), the small per-algorithm dicts in :data:`ALGO_OVERRIDES`,
and the user's ``key=value`` overrides (:func:`apply_overrides`). :func:`config_for` does all three.

Which fields each algorithm's loss uses is :data:`capo_rl.algos.registry.ALGORITHMS`; a field that the
chosen algorithm ignores must keep its default (:class:`TrainConfig` refuses it otherwise).

Examples:
    >>> from capo_rl.algos.config import config_for
    >>> cfg = config_for("capo", "capo_rl/PendulumCost-v0", ["hidden=32,32", "baseline=true", "max_episode_steps=50"])
    >>> cfg.hidden, cfg.baseline, cfg.max_episode_steps, cfg.trajectories_per_iteration
    ((32, 32), True, 50, 5)
    >>> config_for("pg", "Pendulum-v1", ["lr=oops"])
    Traceback (most recent call last):
    ...
    ValueError: bad value for lr: 'oops' is not a float
    >>> config_for("cpo", "Pendulum-v1", ["schedule=converged"])
    Traceback (most recent call last):
    ...
    ValueError: schedule='converged' is not used by algo 'cpo' (it uses: cost_limit, delta, damping, gamma, estimator, ...)
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Union

# the choices below each have one source: ALGOS the registry, SCHEDULES the solver, ESTIMATORS the losses, PRESETS
# a module of plain values (the command line lists their names without importing torch)
from capo_rl.algos.cost_bias import PREDICTING_ALGOS
from capo_rl.algos.presets import PRESET_ALGO_FIELDS, PRESET_NAMES, PRESETS, side_by_side_envs
from capo_rl.algos.registry import ALGORITHMS, ALGOS, unused_fields
from capo_rl.modules import ACTIVATIONS, MEAN_INITS
from capo_rl.objectives.action_bound import ActionQuantileBound
from capo_rl.objectives.base import (
    COST_UNITS,
    CRITIC_ESTIMATORS,
    ESTIMATORS,
    GAE_LAMBDA,
    SURROGATE_MEANS,
    VALUE_EPOCHS,
    VALUE_LR,
    VALUE_MINIBATCH,
)
from capo_rl.objectives.capo import METRICS, RECOVERY_RULES, STEP_LENGTHS
from capo_rl.objectives.ppo_lag import LR_DECAYS, MAX_GRAD_NORM, PPO_LR
from capo_rl.objectives.trust_region import DEFAULT_DAMPING
from capo_rl.optim import SCHEDULES

LOGGERS = ("csv", "wandb", "tensorboard")
"""Optional metric sinks; ``metrics.jsonl`` is always written."""
GENERIC_COST_LIMIT = 0.5
"""Default ``d`` on the discounted episode cost ``J_C``: a placeholder for generic envs, not a
paper value; set ``cost_limit=`` per environment (its scale depends on the env's cost)."""
COST_BIAS_STEPS = ("all", "feasible")
"""Which updates' prediction errors the bias correction (``cost_bias_window``) averages: ``all``, or only those whose
batch was within the constraint (``feasible``: a recovery's shortfall is then :mod:`capo_rl.algos.recovery_fraction`'s
to measure, and does not feed the correction that the next recovery is sized by)."""
COST_MEASURES = ("discounted", "episode")
"""What ``cost_limit`` bounds: ``discounted`` = ``J_C``, the mean discounted episode cost (the paper's eq. 18);
``episode`` = the mean *undiscounted* episode cost (Safety-Gymnasium's and OmniSafe's convention)."""
DEFAULT_RUNS_DIR = "runs"
"""Parent of the default run directory ``runs/<algo>_<env>_s<seed>``."""
CRITIC_ESTIMATOR_NAMES = tuple(CRITIC_ESTIMATORS)
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")
_NONE = ("none", "null")


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs; the resolved copy is saved as ``config.json``.

    A field that some algorithm's loss takes but ``algo``'s does not (``schedule`` for ``cpo``, ``lr`` for
    ``capo``; see :data:`capo_rl.algos.registry.ALGORITHMS`) must keep its default: a different value is a
    one-line ValueError naming the field, the algorithm and the fields it does use.

    Attributes:
        algo: one of :data:`ALGOS`.
        env: a Gymnasium id (``module:Env-v0`` ids too) or a TorchRL env factory ``module:function``.
        seed: seeds torch, numpy, Python's ``random`` and the env.
        iterations: ``N``, policy updates (one batch each).
        preset: the :data:`PRESETS` entry the config started from (``paper`` or ``standard``; recorded).
        trajectories_per_iteration: ``I``, full episodes per update (paper: 5), each from a reset.
        steps_per_iteration: when set, every update instead takes this many env steps, collected across
            episode boundaries (OmniSafe's ``steps_per_epoch``): episodes run on from batch to batch, and one
            the batch cuts is bootstrapped by the critics (a critic estimator is required).
        num_envs: environments stepped side by side; ``steps_per_iteration`` is split evenly among them. A
            Gymnasium id with ``vector_envs`` (the default): all in this process, one policy call per batch step
            (:class:`~capo_rl.algos.vector_collector.VectorCollector`); else torchrl's ``SerialEnv``, or
            ``ParallelEnv`` with ``parallel_envs``.
        parallel_envs: one process per environment (torchrl ``ParallelEnv``) instead of one process for all.
        vector_envs: fixed-size batches from a Gymnasium id are collected by
            :class:`~capo_rl.algos.vector_collector.VectorCollector` (about 8x torchrl's per-step collector on
            HalfCheetah, see docs/results/speed.md; a resumed run continues its envs' exact states); ``false``:
            torchrl's ``Collector`` over ``SerialEnv`` as before.
        normalize_observations: running mean / standard deviation normalization of the observation inside the
            policy and critics (:class:`capo_rl.modules.RunningNorm`, exact cumulative statistics, updated after
            each update from the batch's observations); saved with the policy in the checkpoint.
        clip_actions: actions reach the env clipped to its action space's bounds (the batch keeps the
            sampled action, whose log-probability the losses use).
        max_episode_steps: episode length ``T``; ``None`` = the env's registered time limit.
        cost_limit: ``d`` on ``J_C`` = the mean *discounted* episode cost (what the losses constrain);
            :data:`GENERIC_COST_LIMIT` by default; one number per entry of ``cost_keys``
            (``cost_limit=2,3`` on the command line).
        cost_measure: one of :data:`COST_MEASURES`: what ``cost_limit`` bounds, and what the losses get as ``J_C``.
        cost_keys: the per-step costs, one constraint each: ``info[key]`` of a Gymnasium env,
            ``("next", key)`` of a TorchRL env (default ``cost``, the Safety-Gymnasium key). With
            several, the metric rows get ``cost_mean/<key>`` and ``cost_discounted_mean/<key>``.
        report_cost_keys: per-step costs read like ``cost_keys`` and reported per episode (``cost_mean/<key>``,
            ``cost_sem/<key>``, ``cost_discounted_mean/<key>``) without being constrained: e.g. a navigation
            task's per-type costs beside CPO's one constraint on their sum (``cost_keys=cost
            report_cost_keys=cost_hazards,cost_vases``).
        cost_margin_se: the losses get ``J_C + cost_margin_se * SE`` as the batch's cost, ``SE`` the standard error of its
            mean over the batch's ended episodes: a one-sided upper confidence bound, so that the limit holds for the
            cost that a batch of a few episodes cannot pin down (``0``: the mean itself). The metric rows keep the plain
            mean (``cost_mean``) beside ``cost_sem``.
        cost_bias_window: CPO and CAPO get ``J_C`` plus the mean of their last ``cost_bias_window`` prediction errors
            (the measured cost of a batch minus the linearized cost the update before predicted for it), where that
            mean is positive (:mod:`capo_rl.algos.cost_bias`); ``0``: off.
        cost_bias_steps: one of :data:`COST_BIAS_STEPS`: which updates' errors that mean takes, per constraint.
        cost_pool_batches: CPO and CAPO get ``J_C`` (and the standard error ``cost_margin_se`` counts) over the ended
            episodes of the last ``cost_pool_batches`` batches (:mod:`capo_rl.algos.cost_pool`); the rows keep the
            batch's own beside it (``pooled_cost_mean``); ``1``: the batch alone.
        cost_signal_window: CPO and CAPO scale each constraint's cost gradient (the row they constrain the step
            with, and so its predicted change) by its split-half signal fraction pooled over their last
            ``cost_signal_window`` updates (:mod:`capo_rl.algos.cost_signal`): the linear model then predicts the
            change a step makes, not the change plus the estimate's noise; ``0``: off.
        adaptive_delta: CPO's and CAPO's updates on a feasible batch get ``delta`` scaled by how well the last such
            update's predicted cost change came true (:mod:`capo_rl.algos.trust_radius`: a sixteenth after a rise
            beyond two standard errors of what the loss expected that took a quarter of the step's room under the
            limit, back up by 4x after an update that did not);
            recovery updates keep the full ``delta``. CPO and CAPO only.
        recovery_window: on a batch above a limit, CPO and CAPO get the violation divided by the fraction of their
            predicted cost decrease that their last ``recovery_window`` recovery steps delivered (the weighted least-squares
            slope plus one standard error, in ``[1/4, 1]``; :mod:`capo_rl.algos.recovery_fraction`), so that a recovery
            aims to deliver its violation; ``0``: off. CPO and CAPO only.
        gamma: discount of returns and costs.
        delta: KL / imitation bound (CAPO, TRPO, CPO; paper: 0.05), on the mean KL of the whole action distribution.
        delta_per_action_dim: read ``delta`` per action dimension: the losses get ``delta * action_dim``. This is
            how OmniSafe's ``target_kl`` acts: its natural-gradient step measures the KL as the mean over states
            *and action dimensions* (``kl_divergence(Normal, Normal).mean()`` in ``NaturalPG._fvp``, OmniSafe 0.5.0),
            so ``target_kl=0.01`` on HalfCheetah (6 actions) allows a total KL of 0.06.
        schedule: CAPO's interior-point schedule, one of :data:`SCHEDULES` (:mod:`capo_rl.optim`).
        lr: learning rate (PG's constant step; PPO-Lag's optimizer).
        max_grad_norm: PG and PPO-Lag clip the actor's gradient to this norm before a step (``None``: no clipping;
            PPO-Lag's default is OmniSafe's 40).
        lr_decay: PPO-Lag's actor rate over the run, one of :data:`capo_rl.objectives.ppo_lag.LR_DECAYS`
            (``linear``: from ``lr`` to 0 over ``iterations`` updates, OmniSafe's ``linear_lr_decay``, PPO-Lag's default).
        action_bound: CAPO's smooth pathwise constraint ``mu(s) + z sigma(s) <= action_bound`` on the
            policy's action at the batch's highest-quantile observations (``None``: off; see
            :class:`capo_rl.objectives.action_bound.ActionQuantileBound`).
        action_bound_z: the ``z`` of that bound (standard deviations above the mean).
        action_bound_rows: how many of the batch's observations it bounds (one constraint row each).
        metric: CAPO's eq.-20 metric, one of :data:`METRICS` (``euclidean``: the paper's; ``fisher``: the
            natural-gradient direction, ``m + 1`` conjugate-gradient solves per update, or one exact solve for an
            MLP Gaussian on a small batch, :class:`capo_rl.objectives.gaussian_fisher.ExactGaussianFisher`).
        damping: the Fisher metric's ``F + damping I`` (TRPO, CPO, CAPO with ``metric="fisher"``); TRPO's 0.1 by
            default (:data:`capo_rl.objectives.trust_region.DEFAULT_DAMPING`). With conjugate gradient's 10 steps the
            truncation damps the Fisher's small eigenvalues too; an exact solve has only this. With
            ``delta_per_action_dim`` the losses get it times the action dimension, as ``delta``.
        step_length: CAPO's rate ``eta`` with ``metric="fisher"``, one of :data:`STEP_LENGTHS` (``damped``: the free
            step spends the KL bound in the damped model, TRPO's rule; ``undamped``: in the KL's own).
        recovery: CAPO's step where the batch violates a constraint and eq. 20's step leaves the KL bound, one of
            :data:`RECOVERY_RULES` (``kl_bound``: the constraints first, CPO's rule; ``scale``: the rule before 2026-12-24).
        hidden: hidden-layer widths of the policy mean (paper: a five-layer ReLU MLP = four hidden layers).
        activation: the policy's and critics' hidden nonlinearity, one of :data:`capo_rl.modules.ACTIVATIONS`.
        critic_hidden: hidden-layer widths of the reward and cost critics (critic estimators only).
        gae_lambda: GAE's / TD(lambda)'s lambda.
        value_lr, value_epochs, value_minibatch: the critics' Adam rate, epochs and minibatch size per update.
        standardize_advantages: per-batch standardized reward and cost advantages (OmniSafe's default).
        scale_cost_advantages: with ``standardize_advantages``, scale the cost advantages too (``False``: only
            centre them, as OmniSafe 0.5 does; PPO-Lag's default).
        surrogate_mean: one of :data:`capo_rl.objectives.base.SURROGATE_MEANS` (``step``: the mean over steps).
        cost_units: one of :data:`capo_rl.objectives.base.COST_UNITS`: what the cost surrogates' change (CPO's and
            CAPO's linearized constraint) measures; ``episode``: the mean undiscounted episode cost, ``cost_limit``'s
            units under ``cost_measure="episode"``.
        init_mean: initial policy mean (with ``mean_init="random"`` or ``"small"``: the output's offset).
        mean_init: the policy mean's output layer at the start, one of :data:`capo_rl.modules.MEAN_INITS`
            (``constant``: zero weights, one action everywhere, the paper's; ``random``: ``nn.Linear``'s
            default, OmniSafe's; ``small``: those weights / 100, the standard preset's).
        init_std: initial policy standard deviation.
        learn_std: train ``log sigma`` with the mean (``False``: the exploration noise stays ``init_std``).
        baseline: subtract the batch-mean return (off in the paper).
        estimator: one of :data:`ESTIMATORS` (paper: ``return``; ``gae``, ``td0`` and ``td_lambda`` get a
            reward critic and a cost critic, :class:`capo_rl.modules.ValueNetwork`, built by the trainer).
        out: run directory; ``None`` = ``runs/<algo>_<env>_s<seed>``.
        overwrite: allow writing into an existing non-empty run directory.
        loggers: metric sinks from :data:`LOGGERS` (``wandb`` runs offline unless ``WANDB_MODE`` is set).
        observation_key: the env's observation the policy reads; ``None``: the env's default
            (:func:`capo_rl.algos.env_factory.default_observation_key`: ``observation``, else the env's only image,
            e.g. the ultrasound envs' ``image``); ``config.json`` records the key the run used.
        env_kwargs: keyword arguments for the env factory (or ``gym.make``), given as JSON on the
            command line: ``env_kwargs='{"location": "lumbar_2"}'``.
        stat_keys: per-step entries of ``"next"`` (e.g. ``force_magnitude``) summarized in every metric
            row as ``<key>_mean``, ``<key>_max`` and ``<key>_sum`` over the batch's valid steps.
        batch_reward: ``module:callable`` whose call (no arguments) returns a function applied to every
            collected batch before the update, e.g. one that scores all of a batch's images in a
            single network pass (``capo_rl.envs.torchrl_env:BatchDetectorReward``).
        resume: continue an interrupted run in ``out`` from its last completed iteration (see
            ``capo_rl.algos.trainer``); a finished run is returned as it is.
    """

    algo: str
    env: str
    seed: int = 0
    preset: str = "paper"
    iterations: int = 100
    trajectories_per_iteration: int = 5
    steps_per_iteration: int | None = None
    num_envs: int = 1
    parallel_envs: bool = False
    vector_envs: bool = True
    normalize_observations: bool = False
    clip_actions: bool = True
    max_episode_steps: int | None = None
    cost_limit: float | tuple[float, ...] = GENERIC_COST_LIMIT
    cost_measure: str = "discounted"
    cost_keys: tuple[str, ...] = ("cost",)
    report_cost_keys: tuple[str, ...] = ()
    cost_margin_se: float = 0.0
    cost_bias_window: int = 0
    cost_bias_steps: str = "all"
    cost_pool_batches: int = 1
    cost_signal_window: int = 0
    adaptive_delta: bool = False
    recovery_window: int = 0
    gamma: float = 0.99
    delta: float = 0.05
    delta_per_action_dim: bool = False
    schedule: str = "paper"
    lr: float = 0.01
    max_grad_norm: float | None = None
    lr_decay: str = "constant"
    action_bound: float | None = None
    action_bound_z: float = 0.0
    action_bound_rows: int = 5
    metric: str = "euclidean"
    damping: float = DEFAULT_DAMPING
    step_length: str = "damped"
    recovery: str = "kl_bound"
    hidden: tuple[int, ...] = (64, 64, 64, 64)
    activation: str = "relu"
    critic_hidden: tuple[int, ...] = (64, 64)
    gae_lambda: float = GAE_LAMBDA
    value_lr: float = VALUE_LR
    value_epochs: int = VALUE_EPOCHS
    value_minibatch: int = VALUE_MINIBATCH
    standardize_advantages: bool = False
    scale_cost_advantages: bool = True
    surrogate_mean: str = "trajectory"
    cost_units: str = "surrogate"
    init_mean: float = 0.0
    mean_init: str = "constant"
    init_std: float = 1.0
    learn_std: bool = True
    baseline: bool = False
    estimator: str = "return"
    out: str | None = None
    overwrite: bool = False
    loggers: tuple[str, ...] = field(default=("csv",))
    observation_key: str | None = None
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    stat_keys: tuple[str, ...] = ()
    batch_reward: str | None = None
    resume: bool = False

    def __post_init__(self) -> None:
        _check_choice("algo", self.algo, ALGOS)
        _check_choice("schedule", self.schedule, SCHEDULES)
        _check_choice("estimator", self.estimator, ESTIMATORS)
        _check_choice("metric", self.metric, METRICS)
        _check_choice("recovery", self.recovery, RECOVERY_RULES)
        _check_choice("step_length", self.step_length, STEP_LENGTHS)
        if self.step_length != "damped" and self.metric != "fisher" and self.algo == "capo":
            raise ValueError(f"step_length={self.step_length!r} needs metric='fisher' (metric={self.metric!r} has no "
                             "damping to leave out)")
        _check_choice("lr_decay", self.lr_decay, LR_DECAYS)
        _check_choice("preset", self.preset, PRESET_NAMES)
        _check_choice("cost_measure", self.cost_measure, COST_MEASURES)
        _check_choice("activation", self.activation, ACTIVATIONS)
        _check_choice("mean_init", self.mean_init, MEAN_INITS)
        _check_choice("surrogate_mean", self.surrogate_mean, SURROGATE_MEANS)
        _check_choice("cost_units", self.cost_units, COST_UNITS)
        if self.action_bound is not None:  # the bound checks its own numbers, before any run directory exists
            ActionQuantileBound(self.action_bound, self.action_bound_z, self.action_bound_rows)
        for name in self.loggers:
            _check_choice("loggers", name, LOGGERS)
        if not (isinstance(self.cost_margin_se, (int, float)) and math.isfinite(self.cost_margin_se)
                and self.cost_margin_se >= 0):
            raise ValueError(f"cost_margin_se={self.cost_margin_se!r} must be a finite number >= 0 (standard errors)")
        if not (isinstance(self.cost_bias_window, int) and self.cost_bias_window >= 0):
            raise ValueError(f"cost_bias_window={self.cost_bias_window!r} must be an integer >= 0")
        _check_choice("cost_bias_steps", self.cost_bias_steps, COST_BIAS_STEPS)
        if self.cost_bias_steps != "all" and not self.cost_bias_window:
            raise ValueError(f"cost_bias_steps={self.cost_bias_steps!r} needs cost_bias_window >= 1 (the correction it "
                             "chooses the errors of), not 0")
        if not isinstance(self.adaptive_delta, bool):
            raise ValueError(f"adaptive_delta={self.adaptive_delta!r} must be true or false")
        if self.adaptive_delta and self.algo not in PREDICTING_ALGOS:
            raise ValueError(f"adaptive_delta=True needs a loss that predicts its cost {PREDICTING_ALGOS}, not algo "
                             f"{self.algo!r}")
        if not (isinstance(self.cost_pool_batches, int) and not isinstance(self.cost_pool_batches, bool)
                and self.cost_pool_batches >= 1):
            raise ValueError(f"cost_pool_batches={self.cost_pool_batches!r} must be an integer >= 1")
        if self.cost_pool_batches > 1 and self.algo not in PREDICTING_ALGOS:
            raise ValueError(f"cost_pool_batches={self.cost_pool_batches} needs a loss that constrains J_C "
                             f"{PREDICTING_ALGOS}, not algo {self.algo!r}")
        for name in ("recovery_window", "cost_signal_window", "cost_bias_window"):  # the losses' predictions, windowed
            window = getattr(self, name)
            if name != "cost_bias_window" and not (isinstance(window, int) and not isinstance(window, bool)
                                                   and window >= 0):
                raise ValueError(f"{name}={window!r} must be an integer >= 0")
            if window and self.algo not in PREDICTING_ALGOS:
                raise ValueError(f"{name}={window} needs a loss that predicts its cost {PREDICTING_ALGOS}, not algo "
                                 f"{self.algo!r}")
        for name in ("iterations", "trajectories_per_iteration", "num_envs", "value_epochs", "value_minibatch"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)!r} must be >= 1")
        self._check_batching()
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps={self.max_episode_steps!r} must be >= 1 or None")
        if not self.env:
            raise ValueError("env must be a Gymnasium id or a 'module:function' TorchRL env factory")
        if not isinstance(self.env_kwargs, Mapping):
            raise ValueError(f"env_kwargs={self.env_kwargs!r} must be a mapping of keyword arguments")
        if self.batch_reward is not None and ":" not in self.batch_reward:
            raise ValueError(f"batch_reward={self.batch_reward!r} must be 'module:callable'")
        self._check_costs()
        self._check_fields_used()
        if not (isinstance(self.damping, (int, float)) and math.isfinite(self.damping) and self.damping > 0):
            raise ValueError(f"damping={self.damping!r} must be a finite number > 0 (F + damping I)")
        if self.delta_per_action_dim and "delta" in unused_fields(self.algo):
            raise ValueError(f"delta_per_action_dim=True is not used by algo {self.algo!r}: it takes no delta")

    def _check_batching(self) -> None:
        """``steps_per_iteration`` (one line each): >= 1, split evenly over ``num_envs``, with a critic estimator."""
        steps = self.steps_per_iteration
        if steps is None:
            if self.num_envs != 1:
                raise ValueError(f"num_envs={self.num_envs} needs steps_per_iteration= (batches of whole episodes "
                                 "from a reset, trajectories_per_iteration, step one env)")
            return
        if steps < 1 or steps % self.num_envs:
            raise ValueError(f"steps_per_iteration={steps!r} must be a positive multiple of num_envs={self.num_envs}")
        if self.trajectories_per_iteration != TrainConfig.trajectories_per_iteration:
            raise ValueError(f"trajectories_per_iteration={self.trajectories_per_iteration} and steps_per_iteration="
                             f"{steps} both size the batch: set one")
        if self.estimator not in CRITIC_ESTIMATOR_NAMES:
            raise ValueError(f"steps_per_iteration={steps} cuts episodes at batch ends, which only critics can "
                             f"bootstrap: use estimator= one of {CRITIC_ESTIMATOR_NAMES}, not {self.estimator!r}")

    @property
    def cost_limits(self) -> tuple[float, ...]:
        """``cost_limit`` as one limit per entry of ``cost_keys``."""
        return tuple(self.cost_limit) if isinstance(self.cost_limit, tuple) else (self.cost_limit,)

    @property
    def read_cost_keys(self) -> tuple[str, ...]:
        """The per-step costs read from the env: ``cost_keys`` (constrained) then ``report_cost_keys`` (reported)."""
        return (*self.cost_keys, *self.report_cost_keys)

    def _check_costs(self) -> None:
        """One finite limit per cost key, distinct non-empty keys (one-line errors); a 1-tuple limit becomes a number."""
        if isinstance(self.cost_limit, list):
            object.__setattr__(self, "cost_limit", tuple(self.cost_limit))
        if isinstance(self.cost_limit, tuple) and len(self.cost_limit) == 1:
            object.__setattr__(self, "cost_limit", self.cost_limit[0])
        if not self.cost_keys or len(set(self.cost_keys)) != len(self.cost_keys) or not all(self.cost_keys):
            raise ValueError(f"cost_keys={self.cost_keys!r} must be one or more distinct, non-empty names")
        read = self.read_cost_keys
        if len(set(read)) != len(read) or not all(read):
            raise ValueError(f"report_cost_keys={self.report_cost_keys!r} must be distinct, non-empty names that are not "
                             f"also cost_keys {list(self.cost_keys)}")
        limits = self.cost_limits
        if len(limits) != len(self.cost_keys):
            raise ValueError(f"cost_limit={self.cost_limit!r} gives {len(limits)} limit(s) for "
                             f"{len(self.cost_keys)} cost key(s) {list(self.cost_keys)}: give one per key")
        if not all(isinstance(d, (int, float)) and not isinstance(d, bool) and math.isfinite(d) for d in limits):
            raise ValueError(f"cost_limit={self.cost_limit!r} must be finite number(s)")
        if min(limits) <= 0:  # costs are >= 0: J_C < d needs d > 0 (CAPO's barrier needs a strictly feasible point)
            raise ValueError(f"cost_limit={self.cost_limit!r} must be > 0: costs are non-negative, so a limit <= 0 "
                             "leaves no strictly feasible policy")

    def _check_fields_used(self) -> None:
        """Refuse (one line) a loss field that ``algo`` does not use but that differs from its default."""
        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        ignored = [f"{name}={getattr(self, name)!r}" for name in unused_fields(self.algo)
                   if getattr(self, name) != defaults[name]]
        if ignored:
            raise ValueError(f"{', '.join(ignored)} {'is' if len(ignored) == 1 else 'are'} not used by algo "
                             f"{self.algo!r} (it uses: {', '.join(ALGORITHMS[self.algo].fields)})")

    @property
    def run_dir(self) -> str:
        """``out``, or the default ``runs/<algo>_<env>_s<seed>`` (``/`` and ``:`` in the id become ``-``)."""
        if self.out is not None:
            return self.out
        env = self.env.replace("/", "-").replace(":", "-")
        return f"{DEFAULT_RUNS_DIR}/{self.algo}_{env}_s{self.seed}"

    def to_dict(self) -> dict[str, Any]:
        """The resolved config as JSON-ready values (``out`` filled in)."""
        d = dataclasses.asdict(self)
        d["out"] = self.run_dir
        d["env_kwargs"] = dict(self.env_kwargs)
        d["cost_limit_bounds"] = COST_LIMIT_MEANING[self.cost_measure]
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


COST_LIMIT_MEANING = {
    "discounted": "the mean discounted episode cost J_C (sum_t gamma^t c_t; the paper's eq. 18)",
    "episode": "the mean undiscounted episode cost (sum_t c_t over the episodes that ended in the batch; "
               "Safety-Gymnasium / OmniSafe)",
}
"""The words ``config.json`` carries (``cost_limit_bounds``) for each :data:`COST_MEASURES` entry."""

ALGO_OVERRIDES: Mapping[str, Mapping[str, Any]] = {
    # PPO-Lag as OmniSafe 0.5 runs it: Adam at 3e-4 (a smaller rate than PG's plain 0.01 gradient step), the
    # actor's gradient clipped to norm 40 (capo_rl.objectives.ppo_lag), and its cost advantages only centred
    # where advantages are standardized (OmniSafe's buffer). Scaled to unit variance instead, lambda reached 0.76
    # on Hopper velocity (300k steps) with the episode cost still above 100; OmniSafe's centred ones turned its
    # cost at lambda 0.34-0.40 (measured 2026-12-18); the actor's rate decays linearly to 0 (OmniSafe's PPOLag.yaml,
    # model_cfgs.linear_lr_decay: True)
    "ppo_lag": {"lr": PPO_LR, "max_grad_norm": MAX_GRAD_NORM, "scale_cost_advantages": False, "lr_decay": "linear"},
}
"""Per-algorithm deviations from the shared :class:`TrainConfig` defaults (user overrides win); an
algorithm not named here has none. Each names only fields its algorithm uses."""


def _check_choice(name: str, value: Any, allowed: Iterable[Any]) -> None:
    allowed = tuple(allowed)
    if value not in allowed:
        raise ValueError(f"{name}={value!r} is not one of {allowed}")


def _field_types() -> dict[str, Any]:
    return typing.get_type_hints(TrainConfig)


def _parse(name: str, text: str, tp: Any) -> Any:
    """``text`` as a value of the annotation ``tp`` (int, float, bool, str, ``X | None``, ``tuple[X, ...]``)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Mapping:
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = None
        if not isinstance(value, dict):
            raise ValueError(f"bad value for {name}: {text!r} is not a JSON object such as '{{\"location\": \"lumbar_2\"}}'")
        return value
    if origin in (Union, types.UnionType):
        if text.strip().lower() in _NONE and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) > 1:  # X | tuple[X, ...]: a comma makes it the tuple
            scalar = next(a for a in inner if typing.get_origin(a) is not tuple)
            several = next(a for a in inner if typing.get_origin(a) is tuple)
            return _parse(name, text, several if "," in text else scalar)
        return _parse(name, text, inner[0])
    if origin is tuple:
        items = [s.strip() for s in text.split(",") if s.strip()]
        return tuple(_parse(name, s, args[0]) for s in items)
    if tp is bool:
        low = text.strip().lower()
        if low in _TRUE or low in _FALSE:
            return low in _TRUE
        raise ValueError(f"bad value for {name}: {text!r} is not a bool (true/false)")
    if tp in (int, float):
        try:
            return tp(text)
        except ValueError:
            raise ValueError(f"bad value for {name}: {text!r} is not a{'n' if tp is int else ''} {tp.__name__}") from None
    return text


def apply_overrides(cfg: TrainConfig, overrides: Iterable[str]) -> TrainConfig:
    """A copy of ``cfg`` with ``key=value`` strings applied, each value parsed with its field's type.

    Raises:
        ValueError: (one line) for a malformed item, an unknown key (listing the allowed keys)
            or a value that does not parse or validate.
    """
    types_ = _field_types()
    changes: dict[str, Any] = {}
    for item in overrides:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep:
            raise ValueError(f"override {item!r} is not key=value; allowed keys: {', '.join(types_)}")
        if key not in types_:
            raise ValueError(f"unknown config key {key!r}; allowed keys: {', '.join(types_)}")
        changes[key] = _parse(key, value, types_[key])
    return dataclasses.replace(cfg, **changes)


def config_for(algo: str, env: str, overrides: Iterable[str] = (), preset: str = "paper", **fields: Any) -> TrainConfig:
    """Defaults, then :data:`PRESETS` ``[preset]`` and its :data:`~capo_rl.algos.presets.PRESET_ALGO_FIELDS` for
    ``algo``, then :data:`ALGO_OVERRIDES` for ``algo``, then ``fields``, then ``key=value`` overrides.

    >>> cfg = config_for("cpo", "capo_rl/SafetyHopperVelocity-v1", ["seed=1"], preset="standard")
    >>> cfg.steps_per_iteration, cfg.estimator, cfg.cost_measure, cfg.cost_limit, cfg.hidden, cfg.seed
    (10000, 'gae', 'episode', 25.0, (64, 64), 1)
    """
    _check_choice("algo", algo, ALGOS)
    _check_choice("preset", preset, PRESET_NAMES)
    unused = unused_fields(algo)  # a preset sets an algorithm only the fields it uses (pg takes no delta)
    if "delta" in unused:
        unused = (*unused, "delta_per_action_dim")
    preset_fields = {**PRESETS[preset], **PRESET_ALGO_FIELDS[preset].get(algo, {})}
    cfg = TrainConfig(algo=algo, env=env, preset=preset, **{k: v for k, v in preset_fields.items() if k not in unused})
    cfg = dataclasses.replace(cfg, **{**ALGO_OVERRIDES.get(algo, {}), **fields})
    overrides = list(overrides)
    cfg = apply_overrides(cfg, overrides)
    chosen = "num_envs" in fields or any(item.partition("=")[0].strip() == "num_envs" for item in overrides)
    if preset == "standard" and not chosen:
        cfg = dataclasses.replace(cfg, num_envs=standard_num_envs(cfg))
    return cfg


def standard_num_envs(cfg: TrainConfig) -> int:
    """The standard preset's ``num_envs`` where the user sets none: fixed-size batches from a Gymnasium id collected
    in this process (:class:`~capo_rl.algos.vector_collector.VectorCollector`) use
    :func:`~capo_rl.algos.presets.side_by_side_envs` envs (ten for 10000-step batches of 1000-step episodes); any
    other collection keeps ``cfg.num_envs``.

    >>> standard_num_envs(config_for("cpo", "capo_rl/SafetyHopperVelocity-v1", preset="standard"))
    10
    >>> standard_num_envs(config_for("cpo", "capo_rl/SafetyHopperVelocity-v1", ["steps_per_iteration=2000"],
    ...                              preset="standard"))
    2
    """
    if cfg.steps_per_iteration is None or not cfg.vector_envs or cfg.parallel_envs or ":" in cfg.env:
        return cfg.num_envs
    from capo_rl.algos.env_factory import registered_horizon

    horizon = cfg.max_episode_steps or registered_horizon(cfg.env)
    return cfg.num_envs if horizon is None else side_by_side_envs(cfg.steps_per_iteration, horizon)
