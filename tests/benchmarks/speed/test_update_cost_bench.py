"""Smoke test of the per-update cost benchmark: every algorithm timed, outputs written."""

from __future__ import annotations

import json

from capo_rl.benchmarks.speed import update_cost_bench as ub


def test_update_cost_bench_writes_every_algorithm(tmp_path):
    report = ub.run(tmp_path, repeats=1)
    saved = json.loads((tmp_path / "update_cost.json").read_text())
    assert saved["d"] == report["d"] == ub.parameter_count(ub.make_policy()) > 10_000
    assert set(saved["rows"]) == set(ub.algorithms(ub.make_policy()))
    assert all(r["median_s"] > 0 for r in saved["rows"].values())
    assert "| capo (paper schedule) |" in (tmp_path / "update_cost.md").read_text()
