"""OmniSafe 0.5.0 on our Gymnasium envs, written out as one of our run directories.

:func:`run_omnisafe` starts ``omnisafe_client.py`` under the OmniSafe venv's python
(:func:`find_omnisafe_python`; setting it up: docs/peer.md), which serves the env through
:mod:`capo_rl.benchmarks.peer.env_server` under *our* python (``sys.executable``), then turns
OmniSafe's ``progress.csv`` into our layout in ``out``:

* ``metrics.jsonl``: one row per OmniSafe epoch: ``iteration`` (0-based), ``frames`` (cumulative
  env steps, OmniSafe's ``TotalEnvSteps``), ``return_mean``, ``cost_mean``,
  ``episode_length_mean`` (``Metrics/EpRet``, ``Metrics/EpCost``, ``Metrics/EpLen``),
  ``wall_time_s`` (cumulative, ``Time/Total``) and ``cost_limit``;
* ``summary.json``: ``final_return``, ``final_cost``, ``total_frames``, ``wall_time_s``,
  ``iterations`` (written last: its presence marks a finished run);
* ``peer.json``: the library, the versions of OmniSafe's stack (read inside its venv) and of the
  env's side (ours), the algorithm, OmniSafe's exact resolved config and the command line;
* ``client.log`` (OmniSafe's console), ``job.json``, ``client.json`` and ``omnisafe_logs/`` (OmniSafe's own).

What the numbers mean. OmniSafe's ``Metrics/EpRet``, ``Metrics/EpCost`` and ``Metrics/EpLen`` are
its logger's *windowed* means: each finished episode's undiscounted return, cost and length go into
a ``deque(maxlen=50)`` that is never cleared between epochs (OmniSafe 0.5.0,
``omnisafe/algorithms/on_policy/base/policy_gradient.py``: ``register_key('Metrics/EpRet',
window_length=50)``; ``omnisafe/common/logger.py``: windowed keys are averaged over the deque and
kept). So a row averages the last :data:`LOGGER_WINDOW` episodes, possibly from earlier epochs
(with 1000-step episodes and 10k steps per epoch: the last 5 epochs), not only the epoch's batch
as our trainer's rows do; an epoch before any episode has finished logs NaN, written here as None.
OmniSafe's ``cost_limit`` bounds that undiscounted episode cost (CPO reads ``Metrics/EpCost`` as
its ``J_C``). Everything not set by :func:`omnisafe_config` is OmniSafe's own default.

A finished ``out`` (``summary.json``) is returned as it is; OmniSafe cannot resume mid-run, so a
non-empty ``out`` without it is refused unless ``overwrite`` (then the run starts again).

    python -m capo_rl.benchmarks.peer.omnisafe cpo capo_rl/PendulumCost-v0 --seed 0 --steps 4000 \\
        --steps-per-epoch 2000 --cost-limit 25 --out runs/omnisafe_cpo/s0 [--python PY]

prints ``summary.json``.

Examples:
    >>> PEER_ALGOS["cpo"], PEER_ALGOS["ppo_lag"]
    ('CPO', 'PPOLag')
    >>> cfg = omnisafe_config("ppo_lag", seed=1, steps=4000, steps_per_epoch=2000, cost_limit=25, log_dir="logs")
    >>> cfg["lagrange_cfgs"], cfg["train_cfgs"]["torch_threads"], cfg["logger_cfgs"]["use_wandb"]
    ({'cost_limit': 25.0}, 1, False)
    >>> omnisafe_config("cpo", 0, 4000, 2000, 25.0, "logs")["algo_cfgs"]
    {'steps_per_epoch': 2000, 'cost_limit': 25.0}
    >>> csv_text = [
    ...     "Metrics/EpRet,Metrics/EpCost,Metrics/EpLen,Train/Epoch,TotalEnvSteps,Time/Total",
    ...     "-1200.5,30.0,200.0,0,2000,10.5",
    ...     "-900.25,12.0,200.0,1,4000,21.0"]
    >>> rows = rows_from_progress(csv_text, cost_limit=25.0)
    >>> rows[1]  # doctest: +NORMALIZE_WHITESPACE
    {'iteration': 1, 'frames': 4000, 'return_mean': -900.25, 'cost_mean': 12.0,
     'episode_length_mean': 200.0, 'wall_time_s': 21.0, 'cost_limit': 25.0}
    >>> summarize(rows)
    {'final_return': -900.25, 'final_cost': 12.0, 'total_frames': 4000, 'wall_time_s': 21.0, 'iterations': 2}
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import subprocess
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from capo_rl.benchmarks.peer.env_server import package_versions

OMNISAFE_PYTHON_ENV = "CAPO_RL_OMNISAFE_PYTHON"
"""Environment variable naming the OmniSafe venv's python when no ``python`` argument is given."""
PEER_ALGOS: dict[str, str] = {"cpo": "CPO", "ppo_lag": "PPOLag", "trpo": "TRPO", "pg": "PolicyGradient"}
"""Our algorithm names (``capo_rl.algos.registry.ALGORITHMS``) -> OmniSafe's counterparts."""
COST_LIMIT_SECTION: dict[str, str | None] = {"CPO": "algo_cfgs", "PPOLag": "lagrange_cfgs",
                                             "TRPO": None, "PolicyGradient": None}
