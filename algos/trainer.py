"""The on-policy trainer: ``train(cfg)`` collects a batch, calls ``loss.step`` and logs, ``N`` times.

Read :func:`train` top to bottom; everything it calls is defined above it, in the order it is used.

Batches come in two shapes:

* whole episodes (the paper's, ``trajectories_per_iteration = I``): a reset at each batch, the first
  ``I`` episodes of ``I * T`` frames, each iteration on its own env seed (:func:`iteration_seed`);
* fixed-size batches (``steps_per_iteration``, OmniSafe's ``steps_per_epoch``): ``num_envs`` envs run on
  across batches; the batch is split at episode ends, an episode it cuts is bootstrapped by the critics
  (a critic estimator is required), and the episode statistics are those of the episodes that ended in
  the batch, whole (:class:`~capo_rl.algos.episodes.EpisodeTracker`).

Run directory ``cfg.run_dir``:

* ``config.json``: the resolved :class:`~capo_rl.algos.config.TrainConfig` (``cost_limit_bounds`` says in
  words what ``cost_limit`` bounds);
* ``metrics.jsonl`` and ``metrics.csv`` (with the ``csv`` logger): one row per iteration. Row ``n``
  describes the batch collected by ``pi_n`` *before* update ``n``. ``return_mean`` / ``cost_mean``
  are *undiscounted* per-episode sums averaged over the batch's episodes (the numbers to compare
  across algorithms; ``null`` in a fixed-size batch that ended no episode); ``cost_discounted_mean`` is
  the discounted ``J_C``; ``feasible`` compares what ``cost_measure`` names with ``cost_limit`` (with
  several ``cost_keys``: per key, ``cost_mean/<key>`` and ``cost_discounted_mean/<key>``, each under
  its limit). The loss's diagnostics follow as ``algo/<name>``;
* ``summary.json``: final return and cost (the last batch), the best feasible return, total
  frames and wall time.

Resuming (``resume=true``): after every iteration the trainer writes ``checkpoint.pt`` (the loss
module's state, i.e. the actor, the critics and the observation normalizer, its optimizers' states and
the torch / numpy / Python RNG states), atomically, after that iteration's metric row. A run
interrupted at any point (Ctrl-C, a kill) and started again with the same config and ``resume=true``
drops any row newer than the checkpoint, restores the state and continues with the next iteration.
With whole-episode batches the resumed run's rows equal those of an uninterrupted run. With fixed-size
batches the envs restart from a reset on a fresh seed (a simulator's state is not saved), so the
episodes in progress at the interruption are lost and the rows after it differ. A finished run
(``summary.json`` covering all iterations) is returned as it is. ``iterations`` may be raised on
resume, to train a finished run further.

Time-limit truncation is not termination: every episode that ends (by either) counts as complete,
the mask covers exactly its steps, and ``terminated_frac`` reports how many really terminated; the
critic estimators bootstrap a truncated end from ``V`` of its next observation.
"""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import json
import math
import os
import random
import shutil
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.collectors.utils import split_trajectories
from torchrl.envs import Compose, EnvBase, StepCounter, TransformedEnv
from tqdm.auto import tqdm

from capo_rl.algos.config import TrainConfig
from capo_rl.algos.cost_bias import BIAS_COLUMN, CostBiasCorrection
from capo_rl.algos.cost_pool import POOLED_PREFIX, CostPool, with_pooled
from capo_rl.algos.cost_signal import FRACTION_COLUMN as SIGNAL_FRACTION_COLUMN
from capo_rl.algos.cost_signal import CostSignalFraction
from capo_rl.algos.env_factory import (
    COST_KEY,
    DEFAULT_OBSERVATION_KEY,
    ClipAction,
    default_observation_key,
    import_callable,
    make_training_env,
    make_vector_envs,
)
from capo_rl.algos.episodes import EndedEpisodes, EpisodeTracker, cost_column, cost_columns, standard_error
from capo_rl.algos.recovery_fraction import RecoveryFraction
from capo_rl.algos.registry import ALGORITHMS, loss_options
from capo_rl.algos.trust_radius import ConstraintTrustRadius
from capo_rl.algos.vector_collector import VectorCollector
from capo_rl.modules import GaussianPolicy, RunningNorm, ValueNetwork
from capo_rl.objectives.base import CRITIC_ESTIMATORS, PolicyGradientLoss

WANDB_PROJECT = "capo-rl"
"""wandb project name (runs are offline unless WANDB_MODE is set)."""
OPTIONAL_LOGGER_PACKAGES = {"wandb": "wandb", "tensorboard": "tensorboard"}
"""logger -> the package it needs (``csv`` needs none)."""
ALGO_PREFIX = "algo/"
"""Prefix of the loss diagnostics in the metric rows."""
CHECKPOINT = "checkpoint.pt"
"""The resumable state of a run, rewritten after every iteration."""
RESUMABLE_CHANGES = ("resume", "overwrite", "iterations")
"""Config fields a resumed run may change; any other difference refuses to resume."""


# ---------------------------------------------------------------------------- setup
MIN_FREE_BYTES = 64 * 2**20
"""Free disk space an output folder needs before any work: a standard-preset run writes ~1 MB of rows and
checkpoints (measured, HalfCheetah 300k steps: checkpoint.pt 0.2 MB, metrics 0.1 MB), a reproduce sweep ~50 MB
of scans; 64 MiB leaves room for both and catches a full disk before the first run, not at its first save."""


def check_writable(out: str | Path) -> None:
    """Refuse (one line, creating nothing) an output folder that cannot be written: under a file, on a read-only
    or unwritable folder, or on a disk with less than :data:`MIN_FREE_BYTES` free.

    >>> check_writable("/proc/capo_rl_run")  # doctest: +IGNORE_EXCEPTION_DETAIL
    Traceback (most recent call last):
    ValueError: out='/proc/capo_rl_run': cannot write into '/proc' (read-only or not permitted)
    """
    path = Path(out).absolute()
    existing = next(p for p in (path, *path.parents) if p.exists())
    if not existing.is_dir():
        raise ValueError(f"out={str(out)!r}: {str(existing)!r} is a file, not a folder")
    probe = existing / f".capo_rl_write_probe_{os.getpid()}"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError:
        raise ValueError(f"out={str(out)!r}: cannot write into {str(existing)!r} (read-only or not permitted)") from None
    free = shutil.disk_usage(existing).free
    if free < MIN_FREE_BYTES:
        raise ValueError(f"out={str(out)!r}: its disk has {free / 2**20:.1f} MiB free; at least "
                         f"{MIN_FREE_BYTES / 2**20:.0f} MiB are needed before any run starts")


