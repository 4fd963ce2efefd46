"""The shape of ``results.json``: how the pipeline's per-run entries are grouped, for the sweep and the report.

Both :mod:`capo_rl.benchmarks.paper.pipeline` (which writes the results) and
:mod:`capo_rl.benchmarks.paper.report` (which reads them) import this module; neither imports the other
in reverse (the pipeline calls the report, the report never calls the pipeline).

Examples:
    >>> runs = [{"variant": "capo", "location": "lumbar_1"}, {"variant": "cpo", "location": "lumbar_1"},
    ...         {"variant": "capo", "location": "thoracic_2"}]
    >>> [r["location"] for r in runs_of(runs, "capo")], len(runs_of(runs, "capo", "thoracic_2"))
    (['lumbar_1', 'thoracic_2'], 1)
"""

from __future__ import annotations

from typing import Any


def runs_of(runs: list[dict[str, Any]], variant: str, location: str | None = None) -> list[dict[str, Any]]:
    """The ``runs`` entries of ``variant`` (at ``location``, if given): one per seed."""
    return [r for r in runs if r["variant"] == variant and location in (None, r["location"])]
