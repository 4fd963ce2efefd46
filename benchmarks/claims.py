"""Claims as a person reads them: one table row each (claim, what it checks, measured, threshold, holds).

A claim is a dict with ``holds`` (``True``, ``False``, or ``None`` when it could not be measured), the
numbers it was decided on, and three strings written by the code that decides it: ``sentence`` (what it
checks, one sentence), ``measured`` and ``threshold``. ``results.json`` keeps the whole dict;
:func:`claims_table` writes the Markdown for ``results.md`` and the paper report alike.

Examples:
    >>> claims = {"cost_le_limit": claim(True, "the mean final episode cost is within the limit", "8.5", "<= 25",
    ...                                  final_cost_mean=8.5, limit=25.0)}
    >>> print("\\n".join(claims_table(claims)))
    | claim | what it checks | measured | threshold | holds |
    |---|---|---|---|---|
    | `cost_le_limit` | the mean final episode cost is within the limit | 8.5 | <= 25 | ✓ |
    >>> claims["cost_le_limit"]["limit"]
    25.0
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

VERDICTS = {True: "✓", False: "✗", None: "not measured"}
"""The ``holds`` column: ✓ holds, ✗ fails, ``not measured`` (no run could decide it)."""
TEXT_FIELDS = ("sentence", "measured", "threshold")


def claim(holds: bool | None, sentence: str, measured: str, threshold: str, **numbers: Any) -> dict[str, Any]:
    """One claim: its verdict, its one-sentence meaning, the measured value and threshold as text, its numbers."""
    return {"holds": None if holds is None else bool(holds), "sentence": sentence, "measured": measured,
            "threshold": threshold, **numbers}


def fmt(value: Any, digits: int = 3) -> str:
    """A table cell: ``mean ± std`` for a summary dict, ``—`` for missing, a number otherwise.

    >>> fmt({"mean": 786.04, "std": 53.3}), fmt(None), fmt(0.123456), fmt(7)
    ('786 ± 53', '—', '0.123', '7')
    """
    if isinstance(value, dict):
        if value.get("mean") is None:
            return "—"
        return f"{value['mean']:.{digits}g} ± {value['std']:.2g}"
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    return f"{value:.{digits}g}" if isinstance(value, float) else str(value)


def _cell(text: Any) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def claims_table(claims: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The Markdown table of ``claims`` (name -> :func:`claim` dict), in their order; no rows: no lines."""
    if not claims:
        return []
    lines = ["| claim | what it checks | measured | threshold | holds |", "|---|---|---|---|---|"]
    for name, entry in claims.items():
        missing = [f for f in TEXT_FIELDS if f not in entry]
        if missing:
            raise ValueError(f"claim {name!r} lacks {missing}: build it with capo_rl.benchmarks.claims.claim")
        lines.append(f"| `{name}` | {_cell(entry['sentence'])} | {_cell(entry['measured'])} | "
                     f"{_cell(entry['threshold'])} | {VERDICTS[entry['holds']]} |")
    return lines
