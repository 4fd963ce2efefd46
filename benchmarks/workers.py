"""Run a sweep's jobs one after another or in spawned worker processes, with one progress bar over the jobs.

``capo-rl reproduce`` (``benchmarks/paper/pipeline.py``) and ``capo-rl benchmark``
(``benchmarks/suite/``) both train many independent runs; :func:`map_jobs` is how either spreads
them over ``--workers`` processes. Every job runs on :data:`RUN_THREADS` torch threads, sequential or
in a worker, so a run's numbers do not depend on ``--workers``. Workers are *spawned* (not forked: a
forked torch or MuJoCo state is unsafe), and their per-run tqdm bars are off: only the bar over the
jobs shows.

``fn`` must be picklable for ``workers > 1``: a module-level function. Inside a :func:`worker_pool` block the
calls share their worker processes (a sweep's runs, then its scans); ``order`` submits the jobs in another order
than the one they are returned in (longest first keeps every worker busy to the end).

Examples:
    >>> map_jobs(abs, [-2, 3, -5], workers=1, desc="doctest", progress=False)
    [2, 3, 5]
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

import torch

from capo_rl.algos.cli import TRAIN_THREADS

RUN_THREADS = TRAIN_THREADS
"""Torch threads per training run, sequential or in a worker: a run's numbers then do not depend on
``--workers``. Measured (tiny reproduce sweep, 2026-12-16): two threads instead of one changed a CAPO
run's final ``P_c`` by 6e-4 relative after two updates (the detector's float sums in another order)."""
MAX_POOL_RESTARTS = 3
"""How often :func:`map_jobs` restarts its workers after one died (``kill -9``, the out-of-memory killer) before it
gives up; each restart reruns only the unfinished jobs, and a training run resumes from its last checkpoint."""
NO_PROGRESS_ENV = "TQDM_DISABLE"
"""tqdm reads this environment variable when it is imported, which in a spawned worker happens before
any initializer runs: set in the parent while the pool starts, the workers inherit it."""

Job = TypeVar("Job")
Result = TypeVar("Result")
_SHARED: dict[str, Any] = {}
"""The pool a :func:`worker_pool` block keeps (``workers``, ``executor``: None until the first call spawns it)."""


PARENT_POLL_S = 2.0
"""How often a sweep worker checks that the process that spawned it is alive (s)."""


def init_worker() -> None:
    """A sweep worker: :data:`RUN_THREADS` torch threads (the workers share the cores), and it exits when the sweep's
    process is gone: a killed ``capo-rl benchmark`` (SIGTERM, SIGKILL) runs no cleanup, and its spawned workers went
    on training for an hour (measured 2026-12-24)."""
    torch.set_num_threads(RUN_THREADS)
    threading.Thread(target=exit_with_parent, args=(os.getppid(),), daemon=True).start()


def exit_with_parent(parent: int, poll_s: float = PARENT_POLL_S) -> None:
    """Return never: end this process (``os._exit(1)``) once its parent is no longer ``parent``."""
    while True:
        time.sleep(poll_s)
        if os.getppid() != parent:
            os._exit(1)


@contextlib.contextmanager
def worker_pool(workers: int) -> Iterator[None]:
    """Keep :func:`map_jobs`' spawned workers alive across its calls with ``workers`` processes inside the block.

    A sweep trains its runs, then scans: with one pool for both, the scans start in the processes that trained,
    which have imported torch, MuJoCo and dm_control, loaded the compiled kernels and built the detector's ONNX
    Runtime session already (a fresh spawned worker spends 4-8 s on that before its first job: measured
    2026-12-24 on this 2-core machine, import 4.0-8.4 s, first scan 25.2 s against 15.2 s for the next). Nested
    blocks, ``workers == 1`` and Ray change nothing. A worker that dies is replaced as in :func:`map_jobs`.

    >>> with worker_pool(2):
    ...     map_jobs(abs, [-1, 2], workers=2, progress=False), map_jobs(abs, [-3], workers=2, progress=False)
    ([1, 2], [3])
    """
    if workers <= 1 or _SHARED:
        yield
        return
    _SHARED.update(workers=workers, executor=None)
    try:
        yield
    finally:
        executor = _SHARED.get("executor")
        _SHARED.clear()
        if executor is not None:
            executor.shutdown()


def map_jobs(fn: Callable[[Job], Result], jobs: Sequence[Job], workers: int = 1, desc: str = "runs",
             progress: bool = True, ray_address: str | None = None, order: Sequence[int] | None = None) -> list[Result]:
    """``[fn(job) for job in jobs]``, in order, in ``workers`` spawned processes when ``workers > 1``.

    A tqdm bar counts the finished jobs (``progress=False``: none). An exception in a job is raised
    here once the jobs before it are done, as the sequential loop would. A worker that dies (killed, out of
    memory) takes the pool down: the unfinished jobs run again in fresh workers, up to :data:`MAX_POOL_RESTARTS`
    times (a one-line warning each time), so ``fn`` must be safe to rerun (a training run resumes).

    ``order``: the indices of ``jobs`` in the order workers (or Ray) should take them, e.g. the longest first so
    that no worker idles at the end while another finishes a long job; the results keep the order of ``jobs``.
    One process runs the jobs as listed.

    ``ray_address``: run each job as a Ray task instead (:func:`_on_ray`; ``workers`` is then ignored, Ray's
    CPUs decide): ``"local"`` starts a Ray instance on this machine, ``"auto"`` joins the running cluster
    (``ray start``, ``RAY_ADDRESS``) or starts a local one when there is none, anything else is a cluster address.
    """
    if workers < 1:
        raise ValueError(f"workers={workers!r} must be >= 1")
    order = list(range(len(jobs))) if order is None else [int(i) for i in order]
    if sorted(order) != list(range(len(jobs))):
        raise ValueError(f"order must list each of the {len(jobs)} job indices once, got {order!r}")
    from tqdm.auto import tqdm

    # no disable=False when progress is on: an explicit argument would override the user's TQDM_DISABLE
    bar = tqdm(total=len(jobs), desc=desc, unit="run", **({} if progress else {"disable": True}))
    try:
        if ray_address is not None:
            return _on_ray(fn, jobs, ray_address, bar, order)
        if workers == 1:
            return _sequential(fn, jobs, bar)
        return _in_pool(fn, jobs, workers, bar, order)
    finally:
        bar.close()


def _sequential(fn: Callable[[Job], Result], jobs: Sequence[Job], bar: Any) -> list[Result]:
    threads = torch.get_num_threads()
    torch.set_num_threads(RUN_THREADS)
    try:
        results = []
        for job in jobs:
            results.append(fn(job))
            bar.update(1)
        return results
    finally:
        torch.set_num_threads(threads)


def _pool(workers: int) -> tuple[Any, bool]:
    """An executor of ``workers`` spawned processes: the :func:`worker_pool` block's (kept open), else a new one
    (closed by the caller: the flag)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    shared = _SHARED.get("workers") == workers
    if shared and _SHARED["executor"] is not None:
        return _SHARED["executor"], False
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=init_worker)
    if shared:
        _SHARED["executor"] = pool
    return pool, not shared


