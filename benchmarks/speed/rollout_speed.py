"""Training speed against the simulator's limit: the bare ``env.step`` rate, a naive loop's, and the trainer's.

For each task of ``--tasks`` (:data:`TASKS`), in one run: the bare Gymnasium ``env.step`` loop (seeded random
actions, a reset at each episode end), the naive loop (the same with a 64x64 tanh MLP called on every step, as a
hand-written script would), torchrl's collector (``vector_envs=false``, one env), and the trainer with
:class:`~capo_rl.algos.vector_collector.VectorCollector` for each ``N`` of ``--envs``. The trainer rows train
``--iterations`` updates (the first is a warm-up and is not counted) and report, from the runs' own rows, the
collection rate (env steps per second of ``collect_time_s``) and the whole iteration's (collection + update),
each also as a fraction of the bare rate. A batch holds ``max(--steps, N T)`` steps, so that each env ends an
episode in it (the trainer requires it). Writes ``rollout_speed.md``, ``rollout_speed.json`` and
``rollout_speed.png`` into ``--out``.

    python -m capo_rl.benchmarks.speed.rollout_speed --out runs/rollout_speed

Examples:
    >>> rows = [{"frames": 100, "collect_time_s": 0.5, "update_time_s": 0.5}, {"frames": 200, "collect_time_s": 0.5,
    ...          "update_time_s": 0.5}]
    >>> rates(rows, skip=1)
    {'collect_steps_per_s': 200.0, 'iteration_steps_per_s': 100.0}
    >>> batch_steps(10000, 8, 1000), batch_steps(10000, 32, 1000)
    (10000, 32000)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from capo_rl.algos.config import config_for
from capo_rl.algos.env_factory import prepare_gym_env
from capo_rl.algos.trainer import read_rows, train
from capo_rl.benchmarks.plotting import pyplot, save_png
from capo_rl.benchmarks.provenance import versions, versions_text
from capo_rl.benchmarks.workers import RUN_THREADS


@dataclass(frozen=True)
class SpeedTask:
    """One measured task: its Gymnasium id, the algorithm and preset the trainer rows use, their overrides, the
    default steps per batch and the observation the naive loop's MLP reads."""

    env: str
    algo: str
    preset: str
    steps: int
    overrides: tuple[str, ...] = ()
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    observation_key: str = "observation"
    quick_preset_row: bool = False
    """Also time the training run ``capo-rl reproduce --preset quick`` makes here (CAPO at lumbar_2)."""


TASKS: Mapping[str, SpeedTask] = {
    # the reference: CPO at OmniSafe's settings (standard preset), batches of 10000 steps
    "HalfCheetah": SpeedTask("capo_rl/SafetyHalfCheetahVelocity-v1", "cpo", "standard", 10000),
    # the paper's task, image state, the detector's reward scored per batch (the quick preset's reward path:
    # scorer "deferred" in the env, BatchDetectorReward on the batch); fixed-size batches with GAE critics,
    # the standard preset's learner on the image
    "ultrasound": SpeedTask("capo_rl/SpineKeyLocation-v0", "capo", "standard", 400,
                            ("observation_key=image", "batch_reward=capo_rl.envs.torchrl_env:BatchDetectorReward",
                             "normalize_observations=false"),
                            {"location": "lumbar_2", "scorer": "deferred"}, "image", quick_preset_row=True),
}
"""The tasks ``--tasks`` chooses from."""
DEFAULT_ENVS = (1, 2, 4, 8, 16, 32)
"""``N`` of the trainer rows."""


def rates(rows: Sequence[dict[str, Any]], skip: int = 1) -> dict[str, float]:
    """Env steps per second of collection and of whole iterations over ``rows[skip:]`` (the first warms up)."""
    kept = rows[skip:]
    steps = kept[-1]["frames"] - (rows[skip - 1]["frames"] if skip else 0)
    collect = sum(r["collect_time_s"] for r in kept)
    update = sum(r["update_time_s"] for r in kept)
    return {"collect_steps_per_s": steps / collect, "iteration_steps_per_s": steps / (collect + update)}


def batch_steps(steps: int, num_envs: int, horizon: int) -> int:
    """Steps per batch: ``steps``, raised to ``num_envs * horizon`` so that every env ends an episode in it."""
    return max(steps, num_envs * horizon)


