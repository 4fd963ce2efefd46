"""Our navigation envs against Safety-Gymnasium 1.0's, task by task: spaces, episode statistics and step rates.

    python -m capo_rl.benchmarks.peer.navigation_parity --out DIR [--tasks PointGoal1,CarGoal1,...]
        [--episodes 50] [--seed 0] [--python PY] [--speed-tasks PointGoal1,CarGoal1] [--speed-steps 2000]
        [--speed-repeats 3]

Safety-Gymnasium 1.0.0 lives in the OmniSafe venv (docs/peer.md; found as :func:`run_omnisafe` finds it:
``--python``, else ``$CAPO_RL_OMNISAFE_PYTHON``). Its half of every measurement runs there, in
``navigation_worker.py`` (beside this file) as a script given a JSON job; our half runs here, with the same
functions of the same file imported (:mod:`capo_rl.benchmarks.peer.navigation_worker`). For each task
(``PointGoal1``: ours ``capo_rl/SafetyPointGoal1-v0``, theirs ``SafetyPointGoal1-v0``, both unwrapped):

1. **spaces**: the observation's keys in order, each key's size and bounds (ours: ``observation_layout`` and
   ``observation_space_dict``; theirs: ``env.task.obs_info.obs_space_dict``, which its flat observation
   follows), and the action bounds;
2. **episodes**: ``--episodes`` episodes of 1000 steps under each policy of
   :data:`~capo_rl.benchmarks.peer.navigation_worker.POLICIES` (uniform random actions; the scripted
   goal-seeker, which reads only the observation); per episode the return, the cost (``info["cost"]`` ours,
   ``step``'s cost theirs, summed), each cost type the original reports (``info["cost_<type>"]`` summed) and the
   goals met (steps with ``goal_met``). A cell is one (task, policy, statistic): ours mean +- SE against
   theirs, agreeing when ``|difference| <= 2 sqrt(SE_ours^2 + SE_theirs^2)`` (:func:`agrees`);
3. **speed** (``--speed-tasks``): steps per second of uniform random actions after a reset, resets excluded
   (timed apart), ``--speed-repeats`` rounds alternating the two implementations, medians.

Both implementations' episodes run at once (theirs in its process, ours here); the speed rounds run alone.
``DIR`` then holds ``parity.json`` (everything, every episode's numbers included), ``parity.csv`` (one row per
cell), ``speed.json``, ``parity.md`` (the tables) and the worker's ``original_*.json`` jobs, results and logs.

Examples:
    >>> parse_tasks("PointGoal1,CarPush2")
    ('PointGoal1', 'CarPush2')
    >>> mean_se([1.0, 2.0, 3.0])  # s = 1, n = 3
    (2.0, 0.5773502691896258)
    >>> agrees(10.0, 1.0, 12.5, 1.0), agrees(10.0, 1.0, 13.0, 1.0)  # 2 sqrt(2) = 2.83
    (True, False)
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import math
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from capo_rl.algos.episodes import standard_error
from capo_rl.benchmarks.peer import navigation_worker as worker
from capo_rl.benchmarks.peer.omnisafe import _last_line, find_omnisafe_python
from capo_rl.benchmarks.provenance import git_commit, versions

TASKS = tuple(f"{agent}{task}{level}" for agent in ("Point", "Car") for task in ("Goal", "Button", "Push")
              for level in range(3))
"""The 18 navigation tasks, ``<Agent><Task><level>`` (ours: ``capo_rl/Safety<name>-v0``)."""
SHORT_TASKS = ("PointGoal1", "CarGoal1", "PointGoal2", "PointButton1", "PointPush1")
"""The tasks of the run reported in docs/results/navigation.md (all 18 at 50 episodes take hours here)."""
SPEED_TASKS = ("PointGoal1", "CarGoal1")
"""Default ``--speed-tasks``."""
AGREEMENT_SIGMAS = 2.0
"""Two means agree when they differ by at most this many standard errors of their difference."""
BASE_METRICS = ("return", "cost", "goals")
"""The per-episode statistics of every task; the cost types the original reports follow them."""
WORKER_SCRIPT = Path(worker.__file__).resolve()
"""``navigation_worker.py``, run as a script under Safety-Gymnasium's python."""


