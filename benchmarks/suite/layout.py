"""Where ``capo-rl benchmark`` keeps its runs: ``DIR/<algo>/<task>/s<seed>``, peers as ``DIR/omnisafe_<algo>/...``.

The runner writes this layout and the report reads it back, so a report can be built from any
directory that holds it, runs made elsewhere (OmniSafe's, in the background) included.

Examples:
    >>> run_dir("out", peer_key("cpo"), "Hopper", 2).as_posix(), parse_key("omnisafe_ppo_lag")
    ('out/omnisafe_cpo/Hopper/s2', ('OmniSafe', 'ppo_lag'))
    >>> label("omnisafe_cpo"), label("ppo_lag"), parse_key("capo")
    ('OmniSafe CPO', 'PPO-Lag', ('capo-rl', 'capo'))
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

PEER_PREFIX = "omnisafe_"
"""Run folders of OmniSafe's runs: ``omnisafe_<our algo name>``."""
PEER_LIBRARY = "OmniSafe"
OUR_LIBRARY = "capo-rl"
ALGO_LABELS = {"capo": "CAPO", "cpo": "CPO", "ppo_lag": "PPO-Lag", "trpo": "TRPO", "pg": "PG"}
"""How the tables and figures name an algorithm (an unlisted one by its own name)."""
SEED_FOLDER = re.compile(r"s(\d+)")
"""A seed's folder: ``s<seed>``."""
METRICS = "metrics.jsonl"
SUMMARY = "summary.json"
"""Its presence marks a finished run (the trainer and the OmniSafe runner write it last)."""
PEER_INFO = "peer.json"
"""The library versions of a peer run (written by ``capo_rl.benchmarks.peer.omnisafe``)."""
BENCHMARK_FILE = "benchmark.json"
"""What the last ``capo-rl benchmark`` run into the directory asked for (suite, tasks, limit, steps)."""


@dataclass(frozen=True)
class RunPath:
    """One run folder: the run key (``cpo``, ``omnisafe_cpo``), task short name, seed and path."""

    key: str
    task: str
    seed: int
    path: Path


def peer_key(algo: str) -> str:
    """The run key of OmniSafe's ``algo`` (our algorithm name)."""
    return PEER_PREFIX + algo


def parse_key(key: str) -> tuple[str, str]:
    """``(library, algo)`` of a run key."""
    if key.startswith(PEER_PREFIX):
        return PEER_LIBRARY, key[len(PEER_PREFIX):]
    return OUR_LIBRARY, key


def label(key: str) -> str:
    """A run key as the report names it: ``CAPO``, ``OmniSafe CPO``."""
    library, algo = parse_key(key)
    name = ALGO_LABELS.get(algo, algo)
    return f"{PEER_LIBRARY} {name}" if library == PEER_LIBRARY else name


def run_dir(out: str | Path, key: str, task: str, seed: int) -> Path:
    """``out/<key>/<task>/s<seed>``."""
    return Path(out) / key / task / f"s{seed}"


def find_runs(root: str | Path, peers_only: bool = False) -> list[RunPath]:
    """Every run folder under ``root`` that has metric rows, sorted by key, task and seed."""
    found = []
    for metrics in Path(root).glob(f"*/*/s*/{METRICS}"):
        seed_dir = metrics.parent
        match = SEED_FOLDER.fullmatch(seed_dir.name)
        key = seed_dir.parent.parent.name
        if match and (not peers_only or key.startswith(PEER_PREFIX)):
            found.append(RunPath(key, seed_dir.parent.name, int(match.group(1)), seed_dir))
    return sorted(found, key=lambda r: (r.key, r.task, r.seed))