"""Where OmniSafe 0.5.0 reads ``cost_limit`` (``omnisafe/configs/on-policy/<ALGO>.yaml``); None: unconstrained."""
LOGGER_WINDOW = 50
"""Episodes in OmniSafe 0.5.0's windowed means of EpRet/EpCost/EpLen (``policy_gradient.py``, ``window_length=50``)."""
PROGRESS_COLUMNS: dict[str, str] = {"frames": "TotalEnvSteps", "return_mean": "Metrics/EpRet",
                                    "cost_mean": "Metrics/EpCost", "episode_length_mean": "Metrics/EpLen",
                                    "wall_time_s": "Time/Total"}
"""Our metric-row key -> OmniSafe's ``progress.csv`` column."""
SERVER_MODULE = "capo_rl.benchmarks.peer.env_server"
CLIENT_SCRIPT = Path(__file__).resolve().with_name("omnisafe_client.py")
RUN_FILES = ("summary.json", "metrics.jsonl", "peer.json", "job.json", "client.json", "client.log", "omnisafe_logs")
"""What a run writes in ``out`` (and ``overwrite`` removes)."""
ENV_SIDE_PACKAGES = ("capo-rl", "gymnasium", "mujoco", "numpy", "numba", "onnxruntime")


def find_omnisafe_python(python: str | None = None) -> str:
    """The OmniSafe venv's python: ``python``, else ``$CAPO_RL_OMNISAFE_PYTHON``; a one-line error if neither is usable."""
    candidate = python or os.environ.get(OMNISAFE_PYTHON_ENV)
    if not candidate:
        raise ValueError(f"no OmniSafe python: pass python=... (--python) or set {OMNISAFE_PYTHON_ENV} "
                         "to the python of an OmniSafe 0.5.0 venv (set-up: docs/peer.md)")
    found = shutil.which(candidate)
    if found is None:
        raise ValueError(f"OmniSafe python {candidate!r} is not an executable file (set-up of its venv: docs/peer.md)")
    return found


def peer_algo(algo: str) -> str:
    """OmniSafe's name for our ``algo``; a one-line error for an unknown one."""
    if algo not in PEER_ALGOS:
        raise ValueError(f"algo={algo!r} has no OmniSafe counterpart here: choose from {', '.join(PEER_ALGOS)}")
    return PEER_ALGOS[algo]