def _in_pool(fn: Callable[[Job], Result], jobs: Sequence[Job], workers: int, bar: Any, order: list[int]) -> list[Result]:
    from concurrent.futures.process import BrokenProcessPool

    previous = os.environ.get(NO_PROGRESS_ENV)
    os.environ[NO_PROGRESS_ENV] = "1"  # the pool spawns its workers on the first submits, below
    results: dict[int, Result] = {}
    pending = list(range(len(jobs)))
    restarts = 0
    try:
        while True:
            futures = {}
            pool, close = _pool(workers)
            try:
                unfinished = set(pending)
                futures = {i: pool.submit(fn, jobs[i]) for i in order if i in unfinished}
                for future in futures.values():
                    future.add_done_callback(_count_success(bar))
                for i in pending:  # in order: a job's own exception is raised as the sequential loop would
                    results[i] = futures[i].result()
                return [results[i] for i in range(len(jobs))]
            except BrokenProcessPool as err:
                if not close:  # the shared pool is broken: the next round spawns a fresh one
                    _SHARED["executor"], close = None, True
                finished = [i for i, f in futures.items() if f.done() and not f.cancelled() and f.exception() is None]
                results.update({i: futures[i].result() for i in finished})
                pending = [i for i in pending if i not in results]
                if restarts == MAX_POOL_RESTARTS:
                    raise RuntimeError(f"worker processes died {restarts + 1} times ({err}); {len(pending)} job(s) "
                                       "unfinished: rerun the same command to resume them") from None
                restarts += 1
                print(f"capo-rl: warning: a worker process died ({err}); restarting the workers for the "
                      f"{len(pending)} unfinished job(s), which resume from their last checkpoints", file=sys.stderr)
            finally:
                if close:
                    pool.shutdown()
    finally:
        if previous is None:
            os.environ.pop(NO_PROGRESS_ENV, None)
        else:
            os.environ[NO_PROGRESS_ENV] = previous