def loop_rate(task: SpeedTask, steps: int, with_policy: bool, seed: int = 0) -> float:
    """Steps per second of a plain Gymnasium loop over ``task``'s env; ``with_policy``: a 64x64 tanh MLP (one
    torch call per step, no gradient) picks each action from the observation, else seeded random actions."""
    env, _ = prepare_gym_env(task.env, env_kwargs=task.env_kwargs)
    obs, _ = env.reset(seed=seed)
    space = env.action_space
    rng = np.random.default_rng(seed)
    actions = rng.uniform(space.low, space.high, size=(steps, *space.shape)).astype(np.float32)
    first = obs[task.observation_key] if isinstance(obs, dict) else obs
    net = torch.nn.Sequential(torch.nn.Flatten(0), torch.nn.Linear(int(np.prod(first.shape)), 64), torch.nn.Tanh(),
                              torch.nn.Linear(64, 64), torch.nn.Tanh(), torch.nn.Linear(64, space.shape[0]))
    start = time.perf_counter()
    with torch.no_grad():
        for t in range(steps):
            if with_policy:
                x = obs[task.observation_key] if isinstance(obs, dict) else obs
                action = net(torch.from_numpy(x)).numpy().clip(space.low, space.high)
            else:
                action = actions[t]
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                obs, _ = env.reset()
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def trainer_rate(task: SpeedTask, out: Path, num_envs: int, steps: int, iterations: int, vector: bool) -> dict[str, Any]:
    """One short training run of ``task`` with ``num_envs`` envs; its rates (:func:`rates`)."""
    _, horizon = prepare_gym_env(task.env, env_kwargs=task.env_kwargs)
    batch = batch_steps(steps, num_envs, horizon)
    cfg = config_for(task.algo, task.env, [f"iterations={iterations}", f"steps_per_iteration={batch}",
                                           f"num_envs={num_envs}", f"vector_envs={str(vector).lower()}",
                                           f"out={out}", "overwrite=true", "loggers=csv", *task.overrides],
                     preset=task.preset)
    cfg = dataclasses.replace(cfg, env_kwargs=dict(task.env_kwargs))
    train(cfg)
    return {"num_envs": num_envs, "steps_per_iteration": batch, **rates(read_rows(out))}


def quick_preset_rate(out: Path, iterations: int) -> dict[str, Any]:
    """The rates of the main job's own training run: ``capo-rl reproduce --preset quick``'s CAPO at lumbar_2 (whole
    episodes, ``I = 5`` of 20 frames from a reset, torchrl's collector over the TorchRL env, the batch's detector
    reward), for ``iterations`` updates."""
    from capo_rl.benchmarks.paper.pipeline import PRESETS, VARIANTS, run_config

    preset = dataclasses.replace(PRESETS["quick"], iterations=iterations)
    cfg = dataclasses.replace(run_config(preset, VARIANTS[0], "lumbar_2", 0, out), resume=False, overwrite=True)
    train(cfg)
    return {"num_envs": 1, "steps_per_iteration": cfg.trajectories_per_iteration * 20,
            **rates(read_rows(cfg.out))}


def measure(out: Path, task_names: Sequence[str], envs: Sequence[int], steps: int | None, iterations: int,
            loop_steps: int) -> dict[str, Any]:
    """Every row of every task (see the module docstring)."""
    results: dict[str, Any] = {}
    for name in task_names:
        task = TASKS[name]
        n_steps = task.steps if steps is None else steps
        bare = loop_rate(task, loop_steps, with_policy=False)
        naive = loop_rate(task, loop_steps, with_policy=True)
        rows = [{"collector": "torchrl", **trainer_rate(task, out / name / "torchrl_1", 1, n_steps, iterations, False)}]
        if task.quick_preset_row:
            rows.insert(0, {"collector": "torchrl, quick preset", **quick_preset_rate(out / name / "quick", iterations)})
        for n in envs:
            rows.append({"collector": "vector", **trainer_rate(task, out / name / f"vector_{n}", n, n_steps, iterations, True)})
        for r in rows:
            r["collect_vs_bare"] = r["collect_steps_per_s"] / bare
            r["iteration_vs_bare"] = r["iteration_steps_per_s"] / bare
        results[name] = {"env": task.env, "algo": task.algo, "preset": task.preset, "bare_steps_per_s": bare,
                         "naive_steps_per_s": naive, "rows": rows}
    return results