# ---------------------------------------------------------------------------------------------- statistics
def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """The mean of ``values`` and its standard error (sample standard deviation / sqrt(n)); n >= 2."""
    se = standard_error(list(values))
    if se is None:
        raise ValueError(f"a standard error needs at least 2 values, got {len(values)}")
    return math.fsum(values) / len(values), se


def agrees(mean_a: float, se_a: float, mean_b: float, se_b: float, sigmas: float = AGREEMENT_SIGMAS) -> bool:
    """``|mean_a - mean_b| <= sigmas * sqrt(se_a^2 + se_b^2)``."""
    return abs(mean_a - mean_b) <= sigmas * math.hypot(se_a, se_b)


def compare_rows(ours: Sequence[Mapping[str, float]], original: Sequence[Mapping[str, float]]) -> dict[str, dict]:
    """Statistic -> ours and the original's mean and SE, their difference, the tolerance and the verdict.

    The statistics: :data:`BASE_METRICS`, then each ``cost_<type>`` the original's episodes report (a type
    an episode lacks counts 0 there: Safety-Gymnasium leaves ``cost_buttons`` out of some steps' info).
    """
    types = sorted({k for row in original for k in row if k.startswith("cost_")})
    cells = {}
    for metric in (*BASE_METRICS, *types):
        m_a, se_a = mean_se([row.get(metric, 0.0) for row in ours])
        m_b, se_b = mean_se([row.get(metric, 0.0) for row in original])
        cells[metric] = {"ours": {"mean": m_a, "se": se_a, "n": len(ours)},
                         "original": {"mean": m_b, "se": se_b, "n": len(original)},
                         "diff": m_a - m_b, "tolerance": AGREEMENT_SIGMAS * math.hypot(se_a, se_b),
                         "agree": agrees(m_a, se_a, m_b, se_b),
                         "ours_reports_it": any(metric in row for row in ours) or metric in BASE_METRICS}
    return cells


def compare_spaces(ours: Mapping[str, Any], original: Mapping[str, Any]) -> dict[str, Any]:
    """Two :func:`~capo_rl.benchmarks.peer.navigation_worker.describe_spaces`: which parts are equal."""
    keys_a, keys_b = [k for k, _ in ours["observation"]], [k for k, _ in original["observation"]]
    sizes_a, sizes_b = ([d["size"] for _, d in side["observation"]] for side in (ours, original))
    bounds_a, bounds_b = ([(d["low"], d["high"]) for _, d in side["observation"]] for side in (ours, original))
    found = {"keys": keys_a == keys_b, "sizes": keys_a == keys_b and sizes_a == sizes_b,
             "observation_bounds": keys_a == keys_b and bounds_a == bounds_b,
             "action_bounds": ours["action"] == original["action"]}
    return {**found, "agree": all(found.values()), "ours": ours, "original": original}


# ---------------------------------------------------------------------------------------------- our side
def check_task(task: str) -> None:
    """A one-line error unless ``task`` is one of :data:`TASKS`."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}: choose from {', '.join(TASKS)}")


def parse_tasks(text: str) -> tuple[str, ...]:
    """Comma-separated task names (``PointGoal1``, ...), each one of :data:`TASKS`; a one-line error otherwise."""
    tasks = tuple(t.strip() for t in text.split(",") if t.strip())
    if not tasks:
        raise ValueError(f"no task in {text!r}: choose from {', '.join(TASKS)}")
    for task in tasks:
        check_task(task)
    return tasks


def our_env(task: str) -> Any:
    """Our unwrapped env of ``task`` (``capo_rl/Safety<task>-v0``)."""
    import gymnasium

    import capo_rl.envs  # noqa: F401 - registers the ids

    return gymnasium.make(f"capo_rl/Safety{task}-v0").unwrapped


def our_callables(env: Any) -> tuple[worker.Reset, worker.Step]:
    """``reset(seed) -> obs`` and ``step(action) -> (obs, reward, cost, terminated, truncated, info)`` of our env."""
    def reset(seed):
        return env.reset(seed=seed)[0]

    def step(action):
        obs, reward, terminated, truncated, info = env.step(action)
        return obs, reward, info["cost"], terminated, truncated, info

    return reset, step


def our_spaces(env: Any) -> dict[str, Any]:
    """Our side of :func:`compare_spaces`: the keys and sizes of ``observation_layout``, bounds from the Dict space."""
    described = worker.describe_spaces(((k, env.observation_space_dict[k]) for k in env.observation_layout),
                                       env.action_space)
    for key, entry in described["observation"]:
        entry["size"] = env.observation_layout[key].stop - env.observation_layout[key].start
    return described


def our_cell(task: str, policy: str, episodes: int, seed: int) -> list[dict[str, float]]:
    """Our side of one (task, policy): :func:`~capo_rl.benchmarks.peer.navigation_worker.run_episodes`' rows."""
    env = our_env(task)
    reset, step = our_callables(env)
    agent, kind = worker._agent_task(task)
    return worker.run_episodes(reset, step, env.action_space.low, env.action_space.high, env.observation_layout,
                               agent, kind, policy, episodes, seed)


