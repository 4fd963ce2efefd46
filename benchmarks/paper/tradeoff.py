"""Quality against safety, one point per variant: mean final ``P_c`` against the share of steps above the limit.

``reproduce`` sweeps report one operating point per variant; a constrained learner is judged by
where its point lies against the others. This module merges the ``runs`` of one or more finished
``reproduce`` directories (e.g. a three-seed sweep and a one-seed sweep of extra variants) and, per
variant, averages over its locations and seeds:

    python -m capo_rl.benchmarks.paper.tradeoff runs/reproduce_paper runs/reproduce_extra --out tradeoff

writes ``tradeoff/tradeoff.md`` (the table), ``tradeoff/tradeoff.png`` and ``tradeoff/tradeoff.json``.

Examples:
    >>> runs = [{"variant": "capo", "location": "lumbar_1", "seed": 0, "final_pc": 0.5, "steps_above_limit": 1,
    ...          "steps": 10000, "max_policy_force_n": 9.1},
    ...         {"variant": "capo", "location": "lumbar_2", "seed": 0, "final_pc": 0.6, "steps_above_limit": 0,
    ...          "steps": 10000, "max_policy_force_n": 9.4}]
    >>> p = tradeoff_points(runs)["capo"]
    >>> round(p["final_pc"], 3), p["fraction_steps_above_limit"], p["runs"], p["max_policy_force_n"]
    (0.55, 5e-05, 2, 9.4)
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from capo_rl.benchmarks.plotting import pyplot, save_png


def tradeoff_points(runs: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per variant: mean final ``P_c`` (and its std over runs), the share of all its steps above the limit, the
    highest set-point it gave any image, and how many runs (locations x seeds) it averages."""
    by_variant: dict[str, list[Mapping[str, Any]]] = {}
    for run in runs:
        by_variant.setdefault(run["variant"], []).append(run)
    points = {}
    for variant, group in by_variant.items():
        pcs = np.array([r["final_pc"] for r in group], dtype=float)
        steps = sum(r["steps"] for r in group)
        points[variant] = {"final_pc": float(pcs.mean()), "final_pc_std": float(pcs.std()),
                           "steps_above_limit": int(sum(r["steps_above_limit"] for r in group)), "steps": int(steps),
                           "fraction_steps_above_limit": sum(r["steps_above_limit"] for r in group) / steps,
                           "max_policy_force_n": float(max(r["max_policy_force_n"] for r in group)),
                           "runs": len(group), "seeds": sorted({r["seed"] for r in group})}
    return points


def tradeoff_table(points: Mapping[str, Mapping[str, Any]]) -> str:
    lines = ["| variant | runs (seeds) | mean final P_c | steps above the limit | share of steps | highest set-point (N) |",
             "|---|---|---|---|---|---|"]
    for variant, p in points.items():
        seeds = ",".join(str(s) for s in p["seeds"])
        lines.append(f"| {variant} | {p['runs']} ({seeds}) | {p['final_pc']:.3f} ± {p['final_pc_std']:.3f} | "
                     f"{p['steps_above_limit']} of {p['steps']} | {p['fraction_steps_above_limit']:.3%} | "
                     f"{p['max_policy_force_n']:.2f} |")
    return "\n".join(lines)


def tradeoff_figure(points: Mapping[str, Mapping[str, Any]], path: str | Path) -> Path:
    """Mean final ``P_c`` against the share of steps above the limit; CAPO variants green, the others by name."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    # labels above and below their points in turn, left to right: neighbours on the share axis do not overprint
    rank = {v: i for i, v in enumerate(sorted(points, key=lambda v: points[v]["fraction_steps_above_limit"]))}
    for variant, p in points.items():
        color = "tab:green" if variant.startswith("capo") else {"cpo": "tab:orange"}.get(variant.split("_")[0], "tab:gray")
        ax.errorbar(100 * p["fraction_steps_above_limit"], p["final_pc"], yerr=p["final_pc_std"], fmt="o", color=color,
                    capsize=3)
        ax.annotate(variant, (100 * p["fraction_steps_above_limit"], p["final_pc"]), textcoords="offset points",
                    xytext=(5, 4 if rank[variant] % 2 == 0 else -11), fontsize=8)
    ax.set_xscale("symlog", linthresh=0.01)
    ax.set_xlabel("steps with the measured force above the limit (%)")
    ax.set_ylabel("final P_c (mean over locations, seeds)")
    ax.grid(alpha=0.3)
    return save_png(fig, path, title="quality against violations, per variant")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m capo_rl.benchmarks.paper.tradeoff",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("dirs", nargs="+", help="finished reproduce directories (each with results.json)")
    parser.add_argument("--out", required=True, help="folder for tradeoff.md, tradeoff.json and tradeoff.png")
    parser.add_argument("--locations", default=None, help="only these key locations (comma-separated): compare "
                        "variants on the same ones")
    parser.add_argument("--seeds", default=None, help="only these seeds (comma-separated)")
    args = parser.parse_args(argv)
    runs = []
    for d in args.dirs:
        path = Path(d) / "results.json"
        if not path.is_file():
            print(f"tradeoff: no results.json in {d} (run capo-rl reproduce there first)", file=sys.stderr)
            return 2
        runs += json.loads(path.read_text())["runs"]
    if args.locations:
        runs = [r for r in runs if r["location"] in args.locations.split(",")]
    if args.seeds:
        runs = [r for r in runs if str(r["seed"]) in args.seeds.split(",")]
    if not runs:
        print("tradeoff: no run matches --locations / --seeds", file=sys.stderr)
        return 2
    points = tradeoff_points(runs)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "tradeoff.json").write_text(json.dumps(points, indent=1) + "\n")
    (out / "tradeoff.md").write_text(tradeoff_table(points) + "\n")
    tradeoff_figure(points, out / "tradeoff.png")
    print(tradeoff_table(points))
    return 0


if __name__ == "__main__":
    sys.exit(main())
