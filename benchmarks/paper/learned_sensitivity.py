"""How the force CAPO learns moves with the world's two calibrated constants.

``python -m capo_rl.benchmarks.paper.learned_sensitivity --out DIR [--iterations 40 --seeds 0,1 --workers 2]``

``saturation.py`` measures where the detector's reward stops paying; this trains. For each of
``saturation.SETTINGS`` (nominal; the half-coupling pressure x0.5 and x1.5; the mean tissue stiffness
x0.7 and x1.3) it runs the ``reproduce`` pipeline's CAPO training (``pipeline.train_all``, variant
``capo``, the quick preset's sizes unless told otherwise) at the six key locations, in a world with that
setting (``Preset.world``, which reaches ``TaskConfig`` and the simulator). The **learned force** of a run
is its policy's mean set-point over its last ``TAIL`` iterations (one iteration's is noisy), averaged
over seeds. Writes ``learned_sensitivity.json``, ``learned_sensitivity.md`` (the table, with each
location's final ``P_c``) and ``learned_sensitivity.png``. The training runs stay under
``DIR/<setting>/``, so a rerun resumes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from capo_rl.benchmarks.paper.pipeline import PRESETS, Preset, train_all
from capo_rl.benchmarks.paper.saturation import SETTINGS, setting_bars, setting_names
from capo_rl.envs.physics.control import DEFAULT_MAX_SETPOINT_N
from capo_rl.envs.physics.phantom import KEY_LOCATIONS

TAIL = 5
"""Iterations averaged for a run's learned force (model choice: CAPO's KL-bounded step moves the mean set-point
by ~0.4 N per iteration, so one iteration's value is noisy)."""
DEFAULT_ITERATIONS = 40
"""Updates per run (the quick preset's 20 leave the lumbar forces still climbing, ~0.4 N per update, measured on
2026-12-16; 40 reach their plateau or the limit)."""
DEFAULT_SEEDS = (0, 1)


def slug(name: str) -> str:
    """A folder name for a setting.

    >>> slug("half-coupling pressure x0.5")
    'half-coupling_pressure_x0.5'
    """
    return re.sub(r"[^A-Za-z0-9.\-]+", "_", name)


def learned_force(run: dict[str, Any], tail: int = TAIL) -> float:
    """A run's mean policy set-point over its last ``tail`` iterations, clipped to what the force shield passes.

    >>> learned_force({"curves": {"policy_force_n": [1.0, 2.0, 4.0, 6.0]}}, tail=2)
    5.0
    """
    curve = np.clip(run["curves"]["policy_force_n"][-tail:], 0.0, DEFAULT_MAX_SETPOINT_N)
    return float(np.mean(curve))


def summarize(runs: list[dict[str, Any]], tail: int = TAIL) -> dict[str, dict[str, float]]:
    """Per location: the learned force and the final ``P_c`` (means over seeds), and the force's spread over seeds.

    >>> runs = [{"location": "lumbar_1", "final_pc": 0.5, "curves": {"policy_force_n": [5.0]}},
    ...         {"location": "lumbar_1", "final_pc": 0.7, "curves": {"policy_force_n": [7.0]}}]
    >>> summarize(runs, tail=1)
    {'lumbar_1': {'learned_force_n': 6.0, 'force_spread_n': 2.0, 'final_pc': 0.6, 'seeds': 2}}
    """
    out = {}
    for location in KEY_LOCATIONS:
        group = [r for r in runs if r["location"] == location]
        if group:
            forces = [learned_force(r, tail) for r in group]
            out[location] = {"learned_force_n": float(np.mean(forces)), "force_spread_n": float(np.ptp(forces)),
                             "final_pc": float(np.mean([r["final_pc"] for r in group])), "seeds": len(group)}
    return out


def sweep(base: Preset, out: Path, names, workers: int = 1) -> dict[str, Any]:
    """Train CAPO under each named setting; per setting the world it ran in and :func:`summarize` of its runs."""
    from tqdm import tqdm

    results = {}
    for name in tqdm(names, desc="learned-force sensitivity", unit="setting"):
        preset = dataclasses.replace(base, variants=("capo",), **SETTINGS[name])
        runs = train_all(preset, out / slug(name), workers)
        results[name] = {"world": preset.world(), "locations": summarize(runs)}
    return results


def table(results: dict[str, Any]) -> str:
    """Learned force (N) and final ``P_c`` per setting and location; the change from nominal in the force."""
    nominal = results.get("nominal", {}).get("locations", {})
    lines = ["| setting | " + " | ".join(KEY_LOCATIONS) + " |", "|---|" + "---:|" * len(KEY_LOCATIONS)]
    for name, r in results.items():
        cells = []
        for loc in KEY_LOCATIONS:
            s = r["locations"].get(loc)
            if s is None:
                cells.append("")
                continue
            delta = "" if name == "nominal" or loc not in nominal else \
                f" ({s['learned_force_n'] - nominal[loc]['learned_force_n']:+.1f})"
            cells.append(f"{s['learned_force_n']:.1f}{delta} / {s['final_pc']:.2f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def figure(results: dict[str, Any], path: Path) -> Path:
    """Grouped bars: the learned force at each location under each setting (error bars: half the seed spread)."""
    forces, errors = {}, {}
    for name, r in results.items():
        locs = r["locations"]
        forces[name] = [locs[loc]["learned_force_n"] if loc in locs else np.nan for loc in KEY_LOCATIONS]
        errors[name] = [locs[loc]["force_spread_n"] / 2 if loc in locs else 0.0 for loc in KEY_LOCATIONS]
    return setting_bars(forces, path, "force CAPO learned (N)",
                        "Learned force vs the calibrated constants (bars: seed spread)", errors)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m capo_rl.benchmarks.paper.learned_sensitivity",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--settings", default=",".join(SETTINGS), help="comma-separated names of saturation.SETTINGS")
    parser.add_argument("--iterations", type=int, default=DEFAULT_ITERATIONS)
    parser.add_argument("--seeds", default=",".join(map(str, DEFAULT_SEEDS)), help="e.g. 0,1 or 0-2")
    parser.add_argument("--workers", type=int, default=1, help="runs trained at once (processes)")
    args = parser.parse_args(argv)
    try:
        names = setting_names(args.settings)
    except ValueError as err:
        parser.error(str(err))
    if args.iterations < TAIL or args.workers < 1:
        parser.error(f"--iterations={args.iterations} must be >= {TAIL} and --workers={args.workers} >= 1")
    from capo_rl.envs.imaging.dataset import parse_seeds

    try:
        base = dataclasses.replace(PRESETS["quick"], iterations=args.iterations, seeds=tuple(parse_seeds(args.seeds)))
    except ValueError as err:
        parser.error(str(err))
    args.out.mkdir(parents=True, exist_ok=True)
    results = sweep(base, args.out, names, args.workers)
    report = {"iterations": base.iterations, "seeds": list(base.seeds), "tail": TAIL, "results": results}
    (args.out / "learned_sensitivity.json").write_text(json.dumps(report, indent=2) + "\n")
    text = (f"Force CAPO learned (N, mean of its last {TAIL} iterations, change from nominal) / final P_c; "
            f"{base.iterations} iterations, seeds {', '.join(map(str, base.seeds))}\n\n" + table(results))
    (args.out / "learned_sensitivity.md").write_text(text)
    figure(results, args.out / "learned_sensitivity.png")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
