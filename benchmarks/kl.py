"""The measured KL of every update, per algorithm: a Markdown table and a histogram against the bound delta.

CAPO, TRPO and CPO bound each update's mean KL from the batch's policy by ``delta``. Each of their
metric rows carries the KL measured after the accepted step (``algo/kl``). This benchmark reads run
directories (``metrics.jsonl``), groups them by a label (the run's ``algo`` by default), and reports
how the KL of the updates is distributed and how many exceeded ``delta``.

    python -m capo_rl.benchmarks.kl runs/capo_* runs/cpo_* runs/trpo_* --out kl_report

writes ``kl_report/kl.md`` (the table), ``kl_report/kl_histogram.png`` and ``kl_report/kl.json``.

Examples:
    >>> s = kl_summary([0.01, 0.05, 0.049, 0.0], delta=0.05)
    >>> s["updates"], s["above_delta"], round(s["max"], 3)
    (4, 0, 0.05)
    >>> kl_summary([0.06], delta=0.05)["above_delta"]
    1
    >>> print(kl_table({"capo": s}, delta=0.05).splitlines()[2])
    | capo | 4 | 0.0273 | 0.0295 | 0.0499 | 0.05 | 0 |
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from capo_rl.algos.trainer import read_rows
from capo_rl.benchmarks.plotting import pyplot, save_png

KL_KEY = "algo/kl"
"""The metric-row entry with the update's measured mean KL (CAPO, TRPO, CPO)."""
KL_RTOL = 1e-4
"""An update counts as above ``delta`` when its KL exceeds ``delta * (1 + KL_RTOL)``: the float32 rounding
of a KL that equals delta exactly (CAPO's safeguard accepts the same slack, ``objectives.capo.KL_RTOL``)."""


def kl_summary(values: Iterable[float], delta: float) -> dict[str, Any]:
    """Count, mean, median, 95th percentile and max of the KLs, and how many exceed ``delta``."""
    kl = np.asarray(list(values), dtype=float)
    if kl.size == 0:
        return {"updates": 0, "mean": None, "p50": None, "p95": None, "max": None, "above_delta": 0}
    return {"updates": int(kl.size), "mean": float(kl.mean()), "p50": float(np.median(kl)),
            "p95": float(np.percentile(kl, 95)), "max": float(kl.max()),
            "above_delta": int((kl > delta * (1.0 + KL_RTOL)).sum())}


def kl_table(summaries: Mapping[str, Mapping[str, Any]], delta: float) -> str:
    """The summaries as a Markdown table, one row per label."""
    def cell(v: Any) -> str:
        return "-" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v))

    lines = [f"| algorithm | updates | mean KL | median | 95th pct | max | updates with KL > delta = {delta:g} |",
             "|---|---|---|---|---|---|---|"]
    for label, s in summaries.items():
        lines.append(f"| {label} | {s['updates']} | " + " | ".join(cell(s[k]) for k in ("mean", "p50", "p95", "max"))
                     + f" | {s['above_delta']} |")
    return "\n".join(lines)


def kl_histogram(groups: Mapping[str, Sequence[float]], delta: float, path: str | Path, title: str = "") -> Path:
    """One histogram panel per label, the KL bound drawn; returns the PNG's path."""
    plt = pyplot()
    labels = [k for k, v in groups.items() if len(v)]
    fig, axes = plt.subplots(1, max(len(labels), 1), figsize=(3.2 * max(len(labels), 1), 2.8), squeeze=False)
    top = max([delta, *(max(groups[k]) for k in labels)]) * 1.05
    bins = np.linspace(0.0, top, 40)
    for ax, label in zip(axes[0], labels, strict=False):
        ax.hist(groups[label], bins=bins, color="tab:blue")
        ax.axvline(delta, color="tab:red", linestyle="--", label=f"delta = {delta:g}")
        ax.set_title(f"{label} ({len(groups[label])} updates)", fontsize=9)
        ax.set_xlabel("measured KL of the update")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("updates")
    return save_png(fig, path, title=title)


LABELS = ("algo", "name")
"""How runs are grouped: by their config's ``algo``, or by the run directory's name."""


def kl_of_runs(run_dirs: Iterable[str | Path], label_by: str = "algo") -> dict[str, list[float]]:
    """``label -> the KL of every update`` over the run directories (runs without ``algo/kl`` are skipped)."""
    if label_by not in LABELS:
        raise ValueError(f"label_by={label_by!r} is not one of {LABELS}")
    groups: dict[str, list[float]] = {}
    for run in run_dirs:
        run = Path(run)
        algo = json.loads((run / "config.json").read_text())["algo"] if label_by == "algo" else run.name
        values = [float(r[KL_KEY]) for r in read_rows(run) if KL_KEY in r]
        if values:
            groups.setdefault(algo, []).extend(values)
    return groups


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m capo_rl.benchmarks.kl", description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="run directories (each with config.json and metrics.jsonl)")
    parser.add_argument("--delta", type=float, default=0.05, help="the KL bound the runs used (default 0.05)")
    parser.add_argument("--out", required=True, help="folder for kl.md, kl.json and kl_histogram.png")
    parser.add_argument("--label-by", choices=LABELS, default="algo", help="group runs by algo or by directory name")
    args = parser.parse_args(argv)
    missing = [r for r in args.runs if not (Path(r) / "config.json").is_file()]
    if missing:
        print(f"kl: not a run directory (no config.json): {missing[0]}", file=sys.stderr)
        return 2
    groups = kl_of_runs(args.runs, args.label_by)
    summaries = {label: kl_summary(values, args.delta) for label, values in groups.items()}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "kl.json").write_text(json.dumps({"delta": args.delta, "summaries": summaries, "kl": groups}, indent=1) + "\n")
    (out / "kl.md").write_text(kl_table(summaries, args.delta) + "\n")
    kl_histogram(groups, args.delta, out / "kl_histogram.png", title="measured KL per update")
    print(kl_table(summaries, args.delta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
