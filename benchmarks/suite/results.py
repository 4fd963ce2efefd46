"""The benchmark's numbers: per run (its final window), per algorithm and task (over seeds), and the claims.

Definitions (the report states them under each table):

* **final window** of a run: its metric rows whose ``frames`` (cumulative env steps at the end of the
  row's batch) exceed ``(1 - FINAL_FRACTION)`` of the run's total steps (its last row's ``frames``):
  the batches collected in the last 10% of training. The last row is always in it.
* **final return / final episode cost**: the mean of ``return_mean`` / ``cost_mean`` (undiscounted
  episode sums) over the window's rows; rows where it is null (no episode ended) are skipped.
* **above limit**: the fraction of the window's rows (with a cost) whose ``cost_mean`` exceeds the
  run's cost limit.
* **steps/s**: total steps over total wall time; **wall time**: the last row's ``wall_time_s``.
* over seeds: mean and *population* standard deviation (``ddof = 0``, as ``capo-rl reproduce``'s tables).
* **within the seed spread** (:func:`within_spread`): ours ``>=`` the peer's when
  ``mean_ours + std_ours >= mean_peer - std_peer``, i.e. our ±1 std band reaches the peer's or lies above it.

Examples:
    >>> rows = [{"frames": 100 * (i + 1), "return_mean": float(i), "cost_mean": 30.0 if i == 9 else 20.0}
    ...         for i in range(10)]
    >>> [r["frames"] for r in final_window(rows)], above_limit_fraction(rows[-5:], 25.0)
    ([1000], 0.2)
    >>> ours = spread([1.0, 3.0]); ours
    {'mean': 2.0, 'std': 1.0, 'n': 2}
    >>> within_spread(ours, spread([3.0, 5.0]))["holds"], within_spread(ours, spread([4.0, 6.0]))["holds"]
    (True, False)
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from capo_rl.benchmarks.claims import claim, fmt
from capo_rl.benchmarks.suite.layout import (
    ALGO_LABELS,
    METRICS,
    OUR_LIBRARY,
    PEER_INFO,
    SUMMARY,
    RunPath,
    label,
    parse_key,
    peer_key,
)

FINAL_FRACTION = 0.1
"""The final window: the last 10% of a run's steps."""
PEER_REFERENCE = "cpo"
"""The peer algorithm our returns are compared with (OmniSafe's CPO)."""
RETURN_CLAIM_ALGOS = ("capo", "cpo")
"""Our algorithms whose final return is checked against OmniSafe CPO's and whose final cost against the limit."""
SPEED_PAIRS = (("capo", "cpo"), ("cpo", "cpo"), ("ppo_lag", "ppo_lag"))
"""(ours, peer) pairs whose steps/s are compared (CAPO against OmniSafe's CPO, the rest against their own kind)."""
PEER_INFO_KEYS = ("peer_algo", "versions", "env_side_versions", "logger_window_episodes", "native_env_id")
"""What a peer run's entry keeps of its ``peer.json`` (the rest, OmniSafe's whole config, stays in the run folder)."""
TABLE_FIELDS = ("final_return", "final_cost", "above_limit_fraction", "steps_per_s", "wall_time_s")
"""Per-run numbers the table summarizes over seeds."""


def read_jsonl(path) -> list[dict[str, Any]]:
    """The rows of a JSON-lines file (a half-written last line, from a run in progress, is left out)."""
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def final_window(rows: Sequence[dict[str, Any]], fraction: float = FINAL_FRACTION) -> list[dict[str, Any]]:
    """The rows whose ``frames`` exceed ``(1 - fraction)`` times the last row's ``frames`` (module docstring)."""
    if not rows:
        return []
    total = max(r["frames"] for r in rows)
    return [r for r in rows if r["frames"] > (1.0 - fraction) * total]


def _present(rows: Iterable[dict[str, Any]], key: str) -> list[float]:
    return [float(r[key]) for r in rows if r.get(key) is not None and math.isfinite(float(r[key]))]


def mean_of(rows: Iterable[dict[str, Any]], key: str) -> float | None:
    """Mean of ``key`` over the rows that have it (not null); ``None`` when none does."""
    values = _present(rows, key)
    return float(np.mean(values)) if values else None


def above_limit_fraction(rows: Iterable[dict[str, Any]], limit: float) -> float | None:
    """Fraction of the rows with a ``cost_mean`` whose ``cost_mean`` exceeds ``limit``; ``None`` without any."""
    costs = _present(rows, "cost_mean")
    return sum(c > limit for c in costs) / len(costs) if costs else None


def row_limit(rows: Sequence[dict[str, Any]]) -> float | None:
    """The cost limit the rows record (``cost_limit`` of the first row with a single number)."""
    for r in rows:
        value = r.get("cost_limit")
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    return None


def run_entry(rows: Sequence[dict[str, Any]], limit: float | None, **ids: Any) -> dict[str, Any]:
    """One run's numbers (module docstring) under ``ids`` (``key``, ``task``, ``seed``, ...)."""
    window = final_window(rows)
    last = rows[-1] if rows else {}
    frames, wall = last.get("frames"), last.get("wall_time_s")
    return {**ids, "iterations": len(rows), "frames": frames, "cost_limit": limit,
            "final_rows": len(window), "final_return": mean_of(window, "return_mean"),
            "final_cost": mean_of(window, "cost_mean"),
            "above_limit_fraction": None if limit is None else above_limit_fraction(window, limit),
            "steps_per_s": frames / wall if frames and wall else None, "wall_time_s": wall}