def check_run_dir(cfg: TrainConfig) -> Path:
    """``cfg.run_dir``; refuse (one line) an existing non-empty one unless ``cfg.overwrite``. Creates nothing."""
    run_dir = Path(cfg.run_dir)
    if run_dir.exists() and any(run_dir.iterdir()) and not cfg.overwrite:
        raise FileExistsError(f"run directory {str(run_dir)!r} exists and is not empty (pass overwrite=true to reuse it)")
    return run_dir


def create_run_dir(run_dir: Path, cfg: TrainConfig) -> None:
    """Create ``run_dir`` with ``config.json``, clearing a reused one's metric files (no mixing of two runs' rows)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    for name in ("metrics.jsonl", "metrics.csv", "summary.json", CHECKPOINT):
        (run_dir / name).unlink(missing_ok=True)
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")


def check_loggers(cfg: TrainConfig) -> None:
    """Fail fast (one line) when an optional logger's package is not installed."""
    for name, package in OPTIONAL_LOGGER_PACKAGES.items():
        if name in cfg.loggers and importlib.util.find_spec(package) is None:
            raise ValueError(f"logger {name!r} needs the {package!r} package: pip install {package}")


def seed_everything(seed: int) -> None:
    """Seed Python's ``random``, numpy and torch (the env is seeded by :func:`make_env`)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def make_critics(cfg: TrainConfig, obs_shape: tuple[int, ...], normalizer: RunningNorm | None = None) -> dict[str, ValueNetwork]:
    """The reward and cost critics a critic estimator needs (``{}`` for the Monte-Carlo ones): ``critic_hidden``
    MLPs with ``activation`` on ``observation_key`` (after ``normalizer``, the actor's), the cost critic with one
    output per cost key. A config not yet resolved on an env (``observation_key=None``, see
    :func:`resolve_observation_key`) reads ``observation``, the policies' default key."""
    if cfg.estimator not in CRITIC_ESTIMATORS:
        return {}
    obs_key = DEFAULT_OBSERVATION_KEY if cfg.observation_key is None else cfg.observation_key
    options = {"hidden": cfg.critic_hidden, "activation": cfg.activation, "obs_key": obs_key, "normalizer": normalizer}
    return {"value_network": ValueNetwork(obs_shape, 1, out_key="state_value", **options),
            "cost_value_network": ValueNetwork(obs_shape, len(cfg.cost_keys), out_key="state_cost_value", **options)}


def make_loss(cfg: TrainConfig, actor: GaussianPolicy, obs_shape: tuple[int, ...],
              normalizer: RunningNorm | None = None, action_dim: int = 1) -> PolicyGradientLoss:
    """``cfg.algo``'s loss class (:data:`~capo_rl.algos.registry.ALGORITHMS`) on ``actor``, given exactly its fields
    (and the critics of :func:`make_critics`).

    ``cfg.delta_per_action_dim``: the trust region of a KL averaged over the ``action_dim`` dimensions too,
    ``1/2 x^T (F / d + damping I) x <= delta``, is ``1/2 x^T (F + d damping I) x <= d delta`` in the total KL's
    Fisher matrix ``F``: the loss gets ``delta * d`` and ``cfg.damping * d``.
    ``cfg.lr_decay="linear"``: the loss's rate decays over the run's ``cfg.iterations`` updates.
    """
    options = loss_options(cfg.algo, cfg)
    if cfg.delta_per_action_dim:
        options["delta"] = cfg.delta * action_dim
    if "lr_decay" in options:
        options["lr_decay_updates"] = cfg.iterations
    loss = ALGORITHMS[cfg.algo].loss(actor, **options, **make_critics(cfg, obs_shape, normalizer))
    if cfg.delta_per_action_dim:  # every loss with a delta has a Fisher damping (config refuses the flag otherwise)
        loss.damping *= action_dim
    return loss


def load_batch_reward(spec: str | None):
    """The batch transform named by ``cfg.batch_reward`` (``module:callable``, called with no arguments), or None."""
    if spec is None:
        return None
    factory = import_callable(spec)
    if factory is None:
        raise ValueError(f"batch_reward={spec!r} names no callable ('module:callable')")
    return factory()


def resolve_observation_key(cfg: TrainConfig, env: EnvBase) -> TrainConfig:
    """``cfg`` with the observation the policy reads: ``observation_key`` as given, which ``env`` must have (else a
    one-line ValueError listing its observations), or for ``None`` the env's default
    (:func:`~capo_rl.algos.env_factory.default_observation_key`: ``observation``, else its only image)."""
    if cfg.observation_key is None:
        key = default_observation_key(env.observation_spec, cfg.env, cfg.read_cost_keys)
        return dataclasses.replace(cfg, observation_key=key)
    if cfg.observation_key not in env.observation_spec.keys(True):
        raise ValueError(f"observation_key={cfg.observation_key!r} is not an observation of {cfg.env!r}; it has "
                         f"{sorted(str(k) for k in env.observation_spec.keys(True))}")
    return cfg


def check_stat_keys(cfg: TrainConfig, env) -> None:
    """Refuse (one line) a ``stat_keys`` entry the env does not write under ``"next"``."""
    known = set(env.observation_spec.keys(True)) | set(env.full_reward_spec.keys(True))
    missing = [k for k in cfg.stat_keys if k not in known]
    if missing:
        raise ValueError(f"stat_keys {missing} are not written by {cfg.env!r}; it has {sorted(str(k) for k in known)}")


# ---------------------------------------------------------------------------- checkpoints
def _resumable_config(cfg: TrainConfig) -> dict[str, Any]:
    d = cfg.to_dict()
    for name in (*RESUMABLE_CHANGES, "out"):
        d.pop(name, None)
    return d


def optimizers_of(loss: Any) -> dict[str, torch.optim.Optimizer]:
    """The optimizers a loss owns (PPO-Lag's actor Adam, the critics' Adam), by attribute name."""
    return {name: value for name, value in vars(loss).items() if isinstance(value, torch.optim.Optimizer)}


def save_checkpoint(run_dir: Path, cfg: TrainConfig, loss: Any, iteration: int,
                    collection: Mapping[str, Any] | None = None) -> None:
    """Write ``checkpoint.pt`` for a completed ``iteration`` (atomically: a kill never leaves half a file).

    The loss's state holds the actor, the critics and the observation normalizer's statistics (buffers of both).
    ``collection``: the envs' and the episode tracker's states of a vectorized run (:func:`collection_state`).
    """
    state = {"iteration": iteration, "config": _resumable_config(cfg), "loss": loss.state_dict(),
             "optimizers": {name: opt.state_dict() for name, opt in optimizers_of(loss).items()},
             "rng": rng_states(), "collection": collection}
    tmp = run_dir / (CHECKPOINT + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, run_dir / CHECKPOINT)


def collection_state(collector: Any, tracker: EpisodeTracker | None) -> dict[str, Any] | None:
    """What a resumed run needs to continue its episodes exactly: a :class:`VectorCollector`'s env snapshots and
    the tracker's running sums; ``None`` for torchrl's collector or an env whose state cannot be read."""
    if not isinstance(collector, VectorCollector) or tracker is None:
        return None
    envs = collector.state_dict()
    return None if envs is None else {"envs": envs, "tracker": tracker.state_dict()}


def load_checkpoint(run_dir: Path, cfg: TrainConfig) -> dict[str, Any] | None:
    """The checkpoint in ``run_dir``, or None; refuses (one line) one written by a different config."""
    path = run_dir / CHECKPOINT
    if not path.exists():
        if (run_dir / "summary.json").exists():
            raise ValueError(f"cannot resume {str(run_dir)!r}: it holds a finished run without {CHECKPOINT}; "
                             "pass overwrite=true (and resume=false) to train it again")
        return None
    # tensors, numbers and lists only (no code runs on load); LEGACY_NUMPY_GLOBALS admits the numpy RNG
    # arrays that checkpoints written before 2026-12-16 hold
    try:
        with torch.serialization.safe_globals(LEGACY_NUMPY_GLOBALS):
            state = torch.load(path, weights_only=True)
        saved = state["config"]
    except Exception as err:  # a truncated zip, a bad pickle stream, a foreign file: unreadable either way
        first_line = str(err).splitlines()[0] if str(err) else "unreadable"
        raise CorruptRunError(path, f"{type(err).__name__}: {first_line}") from None
    check_resumable(run_dir, saved, cfg)
    return state


def check_resumable(run_dir: Path, saved: Mapping[str, Any], cfg: TrainConfig) -> None:
    """Refuse (one line) to resume a run whose checkpoint's config ``saved`` differs from ``cfg`` in a field outside
    :data:`RESUMABLE_CHANGES`. ``observation_key=None`` (the env's default) matches any saved key: :func:`train`
    checks again once the env has resolved it (:func:`resolve_observation_key`)."""
    current = _resumable_config(cfg)
    # a field the saved config lacks (a run from before the field existed) holds its default
    defaults = _resumable_config(TrainConfig(algo=cfg.algo, env=cfg.env))
    unresolved = ("observation_key",) if cfg.observation_key is None else ()
    differ = sorted(k for k in set(saved) | set(current)
                    if k not in unresolved and saved.get(k, defaults.get(k)) != current.get(k))
    if differ:
        raise ValueError(f"cannot resume {str(run_dir)!r}: its config differs in {differ}; "
                         f"only {list(RESUMABLE_CHANGES)} may change on resume")


def restore_checkpoint(state: dict[str, Any], loss: Any) -> None:
    """Load the loss (actor, critics, normalizer), its optimizers and the RNG states saved by :func:`save_checkpoint`."""
    loss.load_state_dict(state["loss"])
    for name, opt in optimizers_of(loss).items():
        opt.load_state_dict(state["optimizers"][name])
    set_rng_states(state["rng"])


_NUMPY_CORE = getattr(np, "_core", None) or np.core  # numpy 2 renamed numpy.core (a deprecated alias now)
LEGACY_NUMPY_GLOBALS = [_NUMPY_CORE.multiarray._reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))]
"""What a checkpoint from before 2026-12-16 needs beyond tensors: numpy's array reconstruction (its RNG key)."""