RAY_TASK_CPUS = RUN_THREADS
"""CPUs each Ray task declares: a run trains on :data:`RUN_THREADS` torch threads, so Ray packs one per CPU."""
RAY_TASK_RETRIES = MAX_POOL_RESTARTS
"""Ray reruns a task whose worker died this many times (each rerun resumes the run from its last checkpoint)."""
MISSING_RAY = 'the --ray option needs Ray, the ray extra: pip install "capo-rl[ray]"'
"""The one line :func:`require_ray` raises without the ``ray`` package."""


def require_ray() -> None:
    """Fail before any work when Ray is not installed (an ``ImportError`` naming the extra)."""
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        raise ImportError(MISSING_RAY)


def connect_ray(address: str) -> str:
    """Start or join Ray (see :func:`map_jobs`); returns how (``started a local Ray instance`` / ``joined ...``)."""
    import ray

    if ray.is_initialized():
        return "reusing this process's Ray connection"
    options = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    if address == "local":
        ray.init(**options)
        return "started a local Ray instance"
    if address == "auto":
        try:
            ray.init(address="auto", **options)
            return "joined the running Ray cluster"
        except ConnectionError:
            ray.init(**options)
            return "no running Ray cluster: started a local Ray instance"
    ray.init(address=address, **options)
    return f"joined the Ray cluster at {address}"


def _on_ray(fn: Callable[[Job], Result], jobs: Sequence[Job], address: str, bar: Any,
            order: list[int] | None = None) -> list[Result]:
    """Each job a Ray task declaring :data:`RAY_TASK_CPUS` CPU(s), retried :data:`RAY_TASK_RETRIES` times on worker
    loss, submitted in ``order``; results in job order (a job's own exception is raised, as the sequential loop
    would)."""
    import ray

    how = connect_ray(address)
    print(f"capo-rl: {how} ({ray.cluster_resources().get('CPU', 0):g} CPUs)", file=sys.stderr)
    task = ray.remote(num_cpus=RAY_TASK_CPUS, max_retries=RAY_TASK_RETRIES, retry_exceptions=False)(_ray_job)
    submitted = {i: task.remote(fn, jobs[i]) for i in (range(len(jobs)) if order is None else order)}
    refs = [submitted[i] for i in range(len(jobs))]
    waiting = list(refs)
    while waiting:
        done, waiting = ray.wait(waiting, num_returns=1)
        bar.update(len(done))
    return ray.get(refs)


def _ray_job(fn: Callable[[Job], Result], job: Job) -> Result:
    """One job inside a Ray worker, on :data:`RUN_THREADS` torch threads like a pool worker."""
    init_worker()
    return fn(job)


def _count_success(bar: Any) -> Callable[[Any], None]:
    """A done-callback that advances ``bar`` for a job that finished (not one a dead worker took down)."""

    def update(future: Any) -> None:
        if not future.cancelled() and future.exception() is None:
            bar.update(1)

    return update