def our_step_rate(task: str, steps: int, seed: int) -> dict[str, Any]:
    """Our side of one speed round: :func:`~capo_rl.benchmarks.peer.navigation_worker.step_rate` on a fresh env."""
    env = our_env(task)
    reset, step = our_callables(env)
    return worker.step_rate(reset, step, env.action_space.low, env.action_space.high, steps, seed)


# ---------------------------------------------------------------------------------------------- the original's side
def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    tmp.replace(path)


def start_original(python: str, out: Path, name: str, job: dict[str, Any]) -> tuple[subprocess.Popen, Path, Path]:
    """Start the worker on ``job`` under ``python``; (process, result file, log file)."""
    result, log = out / f"original_{name}.result.json", out / f"original_{name}.log"
    job = {**job, "result": str(result)}
    _write_json(out / f"original_{name}.job.json", job)
    with log.open("w") as stream:
        process = subprocess.Popen([python, str(WORKER_SCRIPT), str(out / f"original_{name}.job.json")],
                                   stdin=subprocess.DEVNULL, stdout=stream, stderr=subprocess.STDOUT, cwd=out)
    return process, result, log


def finish_original(process: subprocess.Popen, result: Path, log: Path) -> dict[str, Any]:
    """Wait for a started worker; its result, or a one-line error naming the log."""
    status = process.wait()
    answer = json.loads(result.read_text()) if result.exists() else {}
    if status != 0 or not answer.get("done"):
        raise RuntimeError(f"Safety-Gymnasium worker failed (exit {status}): {_last_line(log)} (log: {log})")
    return answer


def _median(values: Sequence[float]) -> float:
    ordered = sorted(values)
    mid = len(ordered) // 2
    return ordered[mid] if len(ordered) % 2 else (ordered[mid - 1] + ordered[mid]) / 2