def rng_states() -> dict[str, Any]:
    """torch's, numpy's and Python's RNG states as tensors, numbers and lists (loadable with ``weights_only=True``).

    >>> states = rng_states()
    >>> set_rng_states(states); a = (random.random(), float(np.random.rand()), float(torch.rand(())))
    >>> set_rng_states(states); a == (random.random(), float(np.random.rand()), float(torch.rand(())))
    True
    """
    name, key, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return {"torch": torch.get_rng_state(),
            "numpy": {"name": name, "key": torch.from_numpy(key.astype(np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
            "python": [version, list(internal), gauss_next]}


def set_rng_states(states: dict[str, Any]) -> None:
    """Restore what :func:`rng_states` saved (or an older checkpoint's numpy tuple and Python tuple)."""
    torch.set_rng_state(states["torch"])
    numpy_state = states["numpy"]
    if isinstance(numpy_state, dict):
        numpy_state = (numpy_state["name"], numpy_state["key"].numpy().astype(np.uint32), numpy_state["pos"],
                       numpy_state["has_gauss"], numpy_state["cached_gaussian"])
    np.random.set_state(numpy_state)
    version, internal, gauss_next = states["python"]
    random.setstate((version, tuple(internal), gauss_next))


class CorruptRunError(ValueError):
    """A run file that cannot be read back (a truncated or corrupted ``checkpoint.pt`` or ``metrics.jsonl``).

    One line naming the file; a sweep moves that run aside and trains it again (:func:`train_recovering`)."""

    def __init__(self, path: Path, reason: str):
        self.path = Path(path)
        super().__init__(f"{path}: the file is truncated or corrupt ({reason[:200]}); move it away or pass "
                         "overwrite=true to train that run again")


def read_rows(run_dir: str | Path) -> list[dict[str, Any]]:
    """A run directory's ``metrics.jsonl`` rows ([] when it has none yet).

    A last line without its newline is a write that a kill cut short: it is dropped (the checkpoint, saved
    after each row, never covers it). Any other line that is not a JSON object raises :class:`CorruptRunError`.
    """
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        return []
    text = path.read_text(errors="replace")
    lines = text.split("\n")
    if lines and lines[-1]:  # a torn last write
        lines = lines[:-1]
    rows = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as err:
            raise CorruptRunError(path, f"line {number} is not JSON: {err.msg}") from None
        if not isinstance(row, dict) or "iteration" not in row:
            raise CorruptRunError(path, f"line {number} is not a metrics row")
        rows.append(row)
    return rows


def completed_rows(run_dir: Path, done: int) -> list[dict[str, Any]]:
    """The metric rows of iterations ``0 .. done-1`` (a row newer than the checkpoint is dropped: it is redone)."""
    rows = [r for r in read_rows(run_dir) if r["iteration"] < done]
    if len(rows) != done:
        raise ValueError(f"cannot resume {str(run_dir)!r}: metrics.jsonl has {len(rows)} rows before iteration {done}")
    return rows


# ---------------------------------------------------------------------------- per iteration
def take_episodes(rollout: TensorDictBase, count: int) -> TensorDictBase:
    """The first ``count`` episodes of a rollout as a ``[count, T]`` batch with ``("collector", "mask")``.

    The rollout holds ``count * T`` frames from a fresh reset and every episode lasts at most ``T``
    steps, so its first ``count`` episodes are always complete; any further (early-terminated
    extras and a cut-off tail) are dropped.
    """
    batch = split_trajectories(rollout)
    if batch.shape[0] < count:
        raise RuntimeError(f"collected {batch.shape[0]} episodes, expected at least {count}")
    return batch[:count]


def stack_costs(batch: TensorDictBase, cost_keys: tuple[str, ...]) -> TensorDictBase:
    """Write ``("next", "cost")`` with one trailing column per cost key (what the losses read as ``m`` constraints).

    One key named ``cost`` leaves the batch as it is.
    """
    if tuple(cost_keys) == (COST_KEY,):
        return batch
    nxt = batch.get("next")
    columns = [nxt.get(key).reshape(*batch.batch_size, 1) for key in cost_keys]
    nxt.set(COST_KEY, torch.cat(columns, dim=-1))
    return batch


def tracked_costs(batch: TensorDictBase, cost_keys: tuple[str, ...], report_keys: tuple[str, ...]) -> TensorDictBase:
    """``batch`` (costs stacked by :func:`stack_costs`) as the episode statistics read it: with ``report_keys``, a
    shallow copy whose ``("next", "cost")`` has those keys' columns after the constraints' (the batch the losses
    get keeps only the constraints)."""
    if not report_keys:
        return batch
    view = batch.clone(recurse=False)
    nxt = view.get("next")
    shape = (*batch.batch_size, -1)
    nxt.set(COST_KEY, torch.cat([nxt.get(COST_KEY).reshape(shape), *(nxt.get(k).reshape(shape) for k in report_keys)], -1))
    return view


def episode_stats(batch: TensorDictBase, gamma: float, cost_keys: tuple[str, ...] = (COST_KEY,),
                  report_keys: tuple[str, ...] = ()) -> dict[str, float]:
    """Undiscounted per-episode return and cost sums (means over episodes), discounted cost, lengths.

    One cost key: ``cost_mean`` and ``cost_discounted_mean``; several: ``cost_mean/<key>`` and
    ``cost_discounted_mean/<key>`` for each (read from the stacked ``("next", "cost")``, see :func:`stack_costs`);
    then ``cost_mean/<key>`` and the rest for each of ``report_keys`` (its columns after those, see
    :func:`tracked_costs`).
    """
    mask = batch.get(("collector", "mask")).float()
    reward = batch.get(("next", "reward")).reshape(mask.shape) * mask
    columns = len(cost_keys) + len(report_keys)
    costs = batch.get(("next", COST_KEY)).reshape(*mask.shape, columns) * mask.unsqueeze(-1)
    discount = gamma ** torch.arange(mask.shape[1], dtype=torch.float32)
    length = mask.sum(1)
    last = (length.long() - 1).clamp_min(0).unsqueeze(1)
    terminated = batch.get(("next", "terminated")).reshape(mask.shape).gather(1, last)
    stats = {"episodes": int(mask.shape[0]), "return_mean": reward.sum(1).mean().item()}
    names = {name: cost_columns(name, cost_keys, report_keys)
             for name in ("cost_mean", "cost_discounted_mean", "cost_sem", "cost_discounted_sem")}
    for i in range(columns):
        episode_costs, discounted = costs[..., i].sum(1), (costs[..., i] * discount).sum(1)
        stats[names["cost_mean"][i]] = episode_costs.mean().item()
        stats[names["cost_discounted_mean"][i]] = discounted.mean().item()
        stats[names["cost_sem"][i]] = standard_error(episode_costs.tolist())
        stats[names["cost_discounted_sem"][i]] = standard_error(discounted.tolist())
    stats.update({"episode_length_mean": length.mean().item(), "terminated_frac": terminated.float().mean().item()})
    return stats


def measured_cost(stats: Mapping[str, Any], cfg: TrainConfig, upper: bool = False) -> list[float] | None:
    """What ``cfg.cost_limit`` bounds, per cost key, from a metric row's stats: the mean discounted episode cost
    (``cost_measure="discounted"``) or the mean undiscounted one (``"episode"``); ``None`` when the batch ended
    no episode. ``upper``: the losses' pessimistic estimate instead, the mean plus ``cfg.cost_margin_se`` standard
    errors of it (a batch with one episode has no standard error: its mean as it is)."""
    name = "cost_discounted_mean" if cfg.cost_measure == "discounted" else "cost_mean"
    values = [stats.get(cost_column(name, key, cfg.cost_keys)) for key in cfg.cost_keys]
    if any(v is None for v in values):
        return None
    values = [float(v) for v in values]
    if upper and cfg.cost_margin_se > 0:
        values = [v + cfg.cost_margin_se * e for v, e in zip(values, measured_sem(stats, cfg), strict=True)]
    return values


def _sem_values(stats: Mapping[str, Any], cfg: TrainConfig) -> list[Any]:
    """The row's standard error of each :func:`measured_cost` as written (``None`` under two ended episodes)."""
    name = "cost_discounted_sem" if cfg.cost_measure == "discounted" else "cost_sem"
    return [stats.get(cost_column(name, key, cfg.cost_keys)) for key in cfg.cost_keys]


def measured_sem(stats: Mapping[str, Any], cfg: TrainConfig) -> list[float]:
    """The standard error of each :func:`measured_cost` over the batch's ended episodes (0 where it has none)."""
    return [float(value or 0.0) for value in _sem_values(stats, cfg)]


def plain_sem(stats: Mapping[str, Any], cfg: TrainConfig) -> list[float] | None:
    """The standard error of each :func:`measured_cost` of a measured batch, ``NaN`` where it is unknown (one ended
    episode), ``None`` where the batch ended no episode (as :func:`measured_cost`)."""
    if measured_cost(stats, cfg) is None:
        return None
    return [math.nan if value is None else float(value) for value in _sem_values(stats, cfg)]


def pooled_columns(cfg: TrainConfig) -> list[tuple[str, str]]:
    """The rows' ``(mean, standard error)`` columns of :func:`measured_cost`, one pair per cost key."""
    mean, sem = ("cost_discounted_mean", "cost_discounted_sem") if cfg.cost_measure == "discounted" else (
        "cost_mean", "cost_sem")
    return [(cost_column(mean, key, cfg.cost_keys), cost_column(sem, key, cfg.cost_keys)) for key in cfg.cost_keys]


def given_cost(row: Mapping[str, Any], cfg: TrainConfig) -> list[float] | None:
    """The cost the losses were given for a metric row's batch: :func:`measured_cost` (``upper``, of the pooled
    batches where ``cost_pool_batches`` pooled them) plus the row's bias correction (``cost_bias_window``); ``None``
    where no episode was measured (the batch ended none, and no pool held one)."""
    upper = measured_cost(with_pooled(row), cfg, upper=True)
    if upper is None:
        return None
    shift = [row.get(cost_column(BIAS_COLUMN, key, cfg.cost_keys)) or 0.0 for key in cfg.cost_keys]
    return [u + float(b) for u, b in zip(upper, shift, strict=True)]


def room_under_limits(costs: Sequence[float] | None, cfg: TrainConfig) -> list[float] | None:
    """Each limit minus its cost (``None`` for an unmeasured batch)."""
    return None if costs is None else [d - c for c, d in zip(costs, cfg.cost_limits, strict=True)]


def counted_errors(given: Sequence[float] | None, cfg: TrainConfig) -> list[bool] | None:
    """Which constraints' prediction errors of an update given ``given`` the bias correction counts
    (``cost_bias_steps``): ``None`` (all) unless ``feasible``, then those at or under their limit."""
    if cfg.cost_bias_steps == "all" or given is None:
        return None
    return [c <= d for c, d in zip(given, cfg.cost_limits, strict=True)]


def within_limits(costs: Sequence[float] | None, cfg: TrainConfig) -> bool:
    """Every one of ``costs`` at or under its limit (``None``, an unmeasured batch: ``False``)."""
    return costs is not None and all(c <= d for c, d in zip(costs, cfg.cost_limits, strict=True))


def is_feasible(stats: dict[str, float], cfg: TrainConfig) -> bool | None:
    """Every measured episode cost of the batch (:func:`measured_cost`) at or under its limit (``None``: unmeasured)."""
    measured = measured_cost(stats, cfg)
    return None if measured is None else within_limits(measured, cfg)


def run_env_seed(seed: int, num_envs: int) -> int:
    """The seed of a run's first env, ``seed * num_envs``; env ``i`` gets ``seed * num_envs + i``. Runs of seeds
    ``s`` and ``s + 1`` then use disjoint env seeds (with ``seed + i``, seeds 0-3 of ten envs shared seven of their
    ten envs' streams); one env keeps the run's seed.

    >>> run_env_seed(3, 1), run_env_seed(1, 10), run_env_seed(2, 10)
    (3, 10, 20)
    """
    return seed * num_envs


def iteration_seed(seed: int, iteration: int, trajectories: int) -> int:
    """The env seed of iteration ``n``'s batch, ``seed + n * I``: an env that seeds its ``k``-th episode
    with ``seed + k`` (the ultrasound env does) sees each episode seed once, and a resumed run
    collects exactly the batches an uninterrupted one would."""
    return seed + iteration * trajectories


def step_stats(batch: TensorDictBase, keys: tuple[str, ...]) -> dict[str, float]:
    """Policy mean (``policy_loc_mean`` / ``_max``) and ``<key>_mean`` / ``_max`` / ``_sum`` of ``("next", key)``
    over the batch's valid steps."""
    mask = batch.get(("collector", "mask"))
    out: dict[str, float] = {}
    if "loc" in batch:
        loc = batch.get("loc")[mask].float()
        out.update(policy_loc_mean=loc.mean().item(), policy_loc_max=loc.max().item())
    for key in keys:
        value = batch.get(("next", key))[mask].float()
        out.update({f"{key}_mean": value.mean().item(), f"{key}_max": value.max().item(),
                    f"{key}_sum": value.sum().item()})
    return out


def flatten_diagnostics(diag: TensorDictBase, prefix: str = ALGO_PREFIX) -> dict[str, Any]:
    """``loss.step``'s TensorDict as flat JSON-ready values: scalars, ``name_i`` per vector entry, strings."""
    out: dict[str, Any] = {}
    for key, value in _leaves(diag.to_dict(), ""):
        name = prefix + key
        if isinstance(value, torch.Tensor):
            flat = value.detach().cpu().reshape(-1)
            if flat.numel() == 1:
                out[name] = flat.item()
            else:
                out.update({f"{name}_{i}": v for i, v in enumerate(flat.tolist())})
        else:
            out[name] = value if isinstance(value, (str, int, float, bool)) or value is None else str(value)
    return out


def _leaves(d: Mapping[str, Any], stem: str):
    for k, v in d.items():
        if isinstance(v, Mapping):
            yield from _leaves(v, f"{stem}{k}/")
        else:
            yield f"{stem}{k}", v


class MetricWriter:
    """``metrics.jsonl`` (always) plus the configured loggers: ``csv``, ``wandb`` (offline by default), ``tensorboard``."""

    def __init__(self, run_dir: Path, cfg: TrainConfig, rows: list[dict[str, Any]] | None = None):
        """``rows``: the rows of a resumed run, kept (``metrics.jsonl`` is rewritten with exactly them)."""
        self.run_dir = run_dir
        self.rows: list[dict[str, Any]] = list(rows or [])
        path = run_dir / "metrics.jsonl"
        tmp = path.with_name(path.name + ".tmp")  # the kept rows replace the file at once: a kill loses none
        tmp.write_text("".join(json.dumps(row) + "\n" for row in self.rows))
        os.replace(tmp, path)
        self._jsonl = path.open("a")
        self._csv = "csv" in cfg.loggers
        self._wandb = self._tb = None
        if "wandb" in cfg.loggers:
            os.environ.setdefault("WANDB_MODE", "offline")  # never upload unless the user asked for it
            import wandb

            self._wandb = wandb.init(project=WANDB_PROJECT, dir=str(run_dir), config=cfg.to_dict(),
                                     name=run_dir.name, reinit=True)
        if "tensorboard" in cfg.loggers:
            from torch.utils.tensorboard import SummaryWriter  # needs tensorboard: see check_loggers

            self._tb = SummaryWriter(log_dir=str(run_dir / "tensorboard"))

    def write(self, row: dict[str, Any]) -> None:
        """Append one row everywhere (the CSV is rewritten, so its header is the union of the rows' keys)."""
        self.rows.append(row)
        self._jsonl.write(json.dumps(row) + "\n")
        self._jsonl.flush()
        if self._csv:
            fields = list(dict.fromkeys(k for r in self.rows for k in r))
            with (self.run_dir / "metrics.csv").open("w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=fields)
                writer.writeheader()
                writer.writerows(self.rows)
        numeric = {k: float(v) for k, v in row.items() if isinstance(v, (int, float))}
        if self._wandb is not None:
            self._wandb.log(numeric, step=row["iteration"])
        if self._tb is not None:
            for k, v in numeric.items():
                self._tb.add_scalar(k, v, global_step=row["iteration"])

    def close(self) -> None:
        self._jsonl.close()
        if self._wandb is not None:
            self._wandb.finish()
        if self._tb is not None:
            self._tb.close()


def _per_key(row: dict[str, Any], prefix: str) -> dict[str, float] | None:
    """``{key: value}`` of a row's ``<prefix><key>`` columns (several cost keys), or None."""
    values = {k[len(prefix):]: v for k, v in row.items() if k.startswith(prefix)}
    return values or None


def summarize(rows: list[dict[str, Any]], wall_time_s: float) -> dict[str, Any]:
    """Final return and cost (last batch), best feasible return (``None`` if never feasible), frames, time."""
    feasible = [r["return_mean"] for r in rows if r["feasible"]]
    last = rows[-1] if rows else {}
    return {"iterations": len(rows),
            "final_return": last.get("return_mean"),
            "final_cost": last.get("cost_mean", _per_key(last, "cost_mean/")),
            "final_cost_discounted": last.get("cost_discounted_mean", _per_key(last, "cost_discounted_mean/")),
            "best_feasible_return": max(feasible) if feasible else None,
            "total_frames": last.get("frames", 0),
            "wall_time_s": wall_time_s}


# ---------------------------------------------------------------------------- the loop
def check_steps_per_iteration(cfg: TrainConfig, horizon: int) -> None:
    """Each env's share of a fixed-size batch must hold a whole episode (>= ``T`` steps), so that every batch
    measures the episode cost it constrains on episodes that ended in it (one-line error otherwise)."""
    steps = cfg.steps_per_iteration
    if steps is not None and steps // cfg.num_envs < horizon:
        raise ValueError(f"steps_per_iteration={steps} gives each of num_envs={cfg.num_envs} env(s) "
                         f"{steps // cfg.num_envs} steps, fewer than one episode (T={horizon}): a batch "
                         "must end an episode in every env to measure the episode cost")


def collect(cfg: TrainConfig, env, batches, iteration: int, tracker: EpisodeTracker | None):
    """The next batch as ``[I, T]`` trajectories with ``("collector", "mask")``, and its episode stats.

    Whole episodes (``trajectories_per_iteration``): a reset with :func:`iteration_seed`, the first ``I``
    episodes. Fixed-size batches (``steps_per_iteration``): the collector's batch split at episode ends; the
    stats are those of the episodes that ended in it, whole (:class:`~capo_rl.algos.episodes.EpisodeTracker`).
    """
    if tracker is None:
        env.set_seed(iteration_seed(cfg.seed, iteration, cfg.trajectories_per_iteration))
        batch = stack_costs(take_episodes(next(batches), cfg.trajectories_per_iteration), cfg.cost_keys)
        return batch, episode_stats(tracked_costs(batch, cfg.cost_keys, cfg.report_cost_keys), cfg.gamma, cfg.cost_keys,
                                    cfg.report_cost_keys)
    raw = stack_costs(next(batches), cfg.cost_keys)
    ended: EndedEpisodes = tracker.update(tracked_costs(raw, cfg.cost_keys, cfg.report_cost_keys))
    return split_trajectories(raw), ended.stats(cfg.cost_keys, cfg.report_cost_keys)


def episode_collector(env: EnvBase, actor: Any, frames_per_batch: int, postproc: Any = None) -> Any | None:
    """The env's own collector of whole-episode batches (its ``episode_collector`` method, e.g.
    :class:`~capo_rl.envs.torchrl_env.EpisodeCollector`): the batches torchrl's ``Collector`` with
    ``reset_at_each_iter`` gives, in a plain loop. Only for one env wrapped as :func:`make_env` wraps a factory
    env: a ``StepCounter``, then optionally a :class:`~capo_rl.algos.env_factory.ClipAction`; ``None`` otherwise
    (the caller then builds torchrl's)."""
    if not isinstance(env, TransformedEnv) or env.batch_size:
        return None
    make = getattr(env.base_env, "episode_collector", None)
    transforms = list(env.transform) if isinstance(env.transform, Compose) else [env.transform]
    if make is None or not transforms or type(transforms[0]) is not StepCounter:
        return None
    counter, rest, bounds = transforms[0], transforms[1:], None
    if (counter.step_count_key, counter.truncated_key, counter.update_done) != ("step_count", "truncated", True):
        return None
    if rest and type(rest[0]) is ClipAction and list(rest[0].in_keys_inv) == [env.action_key] == ["action"]:
        bounds, rest = (rest[0].low, rest[0].high), rest[1:]
    if rest:
        return None
    return make(actor, frames_per_batch, max_steps=counter.max_steps, action_bounds=bounds, postproc=postproc)


def train_recovering(cfg: TrainConfig) -> dict[str, Any]:
    """:func:`train` for a sweep: a run whose files cannot be read back (:class:`CorruptRunError`) is moved aside to
    ``<run_dir>.corrupt-<k>`` (nothing is deleted), a one-line warning names the file, and the run trains again
    from its start, so the rest of the sweep goes on."""
    try:
        return train(cfg)
    except CorruptRunError as err:
        run_dir = Path(cfg.run_dir)
        aside = next(p for k in range(1, 10_000) if not (p := run_dir.with_name(f"{run_dir.name}.corrupt-{k}")).exists())
        run_dir.rename(aside)
        print(f"capo-rl: warning: {err}; moved the run to {aside} and training it again from the start", file=sys.stderr)
        return train(cfg)


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Train ``cfg.algo`` on ``cfg.env`` for ``cfg.iterations`` updates; returns ``summary.json``'s content."""
    run_dir = Path(cfg.run_dir)
    check_writable(run_dir)
    state = load_checkpoint(run_dir, cfg) if cfg.resume else None  # fail fast, before any work
    done = 0 if state is None else state["iteration"] + 1
    kept_rows = [] if state is None else completed_rows(run_dir, done)  # a corrupt metrics.jsonl fails here too
    if state is None and not cfg.resume:
        check_run_dir(cfg)
    if done >= cfg.iterations and (run_dir / "summary.json").exists():
        return json.loads((run_dir / "summary.json").read_text())  # a finished run: nothing to redo
    check_loggers(cfg)
    seed_everything(cfg.seed)

    steps_mode = cfg.steps_per_iteration is not None
    # a resumed fixed-size-batch run whose env states were not saved (torchrl collector, an env VectorCollector cannot
    # snapshot) restarts its envs on a fresh seed; env i of N starts from first_env_seed + i, so that runs of
    # different seeds never share an env's seed
    first_env_seed = run_env_seed(cfg.seed, cfg.num_envs)
    env_seed = first_env_seed if done == 0 or not steps_mode else iteration_seed(first_env_seed, done, cfg.num_envs)
    # fixed-size batches from a Gymnasium id: the envs stepped together in this process; else torchrl's collector
    vectorized = steps_mode and cfg.vector_envs and not cfg.parallel_envs and import_callable(cfg.env) is None
    if vectorized:
        vector_envs, env, horizon = make_vector_envs(cfg.env, cfg.num_envs, cfg.max_episode_steps, env_kwargs=cfg.env_kwargs,
                                                     cost_keys=cfg.read_cost_keys, clip_actions=cfg.clip_actions)
    else:
        env, horizon = make_training_env(cfg.env, cfg.num_envs, cfg.parallel_envs, cfg.max_episode_steps, seed=env_seed,
                                         env_kwargs=cfg.env_kwargs, cost_keys=cfg.read_cost_keys,
                                         clip_actions=cfg.clip_actions)
    cfg = resolve_observation_key(cfg, env)  # config.json and the checkpoint record the key the policy reads
    if state is not None:
        check_resumable(run_dir, state["config"], cfg)
    check_stat_keys(cfg, env)
    check_steps_per_iteration(cfg, horizon)
    batch_reward = load_batch_reward(cfg.batch_reward)
    # a vector or an image: the policy flattens; a batched env's leading dimension is not the observation's
    obs_dim = tuple(env.observation_spec[cfg.observation_key].shape)[len(env.batch_size):]
    action_dim = env.action_spec.shape[-1]
    normalizer = RunningNorm(obs_dim) if cfg.normalize_observations else None  # shared by the actor and critics
    actor = GaussianPolicy(obs_dim, action_dim, hidden=cfg.hidden, init_mean=cfg.init_mean, mean_init=cfg.mean_init,
                           init_std=cfg.init_std, learn_std=cfg.learn_std, obs_key=cfg.observation_key, activation=cfg.activation,
                           normalizer=normalizer)
    loss = make_loss(cfg, actor, obs_dim, normalizer, action_dim)
    if state is None:
        create_run_dir(run_dir, cfg)  # only once the env and the loss exist: a bad config leaves no directory
        rows: list[dict[str, Any]] = []
    else:
        (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
        rows = kept_rows

    # whole episodes: a reset at each batch, I*T frames, episodes capped at T steps; fixed-size batches run on
    frames_per_batch = cfg.steps_per_iteration if steps_mode else cfg.trajectories_per_iteration * horizon
    # T is enforced by the env itself: a Gymnasium env's TimeLimit, a factory env's StepCounter (make_env); a second
    # limit in the collector would only add a per-step transform
    remaining = max(cfg.iterations - done, 0)
    if vectorized:
        collector = VectorCollector(vector_envs, actor, frames_per_batch, cfg.read_cost_keys, seed=env_seed,
                                    postproc=batch_reward)
    else:  # whole episodes from an env that collects its own (the ultrasound env): the same batches, faster
        collector = None if steps_mode else episode_collector(env, actor, frames_per_batch, batch_reward)
    if collector is None:
        collector = Collector(env, actor, frames_per_batch=frames_per_batch,
                              total_frames=max(remaining, 1) * frames_per_batch, reset_at_each_iter=not steps_mode,
                              max_frames_per_traj=0, postproc=batch_reward,
                              auto_register_policy_transforms=False)  # the actor needs no env transforms
    tracker = EpisodeTracker(cfg.num_envs, len(cfg.read_cost_keys), cfg.gamma) if steps_mode else None
    if state is not None:
        restore_checkpoint(state, loss)  # after building the collector, which draws random numbers
        saved = state.get("collection")
        if saved is not None and isinstance(collector, VectorCollector):  # the envs' exact states: the run goes on
            collector.load_state_dict(saved["envs"])
            tracker.load_state_dict(saved["tracker"])
    # the prediction errors: for the bias correction (cost_bias_window) and for the trust radius (adaptive_delta)
    tracked = cfg.cost_bias_window or int(cfg.adaptive_delta or cfg.recovery_window > 0)
    bias = CostBiasCorrection(tracked, cfg.cost_keys) if tracked else None
    givens = [given_cost(r, cfg) for r in rows]  # what each resumed row's update was given (bias and recovery read it)
    if bias is not None and rows:
        bias.load_rows(rows, measured_cost(rows[-1], cfg), [counted_errors(g, cfg) for g in givens])
    pool = CostPool(cfg.cost_pool_batches, pooled_columns(cfg)) if cfg.cost_pool_batches > 1 else None
    if pool is not None and rows:
        pool.load_rows(rows)
    recovery = RecoveryFraction(cfg.recovery_window, cfg.cost_keys) if cfg.recovery_window else None
    if recovery is not None and rows:
        recovery.load_rows(rows, givens, [measured_cost(r, cfg) for r in rows],
                           [plain_sem(r, cfg) for r in rows], cfg.cost_limits)
    signal = CostSignalFraction(cfg.cost_signal_window, cfg.cost_keys) if cfg.cost_signal_window else None
    if signal is not None:
        signal.load_rows(rows)
        loss.measure_cost_signal = True
    radius = ConstraintTrustRadius(cfg.cost_keys) if cfg.adaptive_delta else None
    full_delta = getattr(loss, "delta", None)
    if radius is not None and rows:
        radius.load_rows(rows, measured_cost(rows[-1], cfg), measured_sem(rows[-1], cfg),
                         room_under_limits(given_cost(rows[-1], cfg), cfg))
    writer = MetricWriter(run_dir, cfg, rows)
    stopped: str | None = None  # why training ended early, if it did
    elapsed = rows[-1]["wall_time_s"] if rows else 0.0  # a resumed run's clock continues
    start = time.perf_counter() - elapsed
    progress = tqdm(total=cfg.iterations, initial=done, desc=f"{cfg.algo} {cfg.env}", unit="it")
    batches = iter(collector)
    try:
        for iteration in range(done, cfg.iterations):
            collect_start = time.perf_counter()
            batch, stats = collect(cfg, env, batches, iteration, tracker)
            collect_time = time.perf_counter() - collect_start
            returns_ok = stats["return_mean"] is None or math.isfinite(stats["return_mean"])
            if not returns_ok or not bool(torch.isfinite(batch["action"]).all()):
                # a diverged policy (e.g. vanilla PG at too large a rate): stop and say so, never log NaN on
                stopped = (f"stopped at iteration {iteration}: the policy produced non-finite actions or returns "
                           "(diverged parameters); see the last rows of metrics.jsonl")
                print(f"capo-rl: {stopped}", file=sys.stderr)
                break
            stats.update(step_stats(batch, cfg.stat_keys))
            # steps mode: J_C always from whole episodes (the batch's pieces of episodes would each restart the
            # discount); whole-episode batches: the losses' own discounted estimate equals it (plus a margin or bias)
            given = (cfg.cost_measure == "episode" or steps_mode or cfg.cost_margin_se > 0 or bias is not None
                     or pool is not None)
            pool_stats = {} if pool is None else pool.observe(stats)  # the pooled cost columns, for the losses
            pooled = {POOLED_PREFIX + k: v for k, v in pool_stats.items()}  # ... and under their row names
            measured = measured_cost({**stats, **pool_stats}, cfg, upper=True) if given else None
            plain, plain_se = measured_cost(stats, cfg), plain_sem(stats, cfg)  # what the prediction errors compare
            corrected: dict[str, float] = {}  # the linearization's bias, measured between updates (cost_bias_window)
            shift = [0.0] * len(cfg.cost_keys)
            if bias is not None:
                corrected.update(bias.observe(plain))
                if measured is not None:
                    shift = bias.correction() if cfg.cost_bias_window else shift
                    measured = [m + b for m, b in zip(measured, shift, strict=True)]
                    corrected.update(zip(bias.columns(BIAS_COLUMN), shift, strict=True))
            if radius is not None:  # the KL radius of feasible updates, from how the last one's prediction held
                sem = measured_sem(stats, cfg) if measured is not None else None
                corrected.update(radius.observe(bias.last_error, sem))
                loss.delta = full_delta * radius.scale_for(within_limits(measured, cfg))
                corrected["trust_delta"] = loss.delta
            unscaled = measured  # the given cost before a recovery's violation is scaled (recovery_window)
            if recovery is not None:
                corrected.update(recovery.observe(plain, plain_se))
                if measured is not None:
                    measured = recovery.given(measured, cfg.cost_limits)

            if signal is not None:  # pooled over the updates before this one (capo_rl.algos.cost_signal)
                factors = signal.fractions()
                loss.cost_gradient_scale = torch.tensor(factors)
                corrected.update(zip(signal.columns(SIGNAL_FRACTION_COLUMN), factors, strict=True))

            update_start = time.perf_counter()
            diagnostics = loss.step(batch, cost_value=measured)
            if normalizer is not None:  # after the update, which scored the batch under the statistics it was sampled with
                normalizer.update(batch.get(cfg.observation_key)[batch.get(("collector", "mask"))])
            update_time = time.perf_counter() - update_start
            if bias is not None:
                corrected.update(bias.record_step(diagnostics, counted_errors(unscaled, cfg)))
            if signal is not None:
                corrected.update(signal.record(diagnostics))
            if radius is not None:
                radius.record(plain, bias.last_change, shift, sem, room_under_limits(unscaled, cfg))
            if recovery is not None:
                recovery.record(unscaled, cfg.cost_limits, bias.last_change, shift, plain, plain_se)

            row = {"iteration": iteration, "frames": (iteration + 1) * frames_per_batch, **stats,
                   **corrected, **pooled, "cost_limit": cfg.cost_limit, "feasible": is_feasible(stats, cfg),
                   "wall_time_s": time.perf_counter() - start, "collect_time_s": collect_time,
                   "update_time_s": update_time, **flatten_diagnostics(diagnostics)}
            writer.write(row)
            # after the row: a kill in between redoes the iteration
            save_checkpoint(run_dir, cfg, loss, iteration, collection_state(collector, tracker))
            progress.update(1)
            progress.set_postfix(ret=_short(stats["return_mean"]),
                                 cost=",".join(_short(v) for k, v in stats.items() if k.startswith("cost_mean")))
    finally:
        progress.close()
        collector.shutdown()
        writer.close()

    summary = summarize(writer.rows, time.perf_counter() - start)
    summary["stopped"] = stopped
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _short(value: float | None) -> str:
    return "-" if value is None else f"{value:.3g}"
