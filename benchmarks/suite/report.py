"""The benchmark's report, built from the run folders alone: ``<task>_curves.png``, ``results.md``, ``results.json``.

:func:`write_report` reads every finished run under ``DIR`` (``DIR/<algo>/<task>/s<seed>``, OmniSafe's as
``DIR/omnisafe_<algo>/...``, and those under any ``peer_from`` folder), so it can be rebuilt at any time
(``capo-rl benchmark --report-only --out DIR``) and picks up peer runs made in the background. A run
without ``summary.json`` is still in progress: it is listed, not counted. The numbers and their
definitions are :mod:`capo_rl.benchmarks.suite.results`'.

Examples:
    >>> import tempfile
    >>> from capo_rl.benchmarks.suite.layout import run_dir
    >>> out = Path(tempfile.mkdtemp())
    >>> for seed, ret in ((0, 10.0), (1, 20.0)):
    ...     folder = run_dir(out, "capo", "PendulumCost", seed); folder.mkdir(parents=True)
    ...     rows = [{"iteration": i, "frames": 100 * (i + 1), "return_mean": ret, "cost_mean": 5.0, "cost_limit": 20.0,
    ...              "wall_time_s": i + 1.0} for i in range(10)]
    ...     _ = (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\\n" for r in rows))
    ...     _ = (folder / "summary.json").write_text("{}")
    >>> results = write_report(out)
    >>> row, claims = results["tasks"]["PendulumCost"]["table"][0], results["claims"]["PendulumCost"]
    >>> row["label"], row["final_return"], row["steps_per_s"]["mean"], claims["capo_cost_le_limit"]["holds"]
    ('CAPO', {'mean': 15.0, 'std': 5.0, 'n': 2}, 100.0, True)
    >>> sorted(p.name for p in out.iterdir() if p.is_file())
    ['PendulumCost_curves.png', 'results.json', 'results.md']
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from capo_rl.benchmarks.claims import claims_table, fmt
from capo_rl.benchmarks.provenance import read_invocations, time_summary, versions, versions_text
from capo_rl.benchmarks.suite.curves import curves_figure
from capo_rl.benchmarks.suite.layout import BENCHMARK_FILE, OUR_LIBRARY, find_runs
from capo_rl.benchmarks.suite.results import FINAL_FRACTION, check_claims, read_run, table

RESULTS_MD = "results.md"
RESULTS_JSON = "results.json"
CURVES_PNG = "{task}_curves.png"
"""Per task, the learning-curve figure in ``DIR``."""
DEFINITIONS = {
    "final": f"mean over a run's metric rows whose frames exceed {1 - FINAL_FRACTION:g} x its total steps (the batches "
             f"of the last {FINAL_FRACTION:.0%} of training); rows with a null return / cost are skipped",
    "above_limit_fraction": "fraction of those rows whose episode cost (cost_mean) exceeds the run's cost limit",
    "over_seeds": "mean ± population std (ddof=0) over seeds",
    "within_spread": "ours >= peer within the seed spread when mean_ours + std_ours >= mean_peer - std_peer",
    "cost_le_limit": "mean over seeds of the final episode cost <= the cost limit",
    "steps_per_s": "total env steps / wall time of a run (mean over seeds); steps_per_s_ge_omnisafe compares the means",
    "peer_rows": "OmniSafe's rows are its logger's means over the last 50 episodes (possibly from earlier epochs), "
                 "ours over the episodes that ended in the row's batch",
}
"""What each number means, written into ``results.json`` and under each table of ``results.md``."""
COLUMNS = (("final_return", "final return"), ("final_cost", "final episode cost"),
           ("above_limit_fraction", f"last {FINAL_FRACTION:.0%} above limit"), ("steps_per_s", "steps/s"),
           ("wall_time_s", "wall time (s)"))
"""The table's number columns (each a mean ± std over seeds)."""


def read_benchmark(out: str | Path) -> dict[str, Any]:
    """``DIR/benchmark.json`` (what the runs were asked for), or ``{}`` for a folder of runs made otherwise."""
    path = Path(out) / BENCHMARK_FILE
    return json.loads(path.read_text()) if path.exists() else {}


def collect_runs(out: str | Path, peer_from: Sequence[str | Path] = ()) -> list[dict[str, Any]]:
    """Every run under ``out`` and every OmniSafe run under ``peer_from`` (a run in both is read once, from ``out``)."""
    limit = read_benchmark(out).get("cost_limit")
    paths = {(r.key, r.task, r.seed): r for folder in reversed(peer_from) for r in find_runs(folder, peers_only=True)}
    paths.update({(r.key, r.task, r.seed): r for r in find_runs(out)})
    return [read_run(run, limit) for run in paths.values()]


