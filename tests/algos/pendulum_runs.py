"""What the trainer tests on ``capo_rl/PendulumCost-v0`` share: the env, a speed limit that makes it costly, and one
run trained whole beside the same run cut and resumed."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from capo_rl.algos.config import config_for
from capo_rl.algos.trainer import read_rows, train

PENDULUM = "capo_rl/PendulumCost-v0"
COSTLY = 'env_kwargs={"speed_limit": 1.0}'
"""A speed limit the pendulum passes often, so that its batches are costly."""
CLOCKS = ("wall_time_s", "collect_time_s", "update_time_s")
"""The metric columns that measure time (they differ between two runs of the same training)."""


def rows_without_clocks(run_dir: Path) -> list[dict[str, Any]]:
    """A run's metric rows without the columns that measure time."""
    return [{k: v for k, v in r.items() if k not in CLOCKS} for r in read_rows(run_dir)]


def whole_and_resumed(algo: str, options: list[str], iterations: int, cut_at: int, out: Path) -> list[dict[str, Any]]:
    """Train ``iterations`` updates whole, and again stopped after ``cut_at`` and resumed (``options`` must hold
    ``resume=true``); assert the two wrote the same rows, and return them."""
    for name, stops in (("whole", (iterations,)), ("cut", (cut_at, iterations))):
        for stop in stops:
            train(config_for(algo, PENDULUM, [f"iterations={stop}", *options, f"out={out / name}"]))
    rows = rows_without_clocks(out / "whole")
    assert rows_without_clocks(out / "cut") == rows and len(rows) == iterations
    return rows
