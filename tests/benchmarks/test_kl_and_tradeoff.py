"""The KL and trade-off benchmarks: their numbers against hand counts, their files, their one-line errors."""

from __future__ import annotations

import json

import pytest

from capo_rl.benchmarks import kl
from capo_rl.benchmarks.paper import tradeoff
from capo_rl.benchmarks.plotting import PNG_SIGNATURE


def fake_run(path, algo, kls):
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"algo": algo}))
    (path / "metrics.jsonl").write_text("".join(json.dumps({"iteration": i, "algo/kl": v}) + "\n"
                                                for i, v in enumerate(kls)))
    return path


def test_kl_report_counts_the_updates_above_delta(tmp_path):
    runs = [fake_run(tmp_path / "a", "capo", [0.01, 0.05, 0.049]), fake_run(tmp_path / "b", "capo", [0.02]),
            fake_run(tmp_path / "c", "cpo", [0.03, 0.0502])]
    assert kl.main([*map(str, runs), "--delta", "0.05", "--out", str(tmp_path / "out")]) == 0
    saved = json.loads((tmp_path / "out" / "kl.json").read_text())
    assert saved["summaries"]["capo"]["updates"] == 4 and saved["summaries"]["capo"]["above_delta"] == 0
    assert saved["summaries"]["cpo"]["above_delta"] == 1 and saved["summaries"]["cpo"]["max"] == pytest.approx(0.0502)
    assert (tmp_path / "out" / "kl_histogram.png").read_bytes()[:8] == PNG_SIGNATURE
    assert "| cpo | 2 |" in (tmp_path / "out" / "kl.md").read_text()
    by_name = kl.kl_of_runs(runs, label_by="name")
    assert sorted(by_name) == ["a", "b", "c"]


def test_kl_refuses_a_folder_that_is_not_a_run(tmp_path, capsys):
    assert kl.main([str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def run_entry(variant, location, seed, pc, above):
    return {"variant": variant, "location": location, "seed": seed, "final_pc": pc, "steps_above_limit": above,
            "steps": 10_000, "max_policy_force_n": 9.0}


def test_tradeoff_merges_sweeps_and_filters_locations(tmp_path):
    for name, runs in (("main", [run_entry("capo", "lumbar_2", 0, 0.5, 2), run_entry("capo", "thoracic_2", 0, 0.6, 0),
                                 run_entry("cpo", "lumbar_2", 0, 0.55, 10)]),
                       ("extra", [run_entry("cpo_guard0", "lumbar_2", 0, 0.58, 40)])):
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps({"runs": runs}))
    out = tmp_path / "out"
    assert tradeoff.main([str(tmp_path / "main"), str(tmp_path / "extra"), "--out", str(out),
                          "--locations", "lumbar_2"]) == 0
    points = json.loads((out / "tradeoff.json").read_text())
    assert set(points) == {"capo", "cpo", "cpo_guard0"} and points["capo"]["runs"] == 1  # thoracic_2 filtered out
    assert points["cpo_guard0"]["fraction_steps_above_limit"] == pytest.approx(40 / 10_000)
    assert (out / "tradeoff.png").read_bytes()[:8] == PNG_SIGNATURE
    assert tradeoff.main([str(tmp_path / "main"), "--out", str(out), "--locations", "sacrum"]) == 2
    assert tradeoff.main([str(tmp_path / "nowhere"), "--out", str(out)]) == 2
