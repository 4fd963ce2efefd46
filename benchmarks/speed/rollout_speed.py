"""Collection speed of the trainer with parallel rollouts: one env, ``SerialEnv`` and ``ParallelEnv`` of ``N``.

Trains ``--algo`` with ``--preset standard`` for ``--iterations`` updates of ``--steps`` env steps per
configuration (``num_envs=1``; ``num_envs=N``, serial; ``num_envs=N``, ``parallel_envs=true``) and reports,
from the runs' own rows, the collection rate (env steps per second of ``collect_time_s``) and the whole
iteration's rate, each as a multiple of the single env's. Writes ``rollout_speed.md`` and
``rollout_speed.json`` into ``--out``.

    python -m capo_rl.benchmarks.speed.rollout_speed --out runs/rollout_speed

Examples:
    >>> rows = [{"frames": 100, "collect_time_s": 0.5, "update_time_s": 0.5}, {"frames": 200, "collect_time_s": 0.5,
    ...          "update_time_s": 0.5}]
    >>> rates(rows, skip=1)
    {'collect_steps_per_s': 200.0, 'iteration_steps_per_s': 100.0}
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from capo_rl.algos.config import config_for
from capo_rl.algos.trainer import read_rows, train
from capo_rl.benchmarks.provenance import versions, versions_text

CONFIGS = (("1 env", 1, False), ("SerialEnv", None, False), ("ParallelEnv", None, True))
"""(label, num_envs (None: --envs), parallel_envs) of each measured configuration."""


def rates(rows: Sequence[dict[str, Any]], skip: int = 1) -> dict[str, float]:
    """Env steps per second of collection and of whole iterations over ``rows[skip:]`` (the first warms up)."""
    kept = rows[skip:]
    steps = kept[-1]["frames"] - (rows[skip - 1]["frames"] if skip else 0)
    collect = sum(r["collect_time_s"] for r in kept)
    update = sum(r["update_time_s"] for r in kept)
    return {"collect_steps_per_s": steps / collect, "iteration_steps_per_s": steps / (collect + update)}


def measure(out: Path, algo: str, env: str, envs: int, steps: int, iterations: int) -> list[dict[str, Any]]:
    """One short training run per :data:`CONFIGS` entry; their rates and speed-ups over the single env."""
    results = []
    for label, num_envs, parallel in CONFIGS:
        n = envs if num_envs is None else num_envs
        run = out / label.replace(" ", "_")
        cfg = config_for(algo, env, [f"iterations={iterations}", f"steps_per_iteration={steps}", f"num_envs={n}",
                                     f"parallel_envs={str(parallel).lower()}", f"out={run}", "overwrite=true"],
                         preset="standard")
        train(cfg)
        results.append({"config": label, "num_envs": n, "parallel_envs": parallel, **rates(read_rows(run))})
    base = results[0]
    for r in results:
        r["collect_speedup"] = r["collect_steps_per_s"] / base["collect_steps_per_s"]
        r["iteration_speedup"] = r["iteration_steps_per_s"] / base["iteration_steps_per_s"]
    return results


def markdown(results: list[dict[str, Any]], algo: str, env: str, steps: int, iterations: int) -> str:
    lines = [f"# Rollout speed: `{algo}` on `{env}`, preset standard", "",
             f"{iterations} updates of {steps} env steps per configuration; the first update is a warm-up and is "
             "not counted. " + versions_text(versions()), "",
             "| configuration | envs | collection (steps/s) | x | whole iteration (steps/s) | x |", "|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['config']} | {r['num_envs']} | {r['collect_steps_per_s']:.0f} | {r['collect_speedup']:.2f} | "
                     f"{r['iteration_steps_per_s']:.0f} | {r['iteration_speedup']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m capo_rl.benchmarks.speed.rollout_speed",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="output folder (its runs are overwritten)")
    parser.add_argument("--algo", default="cpo")
    parser.add_argument("--env", default="capo_rl/SafetyHalfCheetahVelocity-v1")
    parser.add_argument("--envs", type=int, default=2, help="N, the envs of the serial and parallel configurations")
    parser.add_argument("--steps", type=int, default=10000, help="env steps per update")
    parser.add_argument("--iterations", type=int, default=3, help="updates per configuration (the first is a warm-up)")
    args = parser.parse_args(argv)
    if args.envs < 2 or args.iterations < 2 or args.steps < 1:
        parser.error(f"--envs={args.envs} must be >= 2, --iterations={args.iterations} >= 2, --steps={args.steps} >= 1")
    out = Path(args.out)
    results = measure(out, args.algo, args.env, args.envs, args.steps, args.iterations)
    (out / "rollout_speed.json").write_text(json.dumps({"results": results, "versions": versions()}, indent=2) + "\n")
    text = markdown(results, args.algo, args.env, args.steps, args.iterations)
    (out / "rollout_speed.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