def build_results(out: str | Path, peer_from: Sequence[str | Path] = ()) -> dict[str, Any]:
    """What ``results.json`` holds: the benchmark's settings, per task its limit and table, the runs, the claims."""
    meta = read_benchmark(out)
    order = list(meta.get("tasks", {}))  # tasks in the order the benchmark named them, then any other by name
    runs = sorted(collect_runs(out, peer_from), key=lambda r: (
        order.index(r["task"]) if r["task"] in order else len(order), r["task"], r["key"], r["seed"]))
    finished = [r for r in runs if r["complete"]]
    tables = table(finished)
    limits = {task: meta.get("cost_limit", next((r["cost_limit"] for r in finished if r["task"] == task), None))
              for task in tables}
    tasks = {task: {"env_id": meta.get("tasks", {}).get(task), "cost_limit": limits[task], "table": rows}
             for task, rows in tables.items()}
    ours = [r for r in runs if r["library"] == OUR_LIBRARY]  # the peer's runs are not this sweep's invocations
    return {"benchmark": meta, "definitions": DEFINITIONS, "tasks": tasks, "claims": check_claims(tables, limits),
            "runs": runs, "in_progress": [r["run_dir"] for r in runs if not r["complete"]],
            "time": time_summary(read_invocations(out), [r.get("wall_time_s") for r in ours]),
            "versions": versions()}


def _library(row: dict[str, Any], runs: Sequence[dict[str, Any]], task: str | None = None) -> str:
    """The library column: its name, with the version a peer run recorded (``peer.json``), if any, and the
    original env it trained on when that was not ours (``native_env_id``, with Safety-Gymnasium's version)."""
    peer = next((r["peer"] for r in runs if r["key"] == row["key"] and r.get("peer")
                 and task in (None, r["task"])), None) or {}
    versions = peer.get("versions") or {}
    version = versions.get(row["library"].lower())
    text = f"{row['library']} {version}" if version else row["library"]
    if peer.get("native_env_id"):
        original = versions.get("safety-gymnasium")
        text += f" on the original `{peer['native_env_id']}`" + (f" (Safety-Gymnasium {original})" if original else "")
    return text


def markdown(results: dict[str, Any]) -> str:
    """``results.md``: per task the curves, the table, the definitions and the claims."""
    meta = results["benchmark"]
    lines = ["# Safe-RL benchmark" + (f": suite `{meta['suite']}`" if meta.get("suite") else ""), ""]
    if meta:
        lines += [f"{meta.get('steps')} env steps per run, {meta.get('seeds')} seed(s), preset `standard`, "
                  f"cost limit {meta.get('cost_limit')} on the undiscounted episode cost. Command: "
                  f"`{meta.get('command', '')}`", ""]
    t = results.get("time")
    if t:
        lines += [f"Compute time {t['compute_time_s']:.0f} s (capo-rl's runs) over {t['invocations']} invocation(s) of "
                  f"this benchmark, {t['wall_time_s']:.0f} s of wall time in all. " + versions_text(results["versions"]), ""]
    for task, info in results["tasks"].items():
        title = f"## {task}" + (f" (`{info['env_id']}`)" if info["env_id"] else "")
        lines += [title + f", cost limit {fmt(info['cost_limit'])}", "",
                  f"![{task} learning curves]({CURVES_PNG.format(task=task)})", "",
                  "| algorithm | library | seeds | " + " | ".join(h for _, h in COLUMNS) + " |",
                  "|---|---|---|" + "---|" * len(COLUMNS)]
        for row in info["table"]:
            cells = [row["label"], _library(row, results["runs"], task), str(len(row["seeds"])),
                     *(fmt(row[name]) for name, _ in COLUMNS)]
            lines.append("| " + " | ".join(cells) + " |")
        lines += ["", f"*Final*: {DEFINITIONS['final']}. *Above limit*: {DEFINITIONS['above_limit_fraction']}. "
                      f"Each cell: {DEFINITIONS['over_seeds']}. Steps/s: {DEFINITIONS['steps_per_s']}."
                      + (f" {DEFINITIONS['peer_rows']}." if any(r["library"] != OUR_LIBRARY for r in info["table"]) else ""),
                  ""]
        claims = results["claims"].get(task, {})
        if claims:
            spread_rule = any("return_ge" in name for name in claims)
            lines += ["Claims" + (f" (*within the seed spread*: {DEFINITIONS['within_spread']})" if spread_rule else "")
                      + ":", ""]
            lines += [*claims_table(claims), ""]
    if results["in_progress"]:
        lines += ["Runs in progress (not counted): " + ", ".join(f"`{p}`" for p in results["in_progress"]), ""]
    return "\n".join(lines)


def write_report(out: str | Path, peer_from: Sequence[str | Path] = ()) -> dict[str, Any]:
    """Write the figures, ``results.md`` and ``results.json`` into ``out``; returns the results."""
    out = Path(out)
    results = build_results(out, peer_from)
    finished = [r for r in results["runs"] if r["complete"]]
    for task, info in results["tasks"].items():
        curves_figure(finished, task, info["cost_limit"], out / CURVES_PNG.format(task=task))
    (out / RESULTS_JSON).write_text(json.dumps(results, indent=1) + "\n")
    (out / RESULTS_MD).write_text(markdown(results))
    return results
