"""The benchmark's runs: one trainer config per (seed, algorithm, task), OmniSafe's beside them, run resumably.

Every run trains with the trainer's ``standard`` preset for ``ceil(steps / steps_per_iteration)``
iterations (``steps_per_iteration`` read from the resolved config, overrides included) against the
suite's cost limit, in ``DIR/<algo>/<task>/s<seed>`` (:mod:`~capo_rl.benchmarks.suite.layout`).

**Resuming.** A run whose ``summary.json`` covers its iterations (or says it stopped) is skipped
without starting the trainer; any other continues from its checkpoint (``resume=true``, see
``capo_rl.algos.trainer``), so rerunning the same command finishes an interrupted benchmark, and a
larger ``--steps`` trains finished runs further.

**Peers.** ``peer="omnisafe"`` adds OmniSafe's runs of :data:`PEER_CANDIDATES` (those it has) on the
same tasks and seeds, one epoch per our iteration (``steps_per_epoch = steps_per_iteration``) and as
many epochs as we train iterations, in ``DIR/omnisafe_<algo>/<task>/s<seed>``
(``capo_rl.benchmarks.peer.omnisafe``, imported only then). A finished peer run is skipped; an
unfinished folder is left alone and reported (OmniSafe cannot resume, and the run may be going on in
the background): delete it to run it again.

Examples:
    >>> from capo_rl.benchmarks.suite.suites import SUITES, resolve_tasks
    >>> iterations_for(25_000, 10_000)
    3
    >>> suite = SUITES["pendulum"]
    >>> jobs = plan(suite, ["capo", "pg"], resolve_tasks(suite, None), 2500, 1, "out", ["steps_per_iteration=1000"])
    >>> [(job.run_dir.as_posix(), job.cfg.iterations, job.cfg.cost_limit) for job in jobs]
    [('out/capo/PendulumCost/s0', 3, 20.0), ('out/pg/PendulumCost/s0', 3, 20.0)]
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from capo_rl.algos.config import TrainConfig, config_for
from capo_rl.algos.trainer import train_recovering
from capo_rl.benchmarks.suite.layout import BENCHMARK_FILE, SUMMARY, peer_key, run_dir
from capo_rl.benchmarks.suite.suites import Suite, Task
from capo_rl.benchmarks.workers import map_jobs

PRESET = "standard"
"""The trainer preset every benchmark run uses (the standard safe-RL settings, not the paper's)."""
PEER_CANDIDATES = ("cpo", "ppo_lag")
"""Our algorithms with an OmniSafe counterpart to compare (``PEER_ALGOS`` of the peer module decides which run)."""


def iterations_for(steps: int, steps_per_iteration: int) -> int:
    """Iterations that collect at least ``steps`` env steps: ``ceil(steps / steps_per_iteration)``."""
    return math.ceil(steps / steps_per_iteration)


def finished(folder: Path, iterations: int) -> bool:
    """A run in ``folder`` needs no more training: its ``summary.json`` covers ``iterations`` or says it stopped."""
    path = folder / SUMMARY
    if not path.exists():
        return False
    summary = json.loads(path.read_text())
    return bool(summary.get("stopped")) or summary.get("iterations", iterations) >= iterations


@dataclass(frozen=True)
class TrainJob:
    """One of our runs: its config (``cfg.run_dir`` is where it lives)."""

    cfg: TrainConfig

    @property
    def run_dir(self) -> Path:
        return Path(self.cfg.run_dir)

    def run(self) -> str | None:
        """Train (or resume) unless finished; returns why it stopped early, if it did."""
        if finished(self.run_dir, self.cfg.iterations):
            return None
        return train_recovering(self.cfg).get("stopped")


@dataclass(frozen=True)
class PeerJob:
    """One OmniSafe run (``run_omnisafe``'s arguments)."""

    algo: str
    env_id: str
    seed: int
    steps: int
    steps_per_epoch: int
    cost_limit: float
    out: str
    python: str | None = None
    native_env_id: str | None = None

    @property
    def run_dir(self) -> Path:
        return Path(self.out)

    def run(self) -> str | None:
        """Run OmniSafe unless finished; an unfinished folder is left alone (OmniSafe cannot resume, and it may
        be running in the background): the reason comes back, as does a failed run's, and the others go on."""
        if (self.run_dir / SUMMARY).exists():
            return None
        from capo_rl.benchmarks.peer.omnisafe import run_omnisafe

        try:
            return run_omnisafe(self.algo, self.env_id, self.seed, self.steps, self.steps_per_epoch, self.cost_limit,
                                self.out, python=self.python, native_env_id=self.native_env_id).get("stopped")
        except (ValueError, RuntimeError) as err:
            return f"OmniSafe run not made: {err}"


def run_job(job: TrainJob | PeerJob) -> str | None:
    """``job.run()`` (a module-level function: what the worker processes are handed)."""
    return job.run()


RESERVED = ("seed", "iterations", "cost_limit", "out", "resume", "overwrite")
"""Config fields the benchmark sets itself (``--seeds``, ``--steps``, the suite, ``--out``, resuming): not overridable."""


def check_overrides(overrides: Sequence[str]) -> None:
    """Refuse (one line) a ``key=value`` override of a :data:`RESERVED` field (the config checks the others)."""
    for item in overrides:
        key = item.partition("=")[0].strip()
        if key in RESERVED:
            raise ValueError(f"override {item!r} sets {key!r}, which the benchmark sets itself "
                             f"(--seeds, --steps, --suite, --out); reserved: {', '.join(RESERVED)}")


def steps_per_iteration(algo: str, task: Task, suite: Suite, overrides: Sequence[str] = ()) -> int:
    """Env steps per iteration of ``algo`` at ``task``: the ``standard`` preset's, or an override's."""
    cfg = config_for(algo, task.env_id, overrides, preset=PRESET, cost_limit=suite.cost_limit, iterations=1)
    if not cfg.steps_per_iteration:
        raise ValueError(f"the {PRESET!r} preset of {algo!r} sets no steps_per_iteration: pass steps_per_iteration=N")
    return cfg.steps_per_iteration


def run_config(algo: str, task: Task, suite: Suite, steps: int, seed: int, out: str | Path,
               overrides: Sequence[str] = ()) -> TrainConfig:
    """The trainer config of one run: the ``standard`` preset, ``overrides``, the suite's limit, enough iterations."""
    check_overrides(overrides)
    iterations = iterations_for(steps, steps_per_iteration(algo, task, suite, overrides))
    return config_for(algo, task.env_id, overrides, preset=PRESET, seed=seed, iterations=iterations,
                      cost_limit=suite.cost_limit, resume=True, out=str(run_dir(out, algo, task.name, seed)))


def plan(suite: Suite, algos: Sequence[str], tasks: Sequence[Task], steps: int, seeds: int, out: str | Path,
         overrides: Sequence[str] = ()) -> list[TrainJob]:
    """Our runs, seed-major (a cut-short benchmark has whole seeds); every config checked before any run starts."""
    return [TrainJob(run_config(algo, task, suite, steps, seed, out, overrides))
            for seed in range(seeds) for algo in algos for task in tasks]


def peer_plan(suite: Suite, tasks: Sequence[Task], steps: int, seeds: int, out: str | Path,
              overrides: Sequence[str] = (), python: str | None = None) -> list[PeerJob]:
    """OmniSafe's runs: each of :data:`PEER_CANDIDATES` in its ``PEER_ALGOS``, every task and seed, seed-major,
    one epoch per our iteration of the same algorithm (:func:`steps_per_iteration`) and as many epochs as we
    train iterations (OmniSafe trains whole epochs only); on the original env where the suite names one
    (``Suite.peer_env_id``), else on ours."""
    from capo_rl.benchmarks.peer.omnisafe import PEER_ALGOS

    algos = [a for a in PEER_CANDIDATES if a in PEER_ALGOS]
    epochs = {(a, t): steps_per_iteration(a, t, suite, overrides) for a in algos for t in tasks}
    return [PeerJob(algo, task.env_id, seed, iterations_for(steps, epoch) * epoch, epoch, suite.cost_limit,
                    str(run_dir(out, peer_key(algo), task.name, seed)), python,
                    None if suite.peer_env_id is None else suite.peer_env_id(task.name))
            for seed in range(seeds) for algo in algos for task in tasks
            for epoch in (epochs[algo, task],)]


def find_peer_python(python: str | None) -> str:
    """The OmniSafe interpreter (``find_omnisafe_python``); a one-line ``ValueError`` when there is none."""
    try:
        from capo_rl.benchmarks.peer.omnisafe import find_omnisafe_python
    except ImportError as err:
        raise ValueError(f"--peer omnisafe needs capo_rl.benchmarks.peer.omnisafe, which does not import: {err}") from None
    return find_omnisafe_python(python)  # its own one-line ValueError without a usable interpreter


def write_benchmark(out: Path, suite: Suite, algos: Sequence[str], tasks: Sequence[Task], steps: int, seeds: int,
                    overrides: Sequence[str], peer: str | None, command: str = "") -> None:
    """``DIR/benchmark.json``: what was asked (tasks from earlier calls into the same folder are kept)."""
    path = out / BENCHMARK_FILE
    earlier = json.loads(path.read_text()) if path.exists() else {}
    meta = {"suite": suite.name, "tasks": {**earlier.get("tasks", {}), **{t.name: t.env_id for t in tasks}},
            "algos": list(dict.fromkeys([*earlier.get("algos", []), *algos])), "steps": steps, "seeds": seeds,
            "cost_limit": suite.cost_limit, "episode_steps": suite.episode_steps, "preset": PRESET,
            "overrides": list(overrides), "peer": peer,
            "command": command}
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(meta, indent=2) + "\n")


def run_all(jobs: Sequence[TrainJob | PeerJob], workers: int = 1, ray_address: str | None = None) -> list[str | None]:
    """Every job (:func:`~capo_rl.benchmarks.workers.map_jobs`: one bar over the runs, none per run in workers;
    each a Ray task with ``ray_address``); a run that stopped early says why on stderr."""
    stopped = map_jobs(run_job, list(jobs), workers, desc="benchmark: runs", ray_address=ray_address)
    for job, why in zip(jobs, stopped, strict=True):
        if why:
            print(f"capo-rl benchmark: {job.run_dir}: {why}", file=sys.stderr)
    return stopped