def read_run(run: RunPath, default_limit: float | None = None) -> dict[str, Any]:
    """:func:`run_entry` of a run folder, with its library, label, whether it finished and a peer's versions."""
    rows = read_jsonl(run.path / METRICS)
    library, algo = parse_key(run.key)
    limit = row_limit(rows)
    entry = run_entry(rows, default_limit if limit is None else limit, key=run.key, algo=algo, library=library,
                      label=label(run.key), task=run.task, seed=run.seed, run_dir=str(run.path),
                      complete=(run.path / SUMMARY).exists())
    if (run.path / PEER_INFO).exists():
        info = json.loads((run.path / PEER_INFO).read_text())
        entry["peer"] = {name: info.get(name) for name in PEER_INFO_KEYS}
    entry["curves"] = {"frames": [r["frames"] for r in rows], "return": [r.get("return_mean") for r in rows],
                       "cost": [r.get("cost_mean") for r in rows]}
    return entry


def spread(values: Iterable[float | None]) -> dict[str, Any]:
    """``mean``, population ``std`` and ``n`` of the values that are not ``None`` (``None``s without any)."""
    present = [float(v) for v in values if v is not None]
    if not present:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(np.mean(present)), "std": float(np.std(present)), "n": len(present)}


def key_order(key: str) -> tuple[int, int, str]:
    """Ours before peers, each in :data:`ALGO_LABELS`' order (then by name)."""
    library, algo = parse_key(key)
    names = list(ALGO_LABELS)
    return (library != OUR_LIBRARY, names.index(algo) if algo in names else len(names), algo)


def table(runs: Sequence[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Per task, one row per run key: :data:`TABLE_FIELDS` as :func:`spread` over the key's seeds."""
    out: dict[str, list[dict[str, Any]]] = {}
    for task in dict.fromkeys(r["task"] for r in runs):
        at = [r for r in runs if r["task"] == task]
        rows = []
        for key in sorted({r["key"] for r in at}, key=key_order):
            group = [r for r in at if r["key"] == key]
            rows.append({"key": key, "label": group[0]["label"], "library": group[0]["library"],
                         "seeds": sorted(r["seed"] for r in group),
                         **{name: spread(r[name] for r in group) for name in TABLE_FIELDS}})
        out[task] = rows
    return out


def within_spread(ours: dict[str, Any], peer: dict[str, Any]) -> dict[str, Any]:
    """Ours ``>=`` peer within the seed spread: ``mean_ours + std_ours >= mean_peer - std_peer`` (``holds`` None
    when either has no value)."""
    numbers = {"ours_mean": ours["mean"], "ours_std": ours["std"], "peer_mean": peer["mean"], "peer_std": peer["std"]}
    if ours["mean"] is None or peer["mean"] is None:
        return {"holds": None, **numbers}
    margin = ours["mean"] + ours["std"] - (peer["mean"] - peer["std"])
    return {"holds": bool(margin >= 0), "margin": margin, **numbers}


def _claims_at(rows: dict[str, dict[str, Any]], limit: float | None) -> dict[str, Any]:
    claims: dict[str, Any] = {}
    reference_key = peer_key(PEER_REFERENCE)
    reference = rows.get(reference_key)
    for algo in RETURN_CLAIM_ALGOS:
        if algo in rows and reference is not None:
            ours, peer = rows[algo]["final_return"], reference["final_return"]
            numbers = within_spread(ours, peer)
            claims[f"{algo}_return_ge_omnisafe_{PEER_REFERENCE}"] = claim(
                numbers.pop("holds"), f"capo-rl {label(algo)}'s final return is at least {label(reference_key)}'s, "
                "within the seed spread (same task, steps and seeds)", fmt(ours), f">= {fmt(peer)} (the bands may touch)",
                **numbers)
    for algo in RETURN_CLAIM_ALGOS:
        if algo in rows and limit is not None:
            cost = rows[algo]["final_cost"]
            claims[f"{algo}_cost_le_limit"] = claim(
                None if cost["mean"] is None else cost["mean"] <= limit,
                f"capo-rl {label(algo)}'s mean final episode cost is within the cost limit",
                fmt(cost), f"<= {limit:g}", final_cost_mean=cost["mean"], final_cost_std=cost["std"], limit=limit)
    pairs = []
    for ours, peer in SPEED_PAIRS:
        if ours in rows and peer_key(peer) in rows:
            a, b = rows[ours]["steps_per_s"]["mean"], rows[peer_key(peer)]["steps_per_s"]["mean"]
            pairs.append({"ours": ours, "peer": peer_key(peer), "ours_steps_per_s": a, "peer_steps_per_s": b,
                          "holds": None if a is None or b is None else bool(a >= b)})
    if pairs:
        verdicts = [p["holds"] for p in pairs]
        claims["steps_per_s_ge_omnisafe"] = claim(
            None if None in verdicts else all(verdicts),
            "each capo-rl algorithm collects and trains at least as many env steps per second as its OmniSafe peer",
            ", ".join(f"{label(p['ours'])} {fmt(p['ours_steps_per_s'])}" for p in pairs),
            ", ".join(f">= {fmt(p['peer_steps_per_s'])} ({label(p['peer'])})" for p in pairs), pairs=pairs)
    return claims


def check_claims(tables: dict[str, list[dict[str, Any]]], limits: dict[str, float | None]) -> dict[str, Any]:
    """Per task: ``capo_``/``cpo_return_ge_omnisafe_cpo`` (:func:`within_spread` of the final returns) and
    ``steps_per_s_ge_omnisafe`` (mean steps/s of each :data:`SPEED_PAIRS` pair) where OmniSafe's runs exist;
    ``capo_``/``cpo_cost_le_limit`` (mean final episode cost ``<=`` the task's limit) where ours do."""
    return {task: _claims_at({r["key"]: r for r in rows}, limits.get(task)) for task, rows in tables.items()}
