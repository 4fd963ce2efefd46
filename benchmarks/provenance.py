"""Where a sweep's numbers came from: the software versions, and the time spent over every invocation.

``capo-rl reproduce`` and ``capo-rl benchmark`` resume: one ``results.json`` may come from several
invocations (a killed driver, a rerun after installing a missing extra). Each invocation that reaches its
report appends one line to ``DIR/invocations.jsonl`` (its start time, wall time, versions);
:func:`time_summary` sums them, and adds the compute time of the work itself (each run's and scan's own
wall time, which a resumed run carries across invocations), so the report states both.

Examples:
    >>> import tempfile
    >>> out = Path(tempfile.mkdtemp())
    >>> _ = record_invocation(out, "capo-rl reproduce --preset quick", 780.0)
    >>> ledger = record_invocation(out, "capo-rl reproduce --preset quick", 18.0)
    >>> time_summary(ledger, [600.0, 150.0])
    {'invocations': 2, 'wall_time_s': 798.0, 'compute_time_s': 750.0}
    >>> sorted(versions())[:3]
    ['capo-rl', 'capo_rl_commit', 'gymnasium']
"""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from capo_rl.benchmarks.peer.env_server import package_versions

INVOCATIONS = "invocations.jsonl"
"""One JSON line per invocation that wrote its report into the sweep's directory."""
VERSIONED_PACKAGES = ("capo-rl", "torch", "torchrl", "tensordict", "mujoco", "gymnasium", "numpy", "numba", "onnxruntime")
"""The distributions whose versions every ``results.json`` records (with Python's and the source commit)."""
SOURCE_DIR = Path(__file__).resolve().parents[1]
"""The checkout (or installed tree) capo-rl runs from: its git commit, when it is one."""


def git_commit(path: Path = SOURCE_DIR) -> str | None:
    """The commit of the git checkout at ``path`` (``+dirty`` when tracked files differ), ``None`` outside one."""
    try:
        commit = subprocess.run(["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(path), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("+dirty" if dirty else "") if commit else None


def versions() -> dict[str, str | None]:
    """Python's and :data:`VERSIONED_PACKAGES`' versions (``None``: not installed) and ``capo_rl_commit``."""
    return {**package_versions(VERSIONED_PACKAGES), "capo_rl_commit": git_commit()}


def versions_text(found: dict[str, str | None]) -> str:
    """``found`` (:func:`versions`) as a report's sentence.

    >>> versions_text({"torch": "2.13.0", "capo_rl_commit": None})
    'Versions: torch 2.13.0, capo_rl_commit —.'
    """
    return "Versions: " + ", ".join(f"{k} {v or '—'}" for k, v in found.items()) + "."


def read_invocations(out: str | Path) -> list[dict[str, Any]]:
    """The ledger of ``out`` (empty when none); a line that is not JSON is a one-line ``ValueError`` naming the file."""
    path = Path(out) / INVOCATIONS
    if not path.exists():
        return []
    entries = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                entries.append(json.loads(line))
            except json.JSONDecodeError as err:
                raise ValueError(f"{path}: line {number} is not JSON ({err.msg}); remove that line to go on") from err
    return entries


def record_invocation(out: str | Path, command: str, wall_time_s: float) -> list[dict[str, Any]]:
    """Append this invocation to ``out``'s ledger; returns the whole ledger."""
    entries = read_invocations(out)
    entry = {"finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": command, "wall_time_s": wall_time_s,
             "versions": versions()}
    with (Path(out) / INVOCATIONS).open("a") as f:
        f.write(json.dumps(entry) + "\n")
    return [*entries, entry]


def time_summary(ledger: list[dict[str, Any]], work_times_s: Iterable[float | None]) -> dict[str, Any]:
    """Invocations, their summed wall time, and the summed compute time of the work (runs, scans) they produced."""
    return {"invocations": len(ledger), "wall_time_s": float(sum(e["wall_time_s"] for e in ledger)),
            "compute_time_s": float(sum(t for t in work_times_s if t is not None))}