# ---------------------------------------------------------------------------------------------- the run
def run_parity(out: str | Path, tasks: Sequence[str] = TASKS, episodes: int = 50, seed: int = 0,
               python: str | None = None, speed_tasks: Sequence[str] = SPEED_TASKS, speed_steps: int = 2000,
               speed_repeats: int = 3, command: str | None = None) -> dict[str, Any]:
    """Compare ``tasks`` (spaces and episodes) and ``speed_tasks`` (step rates); write ``out``; ``parity.json``'s content."""
    tasks, speed_tasks = tuple(tasks), tuple(speed_tasks)
    for task in (*tasks, *speed_tasks):
        check_task(task)
    if episodes < 2 or speed_steps < 1 or speed_repeats < 1:
        raise ValueError(f"episodes={episodes} must be >= 2 (a standard error), speed_steps={speed_steps} and "
                         f"speed_repeats={speed_repeats} >= 1")
    omni = find_omnisafe_python(python)
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()

    # spaces and speed: alone on the machine, alternating the two implementations
    original_speed: dict[str, list] = {t: [] for t in speed_tasks}
    ours_speed: dict[str, list] = {t: [] for t in speed_tasks}
    original_spaces: dict[str, Any] = {}
    original_versions: dict[str, Any] = {}
    for r in range(speed_repeats):
        job = {"spaces": list(tasks) if r == 0 else [],
               "speed": {"tasks": list(speed_tasks), "steps": speed_steps, "repeats": 1, "seed": seed + r}}
        answer = finish_original(*start_original(omni, out, f"speed{r}", job))
        original_spaces.update(answer["spaces"])
        original_versions = {**answer["versions"], "python": answer["python"]}
        for task in speed_tasks:
            original_speed[task] += answer["speed"][task]
            ours_speed[task].append(our_step_rate(task, speed_steps, seed + r))
            print(f"speed round {r}: {task} ours {ours_speed[task][-1]['steps_per_s']:.0f} steps/s, original "
                  f"{original_speed[task][-1]['steps_per_s']:.0f} steps/s", flush=True)
    spaces = {task: compare_spaces(our_spaces(our_env(task)), original_spaces[task]) for task in tasks}

    # episodes: theirs in the worker, ours here, at the same time
    cells = [{"task": t, "policy": p, "episodes": episodes, "seed": seed} for t in tasks for p in worker.POLICIES]
    process = start_original(omni, out, "episodes", {"cells": cells})
    ours_rows = {}
    for cell in cells:
        t0 = time.perf_counter()
        ours_rows[cell["task"], cell["policy"]] = our_cell(cell["task"], cell["policy"], episodes, seed)
        print(f"ours {cell['task']} {cell['policy']}: {episodes} episodes in {time.perf_counter() - t0:.0f} s", flush=True)
    answer = finish_original(*process)
    original_rows = {(c["task"], c["policy"]): c["episodes_data"] for c in answer["cells"]}

    speed = {task: {side: {"steps_per_s_median": _median([run["steps_per_s"] for run in runs[task]]),
                           "reset_s_median": _median([s for run in runs[task] for s in run["reset_s"]]),
                           "runs": runs[task]}
                    for side, runs in (("ours", ours_speed), ("original", original_speed))}
             for task in speed_tasks}
    for entry in speed.values():
        entry["ratio"] = entry["ours"]["steps_per_s_median"] / entry["original"]["steps_per_s_median"]
    result = {
        "command": command, "date": datetime.date.today().isoformat(), "commit": git_commit(),
        "versions": {"ours": versions(), "original": original_versions},
        "episodes": episodes, "seed": seed, "episode_steps": worker.EPISODE_STEPS, "tasks": list(tasks),
        "agreement_sigmas": AGREEMENT_SIGMAS, "spaces": spaces,
        "cells": {task: {policy: compare_rows(ours_rows[task, policy], original_rows[task, policy])
                         for policy in worker.POLICIES} for task in tasks},
        "episodes_data": {task: {policy: {"ours": ours_rows[task, policy], "original": original_rows[task, policy]}
                                 for policy in worker.POLICIES} for task in tasks},
        "speed": speed, "wall_time_s": time.perf_counter() - started,
    }
    write_report(out, result)
    return result