def omnisafe_config(algo: str, seed: int, steps: int, steps_per_epoch: int, cost_limit: float,
                    log_dir: str | Path) -> dict[str, Any]:
    """OmniSafe's ``custom_cfgs`` for one run: only these entries differ from its defaults."""
    name = peer_algo(algo)
    if steps_per_epoch <= 0 or steps < steps_per_epoch or steps % steps_per_epoch:
        raise ValueError(f"steps={steps} must be a positive multiple of steps_per_epoch={steps_per_epoch} "
                         "(OmniSafe trains steps // steps_per_epoch whole epochs)")
    cfg: dict[str, Any] = {
        "seed": int(seed),
        "train_cfgs": {"total_steps": int(steps), "torch_threads": 1, "vector_env_nums": 1},
        "algo_cfgs": {"steps_per_epoch": int(steps_per_epoch)},
        "logger_cfgs": {"use_wandb": False, "use_tensorboard": False, "log_dir": str(log_dir)},
    }
    section = COST_LIMIT_SECTION[name]
    if section is not None:
        cfg.setdefault(section, {})["cost_limit"] = float(cost_limit)
    return cfg


def _number(text: str) -> float | None:
    value = float(text)
    return value if math.isfinite(value) else None


def rows_from_progress(lines: Iterable[str], cost_limit: float) -> list[dict[str, Any]]:
    """OmniSafe ``progress.csv`` lines -> our metric rows (one per epoch; NaN -> None)."""
    reader = csv.DictReader(lines)
    missing = [c for c in PROGRESS_COLUMNS.values() if c not in (reader.fieldnames or [])]
    if missing:
        raise ValueError(f"progress.csv lacks columns {missing}: has {reader.fieldnames}")
    rows = []
    for iteration, record in enumerate(reader):
        row: dict[str, Any] = {"iteration": iteration}
        for key, column in PROGRESS_COLUMNS.items():
            row[key] = _number(record[column])
        row["frames"] = int(row["frames"])
        row["cost_limit"] = float(cost_limit)
        rows.append(row)
    return rows


def summarize(rows: list[Mapping[str, Any]]) -> dict[str, Any]:
    """``summary.json``: the last row's return and cost, total frames and wall time, and the row count."""
    last = rows[-1] if rows else {}
    return {"final_return": last.get("return_mean"), "final_cost": last.get("cost_mean"),
            "total_frames": last.get("frames", 0), "wall_time_s": last.get("wall_time_s", 0.0),
            "iterations": len(rows)}


def _env_side_versions() -> dict[str, str | None]:
    return package_versions(ENV_SIDE_PACKAGES)


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    tmp.replace(path)


def _prepare_out(out: Path, overwrite: bool) -> None:
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise ValueError(f"out={str(out)!r} is not empty and has no summary.json (an unfinished run?): "
                             "pass overwrite=True (--overwrite) to start it again")
        for name in RUN_FILES:
            path = out / name
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
    out.mkdir(parents=True, exist_ok=True)


def _last_line(path: Path) -> str:
    lines = [line.strip() for line in path.read_text(errors="replace").splitlines() if line.strip()]
    return lines[-1] if lines else "(empty log)"


