"""Replay the constraint's trust radius (``adaptive_delta``) on runs' metric rows: where would it first shrink?

``python -m capo_rl.benchmarks.trust_radius_replay RUN_DIR [RUN_DIR ...]`` reads each run's ``config.json`` and
``metrics.jsonl`` (CPO or CAPO with ``cost_bias_window >= 1`` or ``adaptive_delta``, which record the prediction
errors) and feeds
the rows through :class:`~capo_rl.algos.trust_radius.ConstraintTrustRadius` as the trainer does, with the trainer's
own cost helpers. It prints one line per run: the first update after which the radius shrinks (its iteration, the
measured cost before and after, the excess's share of the room under the limit), or ``never``. Along a run trained
without ``adaptive_delta`` the first shrink is where the same run with it would leave the recorded trajectory; where
the radius never shrinks, the two runs are the same run (same code, config and seed).

``--recovery-window N`` replays the recovery steps' delivered fraction instead
(:class:`~capo_rl.algos.recovery_fraction.RecoveryFraction`, ``recovery_window=N``): the first batch above a limit
whose violation it would scale (the measured fraction of an earlier recovery below 1), or ``never``; along a run
trained without it, that batch is where the same run with it would leave the recorded trajectory.

Example (a run directory of the velocity suite)::

    python -m capo_rl.benchmarks.trust_radius_replay runs/velocity/cpo/Walker2d/s0
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from capo_rl.algos.config import TrainConfig
from capo_rl.algos.cost_bias import ERROR_COLUMN
from capo_rl.algos.episodes import cost_column
from capo_rl.algos.recovery_fraction import RecoveryFraction
from capo_rl.algos.trainer import given_cost, measured_cost, measured_sem, plain_sem, read_rows, room_under_limits
from capo_rl.algos.trust_radius import ConstraintTrustRadius


def first_shrink(rows: Sequence[Mapping[str, Any]], cfg: TrainConfig) -> dict[str, Any] | None:
    """The first judgement of ``rows`` (a run's metric rows under ``cfg``) that shrinks the radius, or ``None``."""
    if cfg.cost_bias_window < 1 and not cfg.adaptive_delta:
        raise ValueError("a run with cost_bias_window=0 and adaptive_delta=false records no prediction errors to replay")
    radius = ConstraintTrustRadius(cfg.cost_keys)
    for previous, row in zip(rows, rows[1:], strict=False):
        room = room_under_limits(given_cost(previous, cfg), cfg)
        radius.load_rows([previous], measured_cost(previous, cfg), measured_sem(previous, cfg), room)
        errors = [row.get(cost_column(ERROR_COLUMN, key, cfg.cost_keys)) for key in cfg.cost_keys]
        if radius.pending is None or any(e is None for e in errors):
            continue
        before = radius.scale
        judged = radius.observe([float(e) for e in errors], measured_sem(row, cfg))
        if radius.scale < before:
            return {"iteration": row["iteration"], "cost_before": measured_cost(previous, cfg),
                    "cost_after": measured_cost(row, cfg), "surprise": judged["trust_surprise"], "room": room}
    return None


def first_scaled_recovery(rows: Sequence[Mapping[str, Any]], cfg: TrainConfig, window: int) -> dict[str, Any] | None:
    """The first row of ``rows`` whose violation ``recovery_window=window`` would scale, or ``None``."""
    if cfg.recovery_window:
        raise ValueError(f"a run trained with recovery_window={cfg.recovery_window} recorded steps it had already "
                         "scaled: replay a run trained with recovery_window=0")
    if cfg.cost_bias_window < 1 and not cfg.adaptive_delta:
        raise ValueError("a run with cost_bias_window=0 and adaptive_delta=false records no predicted changes to "
                         "replay")
    fraction = RecoveryFraction(window, cfg.cost_keys)
    for row in rows:
        plain, given, sem = measured_cost(row, cfg), given_cost(row, cfg), plain_sem(row, cfg)
        fraction.observe(plain, sem)
        if given is not None and fraction.given(given, cfg.cost_limits) != given:
            return {"iteration": row["iteration"], "given": given, "fraction": fraction.fractions()}
        fraction.record_row(row, given, cfg.cost_limits, plain, sem)
    return None


def load_run(run_dir: Path) -> tuple[list[dict[str, Any]], TrainConfig]:
    """A run directory's metric rows and its config (one-line errors for a directory that is not a run)."""
    if not (run_dir / "config.json").is_file() or not (run_dir / "metrics.jsonl").is_file():
        raise ValueError(f"{str(run_dir)!r} is not a run directory with config.json and metrics.jsonl")
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    stored = {k: v for k, v in json.loads((run_dir / "config.json").read_text()).items() if k in fields}
    return read_rows(run_dir), TrainConfig(**stored)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m capo_rl.benchmarks.trust_radius_replay",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("run_dirs", nargs="+", type=Path, help="run directories (config.json, metrics.jsonl)")
    parser.add_argument("--recovery-window", type=int, default=0, metavar="N",
                        help="replay recovery_window=N (the recovery steps' delivered fraction) instead")
    args = parser.parse_args(argv)
    if args.recovery_window < 0:
        parser.error(f"--recovery-window {args.recovery_window} must be >= 1 (or 0 for the trust radius)")
    for run_dir in args.run_dirs:
        try:
            rows, cfg = load_run(run_dir)
            if args.recovery_window:
                scaled = first_scaled_recovery(rows, cfg, args.recovery_window)
            else:
                shrink = first_shrink(rows, cfg)
        except ValueError as err:
            print(f"trust_radius_replay: {err}", file=sys.stderr)
            return 2
        if args.recovery_window:
            print(f"{run_dir}: never ({len(rows)} rows)" if scaled is None else
                  f"{run_dir}: first scaled at iteration {scaled['iteration']}: given cost "
                  f"{', '.join(f'{c:.1f}' for c in scaled['given'])}, fraction "
                  f"{', '.join(f'{k:.2f}' for k in scaled['fraction'])}")
        elif shrink is None:
            print(f"{run_dir}: never ({len(rows)} rows)")
        else:
            print(f"{run_dir}: first shrink after iteration {shrink['iteration']}: cost "
                  f"{', '.join(f'{c:.1f}' for c in shrink['cost_before'])} -> "
                  f"{', '.join(f'{c:.1f}' for c in shrink['cost_after'])} ({shrink['surprise']:.1f} standard errors "
                  f"above the expectation; room {', '.join(f'{r:.1f}' for r in shrink['room'])})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