def markdown(results: Mapping[str, Any], iterations: int) -> str:
    lines = ["# Training speed against the simulator's limit", "",
             f"{iterations} updates per row, the first a warm-up and not counted; {torch.get_num_threads()} torch "
             "threads. " + versions_text(versions()), ""]
    for name, r in results.items():
        lines += [f"## {name}: `{r['algo']}`, preset {r['preset']}, `{r['env']}`", "",
                  f"- bare `env.step` loop: **{r['bare_steps_per_s']:.0f}** steps/s",
                  f"- naive loop (64x64 tanh MLP per step): {r['naive_steps_per_s']:.0f} steps/s "
                  f"({r['naive_steps_per_s'] / r['bare_steps_per_s']:.2f} x bare)", "",
                  "| collector | N | steps per batch | collection (steps/s) | / bare | whole iteration (steps/s) | / bare |",
                  "|---|---:|---:|---:|---:|---:|---:|"]
        for row in r["rows"]:
            lines.append(f"| {row['collector']} | {row['num_envs']} | {row['steps_per_iteration']} | "
                         f"{row['collect_steps_per_s']:.0f} | {row['collect_vs_bare']:.2f} | "
                         f"{row['iteration_steps_per_s']:.0f} | {row['iteration_vs_bare']:.2f} |")
        lines.append("")
    return "\n".join(lines)


def plot(results: Mapping[str, Any], path: Path) -> Path:
    """Collection and whole-iteration rates against ``N`` (log-log), the bare and naive loops as lines."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(results), figsize=(5.5 * len(results), 4), squeeze=False)
    for ax, (name, r) in zip(axes[0], results.items(), strict=True):
        vector = [row for row in r["rows"] if row["collector"] == "vector"]
        ns = [row["num_envs"] for row in vector]
        ax.plot(ns, [row["collect_steps_per_s"] for row in vector], "o-", label="collection (VectorCollector)")
        ax.plot(ns, [row["iteration_steps_per_s"] for row in vector], "s-", label="whole iteration")
        torchrl = next(row for row in r["rows"] if row["collector"] == "torchrl")
        ax.plot([1], [torchrl["iteration_steps_per_s"]], "kx", markersize=9, label="whole iteration, torchrl collector")
        ax.axhline(r["bare_steps_per_s"], color="tab:red", linestyle="--", label="bare env.step")
        ax.axhline(r["naive_steps_per_s"], color="tab:gray", linestyle=":", label="naive loop with an MLP")
        ax.set(xscale="log", yscale="log", xlabel="envs N in one process", ylabel="env steps / s", title=name)
        ax.set_xticks(ns, [str(n) for n in ns])
        ax.legend(fontsize=7)
    return save_png(fig, path, "Training speed against the simulator")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m capo_rl.benchmarks.speed.rollout_speed",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="output folder (its runs are overwritten)")
    parser.add_argument("--tasks", default=",".join(TASKS), help=f"comma-separated, of {list(TASKS)}")
    parser.add_argument("--envs", default=",".join(map(str, DEFAULT_ENVS)), help="comma-separated N of the trainer rows")
    parser.add_argument("--steps", type=int, default=None, help="env steps per update (default: the task's)")
    parser.add_argument("--iterations", type=int, default=3, help="updates per row (the first is a warm-up)")
    parser.add_argument("--loop-steps", type=int, default=3000, help="steps of the bare and naive loops")
    parser.add_argument("--threads", type=int, default=RUN_THREADS,
                        help=f"torch threads (default {RUN_THREADS}, as every run of a sweep trains)")
    args = parser.parse_args(argv)
    tasks = [t for t in args.tasks.split(",") if t]
    unknown = [t for t in tasks if t not in TASKS]
    if unknown or not tasks:
        parser.error(f"--tasks={args.tasks!r}: each must be one of {list(TASKS)}")
    try:
        envs = [int(n) for n in args.envs.split(",") if n]
    except ValueError:
        parser.error(f"--envs={args.envs!r} must be comma-separated integers >= 1")
    if (not envs or min(envs) < 1 or args.iterations < 2 or (args.steps is not None and args.steps < 1)
            or args.loop_steps < 1 or args.threads < 1):
        parser.error(f"--envs={args.envs} must be integers >= 1, --iterations={args.iterations} >= 2, "
                     f"--steps={args.steps} >= 1, --loop-steps={args.loop_steps} >= 1, --threads={args.threads} >= 1")
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    results = measure(out, tasks, envs, args.steps, args.iterations, args.loop_steps)
    out.mkdir(parents=True, exist_ok=True)
    (out / "rollout_speed.json").write_text(json.dumps({"results": results, "versions": versions()}, indent=2) + "\n")
    text = markdown(results, args.iterations)
    (out / "rollout_speed.md").write_text(text)
    plot(results, out / "rollout_speed.png")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