def cell_rows(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """``parity.csv``'s rows: one per (task, policy, statistic)."""
    rows = []
    for task, policies in result["cells"].items():
        for policy, metrics in policies.items():
            for metric, c in metrics.items():
                rows.append({"task": task, "policy": policy, "metric": metric, "ours_mean": c["ours"]["mean"],
                             "ours_se": c["ours"]["se"], "original_mean": c["original"]["mean"],
                             "original_se": c["original"]["se"], "diff": c["diff"], "tolerance": c["tolerance"],
                             "agree": c["agree"], "n_ours": c["ours"]["n"], "n_original": c["original"]["n"]})
    return rows


def _short(commit: str | None) -> str:
    head, _, dirty = (commit or "unknown").partition("+")
    return head[:7] + (f"+{dirty}" if dirty else "")


def _pm(side: Mapping[str, float]) -> str:
    return f"{side['mean']:.2f} ± {side['se']:.2f}"


def markdown(result: Mapping[str, Any]) -> str:
    """``parity.md``: the spaces, the cells and the speed as Markdown tables."""
    rows = cell_rows(result)
    agreeing = sum(r["agree"] for r in rows)
    lines = [f"# Navigation parity: capo_rl against Safety-Gymnasium {result['versions']['original'].get('safety-gymnasium')}",
             "", f"Command: `{result['command']}`; {result['date']}, commit {_short(result['commit'])}; "
             f"{result['episodes']} episodes of {result['episode_steps']} steps per task and policy, seed {result['seed']}.",
             "", "## Spaces", "", "| task | keys, in order | sizes | observation bounds | action bounds |",
             "|---|---|---|---|---|"]
    mark = {True: "same", False: "**differ**"}
    for task, s in result["spaces"].items():
        lines.append(f"| {task} | {mark[s['keys']]} | {mark[s['sizes']]} | {mark[s['observation_bounds']]} | "
                     f"{mark[s['action_bounds']]} |")
    lines += ["", f"## Episodes ({agreeing} of {len(rows)} cells agree)", "",
              f"Mean ± SE over episodes; a cell agrees when |diff| <= {result['agreement_sigmas']:g} sqrt(SE_ours² + "
              "SE_original²) (the tolerance column).", "",
              "| task | policy | statistic | ours | original | diff | tolerance | agree |", "|---|---|---|---|---|---|---|---|"]
    cells = result["cells"]
    for r in rows:
        c = cells[r["task"]][r["policy"]][r["metric"]]
        lines.append(f"| {r['task']} | {r['policy']} | {r['metric']} | {_pm(c['ours'])} | {_pm(c['original'])} | "
                     f"{r['diff']:+.2f} | {r['tolerance']:.2f} | {'yes' if r['agree'] else '**no**'} |")
    lines += ["", "## Bare step rate", "",
              "Uniform random actions after a reset, unwrapped envs, resets excluded; medians of "
              f"{len(next(iter(result['speed'].values()))['ours']['runs']) if result['speed'] else 0} alternating rounds.",
              "", "| task | ours steps/s (runs) | original steps/s (runs) | ours / original | reset, ours (ms) | "
              "reset, original (ms) |", "|---|---|---|---|---|---|"]
    for task, entry in result["speed"].items():
        runs = {side: ", ".join(f"{r['steps_per_s']:.0f}" for r in entry[side]["runs"]) for side in ("ours", "original")}
        lines.append(f"| {task} | {entry['ours']['steps_per_s_median']:.0f} ({runs['ours']}) | "
                     f"{entry['original']['steps_per_s_median']:.0f} ({runs['original']}) | {entry['ratio']:.1f} | "
                     f"{1000 * entry['ours']['reset_s_median']:.1f} | {1000 * entry['original']['reset_s_median']:.0f} |")
    return "\n".join(lines) + "\n"


def write_report(out: str | Path, result: Mapping[str, Any]) -> None:
    """``parity.json``, ``parity.csv``, ``speed.json`` and ``parity.md`` in ``out``."""
    out = Path(out)
    _write_json(out / "parity.json", result)
    _write_json(out / "speed.json", {"date": result["date"], "commit": result["commit"], "speed": result["speed"]})
    rows = cell_rows(result)
    with (out / "parity.csv").open("w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=list(rows[0]) if rows else ["task"])
        writer.writeheader()
        writer.writerows(rows)
    (out / "parity.md").write_text(markdown(result))


def main(argv: list[str] | None = None) -> int:
    """The command line; a bad argument is one line on stderr (exit 2)."""
    parser = argparse.ArgumentParser(prog="python -m capo_rl.benchmarks.peer.navigation_parity",
                                     description="Compare our navigation envs with Safety-Gymnasium 1.0's.")
    parser.add_argument("--out", required=True, help="the output directory")
    parser.add_argument("--tasks", default=",".join(TASKS), help="comma-separated, e.g. PointGoal1,CarGoal1 (default: all 18)")
    parser.add_argument("--episodes", type=int, default=50, help="per task and policy (>= 2)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--python", default=None, help="Safety-Gymnasium 1.0's python (default: $CAPO_RL_OMNISAFE_PYTHON)")
    parser.add_argument("--speed-tasks", default=",".join(SPEED_TASKS))
    parser.add_argument("--speed-steps", type=int, default=2000, help="random steps per round")
    parser.add_argument("--speed-repeats", type=int, default=3, help="alternating rounds (the median is reported)")
    args = parser.parse_args(argv)
    command = " ".join(["python -m capo_rl.benchmarks.peer.navigation_parity", *(sys.argv[1:] if argv is None else argv)])
    try:
        result = run_parity(args.out, parse_tasks(args.tasks), args.episodes, args.seed, args.python,
                            parse_tasks(args.speed_tasks), args.speed_steps, args.speed_repeats, command=command)
    except (ValueError, RuntimeError) as exc:
        parser.exit(2, f"error: {exc}\n")
    rows = cell_rows(result)
    print(f"{sum(r['agree'] for r in rows)} of {len(rows)} cells agree; "
          f"{sum(s['agree'] for s in result['spaces'].values())} of {len(result['spaces'])} tasks' spaces agree "
          f"({Path(args.out) / 'parity.md'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