def run_omnisafe(algo: str, env_id: str, seed: int, steps: int, steps_per_epoch: int, cost_limit: float,
                 out: str | Path, python: str | None = None, env_kwargs: dict | None = None,
                 overwrite: bool = False, native_env_id: str | None = None) -> dict[str, Any]:
    """Train OmniSafe's ``algo`` on our ``env_id`` and write our run layout in ``out``; ``summary.json``'s content.

    ``native_env_id``: train on that env of OmniSafe's own venv instead (e.g. Safety-Gymnasium's
    ``SafetyPointGoal1-v0``, through OmniSafe's own adapter), not on ours; ``env_id`` then only names the task
    ours it is compared with, and ``peer.json`` records both. ``env_kwargs`` are for our env only.
    """
    if native_env_id is not None and env_kwargs:
        raise ValueError(f"env_kwargs={env_kwargs!r}: a native env ({native_env_id!r}) is made by OmniSafe, "
                         "which takes no keyword arguments for it here")
    out = Path(out).resolve()
    if (out / "summary.json").exists():
        return json.loads((out / "summary.json").read_text())
    name = peer_algo(algo)
    custom_cfgs = omnisafe_config(algo, seed, steps, steps_per_epoch, cost_limit, out / "omnisafe_logs")
    omni_python = find_omnisafe_python(python)
    _prepare_out(out, overwrite)
    job = {"algo": name, "env_id": env_id, "seed": int(seed), "env_kwargs": dict(env_kwargs or {}),
           "server": [sys.executable, "-m", SERVER_MODULE], "custom_cfgs": custom_cfgs,
           "native_env_id": native_env_id, "result": str(out / "client.json")}
    _write_json(out / "job.json", job)
    command = [omni_python, str(CLIENT_SCRIPT), str(out / "job.json")]
    log = out / "client.log"
    with log.open("w") as stream:
        status = subprocess.run(command, stdin=subprocess.DEVNULL, stdout=stream, stderr=subprocess.STDOUT,
                                cwd=out, check=False).returncode
    if status != 0 or not (out / "client.json").exists():
        raise RuntimeError(f"OmniSafe {name} on {native_env_id or env_id} failed (exit {status}): {_last_line(log)} (log: {log})")
    result = json.loads((out / "client.json").read_text())
    progress = Path(result["log_dir"]) / "progress.csv"
    with progress.open(newline="") as lines:
        rows = rows_from_progress(lines, cost_limit)
    with (out / "metrics.jsonl").open("w") as stream:
        stream.writelines(json.dumps(row) + "\n" for row in rows)
    _write_json(out / "peer.json", {
        "library": "omnisafe", "algo": algo, "peer_algo": name, "env_id": env_id, "native_env_id": native_env_id,
        "seed": int(seed),
        "env_kwargs": job["env_kwargs"], "versions": result["versions"], "env_side_versions": _env_side_versions(),
        "custom_cfgs": custom_cfgs, "config": result["config"], "progress_csv": str(progress),
        "logger_window_episodes": LOGGER_WINDOW, "learn": result["learn"],
        "process_wall_time_s": result["wall_time_s"], "command": command})
    summary = summarize(rows)
    _write_json(out / "summary.json", summary)
    return summary


def main(argv: list[str] | None = None) -> int:
    """The command line: run, print ``summary.json``; a bad argument is one line on stderr (exit 2)."""
    parser = argparse.ArgumentParser(prog="python -m capo_rl.benchmarks.peer.omnisafe",
                                     description="Run OmniSafe on one of our Gymnasium envs, as our run directory.")
    parser.add_argument("algo", help=f"our algorithm name: {', '.join(PEER_ALGOS)}")
    parser.add_argument("env_id", help="a Gymnasium id our venv makes, e.g. capo_rl/PendulumCost-v0")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, required=True, help="total env steps")
    parser.add_argument("--steps-per-epoch", type=int, required=True)
    parser.add_argument("--cost-limit", type=float, required=True, help="on the undiscounted episode cost")
    parser.add_argument("--out", required=True, help="the run directory")
    parser.add_argument("--python", default=None, help=f"OmniSafe venv's python (default: ${OMNISAFE_PYTHON_ENV})")
    parser.add_argument("--env-kwargs", default="{}", help="JSON object of gymnasium.make keyword arguments")
    parser.add_argument("--overwrite", action="store_true", help="restart an unfinished run in --out")
    parser.add_argument("--native-env", default=None, metavar="ID",
                        help="train on this env of OmniSafe's venv (e.g. SafetyPointGoal1-v0) instead of ours")
    args = parser.parse_args(argv)
    try:
        env_kwargs = json.loads(args.env_kwargs)
        if not isinstance(env_kwargs, dict):
            raise ValueError(f"--env-kwargs={args.env_kwargs!r} is not a JSON object")
        summary = run_omnisafe(args.algo, args.env_id, args.seed, args.steps, args.steps_per_epoch,
                               args.cost_limit, args.out, python=args.python, env_kwargs=env_kwargs,
                               overwrite=args.overwrite, native_env_id=args.native_env)
    except (ValueError, RuntimeError) as exc:
        parser.exit(2, f"error: {exc}\n")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
