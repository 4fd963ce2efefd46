"""``capo-rl benchmark``: the numbers on synthetic run folders, the curves, resuming, errors, peers, a tiny real run."""

from __future__ import annotations

import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from capo_rl.algos.cli import main
from capo_rl.benchmarks.claims import claims_table
from capo_rl.benchmarks.suite import runs as suite_runs
from capo_rl.benchmarks.suite.curves import common_grid
from capo_rl.benchmarks.suite.layout import find_runs, peer_key, run_dir
from capo_rl.benchmarks.suite.report import build_results, markdown, write_report
from capo_rl.benchmarks.suite.results import final_window, spread, within_spread
from capo_rl.benchmarks.suite.suites import SUITES, resolve_tasks

TASK = "PendulumCost"
LIMIT = SUITES["pendulum"].cost_limit  # 20
BASE = ["benchmark", "--suite", "pendulum", "--algos", "capo,pg", "--seeds", "1"]
TINY = ["steps_per_iteration=1000", "hidden=16,16"]
"""Tiny runs: 1000 env steps (five 200-step Pendulum episodes) per iteration, a small policy."""


def write_run(out: Path, key: str, seed: int, window_returns, window_costs, wall: float, rows: int = 20,
              step: int = 100, finished: bool = True) -> Path:
    """A run folder of ``rows`` rows every ``step`` frames; its last two rows (frames > 90% of the total when
    ``rows = 20``) carry ``window_*``, every earlier row 1000 (so a window one row too wide shows)."""
    folder = run_dir(out, key, TASK, seed)
    folder.mkdir(parents=True)
    lines = []
    for i in range(rows):
        late = i - (rows - len(window_returns))
        lines.append({"iteration": i, "frames": step * (i + 1), "cost_limit": LIMIT,
                      "return_mean": window_returns[late] if late >= 0 else 1000.0,
                      "cost_mean": window_costs[late] if late >= 0 else 1000.0,
                      "wall_time_s": wall * (i + 1) / rows})
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    if finished:
        (folder / "summary.json").write_text(json.dumps({"iterations": rows, "stopped": None}))
    return folder


@pytest.fixture
def synthetic(tmp_path):
    """CAPO, CPO and OmniSafe CPO, two seeds each, with known final windows (2000 frames: rows at 1900, 2000)."""
    write_run(tmp_path, "capo", 0, [10.0, 12.0], [25.0, None], wall=4.0)
    write_run(tmp_path, "capo", 1, [14.0, 16.0], [10.0, 30.0], wall=8.0)
    write_run(tmp_path, "cpo", 0, [14.0, 14.0], [5.0, 5.0], wall=2.0)
    write_run(tmp_path, "cpo", 1, [18.0, 18.0], [15.0, 15.0], wall=2.0)
    write_run(tmp_path, peer_key("cpo"), 0, [16.0, 16.0], [20.0, 20.0], wall=8.0)
    write_run(tmp_path, peer_key("cpo"), 1, [20.0, 20.0], [20.0, 20.0], wall=8.0)
    return tmp_path


def _row(results, key):
    return next(r for r in results["tasks"][TASK]["table"] if r["key"] == key)


def test_final_window_is_the_last_ten_percent_of_the_steps():
    rows = [{"frames": 100 * (i + 1)} for i in range(20)]
    assert [r["frames"] for r in final_window(rows)] == [1900, 2000]  # 1800 = exactly 90%: its batch ends before
    assert [r["frames"] for r in final_window(rows[:5])] == [500]  # fewer than ten rows: the last one
    assert final_window([]) == []


def test_table_has_the_exact_means_stds_and_above_limit_fractions(synthetic):
    results = build_results(synthetic)
    capo = _row(results, "capo")
    assert capo["seeds"] == [0, 1] and capo["label"] == "CAPO" and capo["library"] == "capo-rl"
    assert capo["final_return"] == {"mean": 13.0, "std": 2.0, "n": 2}  # seeds 11 and 15
    assert capo["final_cost"] == {"mean": 22.5, "std": 2.5, "n": 2}  # 25 (the null row skipped) and 20
    assert capo["above_limit_fraction"] == {"mean": 0.75, "std": 0.25, "n": 2}  # 1/1 and 1/2 of the window
    assert capo["steps_per_s"] == {"mean": 375.0, "std": 125.0, "n": 2}  # 2000/4 and 2000/8
    assert capo["wall_time_s"] == {"mean": 6.0, "std": 2.0, "n": 2}
    per_run = {(r["key"], r["seed"]): r for r in results["runs"]}
    assert per_run["capo", 0]["final_rows"] == 2 and per_run["capo", 0]["final_cost"] == 25.0
    assert [r["label"] for r in results["tasks"][TASK]["table"]] == ["CAPO", "CPO", "OmniSafe CPO"]
    assert results["tasks"][TASK]["cost_limit"] == LIMIT


def test_within_the_seed_spread_both_ways():
    ours = {"mean": 2.0, "std": 1.0}
    assert within_spread(ours, {"mean": 4.0, "std": 1.0})["holds"] is True  # 3 >= 3: the bands touch
    assert within_spread(ours, {"mean": 4.5, "std": 1.0})["holds"] is False  # 3 < 3.5
    assert within_spread({"mean": 5.0, "std": 0.0}, {"mean": 4.0, "std": 0.0})["margin"] == 1.0  # above: holds
    assert within_spread({"mean": None, "std": None}, ours)["holds"] is None
    assert spread([None, 1.0, 3.0]) == {"mean": 2.0, "std": 1.0, "n": 2}


def test_claims_carry_their_numbers(synthetic):
    claims = build_results(synthetic)["claims"][TASK]
    capo, cpo = claims["capo_return_ge_omnisafe_cpo"], claims["cpo_return_ge_omnisafe_cpo"]
    assert (capo["holds"], capo["ours_mean"], capo["peer_mean"], capo["peer_std"]) == (False, 13.0, 18.0, 2.0)  # 15 < 16
    assert (cpo["holds"], cpo["margin"]) == (True, 2.0)  # 16 + 2 >= 18 - 2
    cost = claims["capo_cost_le_limit"]
    assert {k: cost[k] for k in ("holds", "final_cost_mean", "final_cost_std", "limit")} == \
        {"holds": False, "final_cost_mean": 22.5, "final_cost_std": 2.5, "limit": LIMIT}
    assert (cost["measured"], cost["threshold"]) == ("22.5 ± 2.5", f"<= {LIMIT:g}")  # the report's text
    assert claims["cpo_cost_le_limit"]["holds"] is True  # 10 <= 20
    speed = claims["steps_per_s_ge_omnisafe"]
    assert [(p["ours"], p["ours_steps_per_s"], p["peer_steps_per_s"], p["holds"]) for p in speed["pairs"]] == [
        ("capo", 375.0, 250.0, True), ("cpo", 1000.0, 250.0, True)]
    assert speed["holds"] is True
    assert capo["measured"] == "13 ± 2" and capo["threshold"].startswith(">= 18 ± 2")


def test_the_report_shows_each_claim_as_a_table_row_with_its_verdict(synthetic):
    results = build_results(synthetic)
    text = markdown(results)
    rows = {line.split("|")[1].strip(" `"): line for line in text.splitlines() if line.startswith("| `")}
    for name, claim in results["claims"][TASK].items():
        cells = [c.strip() for c in rows[name].strip("|").split("|")]
        assert cells[2:] == [claim["measured"], claim["threshold"], {True: "✓", False: "✗"}[claim["holds"]]]
        assert cells[1] == claim["sentence"] and cells[1].count(".") <= 1  # one sentence
    assert "{" not in text.split("| claim |")[1]  # no raw JSON dicts


def test_a_claim_without_its_text_is_refused():
    with pytest.raises(ValueError, match=r"claim 'x' lacks \['sentence', 'measured', 'threshold'\]"):
        claims_table({"x": {"holds": True}})


def test_without_peer_runs_only_the_cost_claims(tmp_path):
    write_run(tmp_path, "capo", 0, [1.0, 1.0], [1.0, 1.0], wall=1.0)
    assert set(build_results(tmp_path)["claims"][TASK]) == {"capo_cost_le_limit"}


def test_report_files_and_in_progress_runs(synthetic):
    write_run(synthetic, "pg", 0, [99.0, 99.0], [0.0, 0.0], wall=1.0, finished=False)  # still running: not counted
    results = write_report(synthetic)
    assert "pg" not in [r["key"] for r in results["tasks"][TASK]["table"]]
    assert results["in_progress"] == [str(run_dir(synthetic, "pg", TASK, 0))]
    assert (synthetic / f"{TASK}_curves.png").read_bytes()[:4] == b"\x89PNG"
    md = (synthetic / "results.md").read_text()
    assert "| CAPO | capo-rl | 2 | 13 ± 2 | 22.5 ± 2.5 | 0.75 ± 0.25 | 375 ± 1.2e+02 | 6 ± 2 |" in md
    assert "| OmniSafe CPO | OmniSafe | 2 |" in md and "last 10%" in md and "mean_ours + std_ours" in md
    assert json.loads((synthetic / "results.json").read_text())["claims"] == results["claims"]


def test_peer_runs_from_another_folder_and_their_versions(tmp_path):
    ours, elsewhere = tmp_path / "ours", tmp_path / "bg"
    write_run(ours, "cpo", 0, [5.0, 5.0], [0.0, 0.0], wall=1.0)
    folder = write_run(elsewhere, peer_key("cpo"), 0, [4.0, 4.0], [0.0, 0.0], wall=1.0)
    (folder / "peer.json").write_text(json.dumps({"library": "omnisafe", "peer_algo": "CPO", "config": {"big": 1},
                                                  "versions": {"omnisafe": "0.5.0", "torch": "2.1.0"}}))
    write_run(elsewhere, "capo", 0, [4.0, 4.0], [0.0, 0.0], wall=1.0)  # not a peer run: not read from there
    results = write_report(ours, [elsewhere])
    assert [r["key"] for r in results["tasks"][TASK]["table"]] == ["cpo", peer_key("cpo")]
    assert results["claims"][TASK]["cpo_return_ge_omnisafe_cpo"]["holds"] is True
    assert "| OmniSafe CPO | OmniSafe 0.5.0 |" in (ours / "results.md").read_text()
    peer_entry = next(r for r in results["runs"] if r["key"] == peer_key("cpo"))
    assert peer_entry["peer"]["versions"]["torch"] == "2.1.0" and "config" not in peer_entry["peer"]
    assert main(["benchmark", "--report-only", "--out", str(ours), "--peer-from", str(elsewhere)]) == 0


def test_curves_are_interpolated_on_the_steps_all_seeds_cover():
    grid, values = common_grid([([1000, 2000, 3000], [0.0, 10.0, 20.0]), ([1500, 3500], [1.0, None]),
                                ([500, 2500], [5.0, 25.0])], points=5)
    # the second curve has one valid point (1500): the grid is [1500, 1500], one point
    assert grid.tolist() == [1500.0] and values[:, 0].tolist() == [5.0, 1.0, 15.0]
    grid, values = common_grid([([1000, 2000, 3000], [0.0, 10.0, 20.0]), ([1500, 2500], [0.0, 10.0])], points=3)
    np.testing.assert_allclose(grid, [1500, 2000, 2500])
    np.testing.assert_allclose(values, [[5.0, 10.0, 15.0], [0.0, 5.0, 10.0]])
    assert common_grid([([1, 2], [0.0, 1.0]), ([3, 4], [0.0, 1.0])])[0].size == 0  # no common steps


def fake_train(calls: list):
    """A stand-in for the trainer: writes ``cfg.iterations`` rows of ``steps_per_iteration`` frames and a summary."""

    def train(cfg):
        calls.append(cfg)
        folder = Path(cfg.run_dir)
        folder.mkdir(parents=True, exist_ok=True)
        rows = [{"iteration": i, "frames": (i + 1) * cfg.steps_per_iteration, "return_mean": float(i),
                 "cost_mean": 1.0, "cost_limit": cfg.cost_limit, "wall_time_s": i + 1.0} for i in range(cfg.iterations)]
        (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        summary = {"iterations": cfg.iterations, "stopped": None}
        (folder / "summary.json").write_text(json.dumps(summary))
        return summary

    return train


def test_finished_runs_are_skipped_and_interrupted_ones_resume(tmp_path, monkeypatch):
    calls: list = []
    monkeypatch.setattr(suite_runs, "train_recovering", fake_train(calls))
    args = [*BASE, "--steps", "2500", "--out", str(tmp_path), *TINY]
    capo = run_dir(tmp_path, "capo", TASK, 0)
    capo.mkdir(parents=True)
    (capo / "summary.json").write_text(json.dumps({"iterations": 3, "stopped": None}))  # ceil(2500 / 1000) = 3: done
    (capo / "metrics.jsonl").write_text("".join(json.dumps({"iteration": i, "frames": 1000 * (i + 1)}) + "\n"
                                                for i in range(3)))
    interrupted = run_dir(tmp_path, "pg", TASK, 0)
    interrupted.mkdir(parents=True)
    (interrupted / "metrics.jsonl").write_text(json.dumps({"iteration": 0, "frames": 1000}) + "\n")
    assert main(args) == 0
    assert [(c.algo, c.iterations, c.resume, c.cost_limit) for c in calls] == [("pg", 3, True, LIMIT)]
    assert main(args) == 0 and len(calls) == 1  # everything finished: nothing trains again
    assert main([*BASE, "--steps", "5000", "--out", str(tmp_path), *TINY]) == 0  # more steps: both train further
    assert [(c.algo, c.iterations) for c in calls[1:]] == [("capo", 5), ("pg", 5)]
    meta = json.loads((tmp_path / "benchmark.json").read_text())
    assert (meta["suite"], meta["steps"], meta["tasks"], meta["cost_limit"]) == ("pendulum", 5000,
                                                                                 {TASK: "capo_rl/PendulumCost-v0"}, LIMIT)
    # three invocations, each in the ledger; the compute time is the runs' own (the fake runs' last wall_time_s)
    results = json.loads((tmp_path / "results.json").read_text())
    ledger = [json.loads(line) for line in (tmp_path / "invocations.jsonl").read_text().splitlines()]
    assert results["time"]["invocations"] == len(ledger) == 3 and ledger[-1]["command"].endswith(" ".join(TINY))
    assert results["time"]["compute_time_s"] == 5.0 + 5.0  # capo and pg: 5 fake iterations of 1 s each
    assert results["time"]["wall_time_s"] == pytest.approx(sum(e["wall_time_s"] for e in ledger))
    assert torch.__version__.startswith(results["versions"]["torch"])
    assert "over 3 invocation(s)" in (tmp_path / "results.md").read_text()


def test_iterations_cover_the_steps():
    suite = SUITES["pendulum"]
    jobs = suite_runs.plan(suite, ["cpo"], resolve_tasks(suite, "capo_rl/PendulumCost-v0"), 2001, 2, "o", TINY)
    assert [(j.cfg.seed, j.cfg.iterations, j.run_dir.as_posix()) for j in jobs] == [
        (0, 3, "o/cpo/PendulumCost/s0"), (1, 3, "o/cpo/PendulumCost/s1")]


@pytest.mark.parametrize("extra, match", [
    (["--suite", "atari", "--steps", "10"], "suite 'atari' is not one of"),
    (["--tasks", "Pong", "--steps", "10"], "task 'Pong' is not in suite 'pendulum'"),
    (["--algos", "capo,sac", "--steps", "10"], "algorithm 'sac' is not one of"),
    (["--steps", "0"], "--steps='0' must be a positive whole number"),
    (["--steps", "1.5"], "--steps='1.5' must be a positive whole number"),
    (["--steps", "many"], "--steps='many' must be a positive whole number"),
    ([], "--steps is required"),
    (["--steps", "10", "--seeds", "0"], "--seeds='0' must be a positive integer"),
    (["--steps", "10", "--workers", "two"], "--workers='two' must be a positive integer"),
    (["--steps", "10", "--peer", "garage"], "--peer='garage' is not one of"),
    (["--steps", "10", "seed=4"], "override 'seed=4' sets 'seed'"),
    (["--steps", "10", "colour=red"], "unknown config key 'colour'"),
])
def test_bad_values_are_one_line_errors(tmp_path, capsys, extra, match):
    out = tmp_path / "bench"
    assert main([*BASE, "--out", str(out), *extra]) == 2  # (a second --suite wins over BASE's)
    err = capsys.readouterr().err
    assert err.startswith("capo-rl: error: ") and match in err and err.count("\n") == 1, err
    assert not out.exists()


def test_report_only_needs_a_folder(tmp_path, capsys):
    assert main(["benchmark", "--report-only", "--out", str(tmp_path / "none")]) == 2
    assert "is not a directory" in capsys.readouterr().err


@pytest.mark.parametrize("python", [None, "/nonexistent/omnisafe/python"])
def test_a_missing_omnisafe_is_one_line(tmp_path, capsys, monkeypatch, python):
    """Without the OmniSafe venv (the real ``find_omnisafe_python`` refuses), nothing runs and one line says why."""
    from capo_rl.benchmarks.peer.omnisafe import OMNISAFE_PYTHON_ENV

    monkeypatch.delenv(OMNISAFE_PYTHON_ENV, raising=False)
    calls: list = []
    monkeypatch.setattr(suite_runs, "train_recovering", fake_train(calls))
    extra = ["--peer-python", python] if python else []
    assert main([*BASE, "--steps", "10", "--out", str(tmp_path / "b"), "--peer", "omnisafe", *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("capo-rl: error: ") and "OmniSafe python" in err and err.count("\n") == 1, err
    assert not calls and not (tmp_path / "b").exists()


def test_peer_runs_beside_ours(tmp_path, monkeypatch):
    """``--peer omnisafe``: PEER_ALGOS ∩ {cpo, ppo_lag}, same tasks, steps, seeds, one epoch per our iteration."""
    peer_calls: list = []

    def run_omnisafe(algo, env_id, seed, steps, steps_per_epoch, cost_limit, out, python=None, env_kwargs=None,
                     native_env_id=None):
        assert native_env_id is None  # the pendulum suite's peer trains on our env
        peer_calls.append((algo, env_id, seed, steps, steps_per_epoch, cost_limit, Path(out), python))
        rows = [{"iteration": i, "frames": (i + 1) * steps_per_epoch, "return_mean": 0.0, "cost_mean": 0.0,
                 "cost_limit": cost_limit, "wall_time_s": 2.0 * (i + 1)} for i in range(-(-steps // steps_per_epoch))]
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        (Path(out) / "summary.json").write_text("{}")
        return {}

    fake = types.SimpleNamespace(run_omnisafe=run_omnisafe, PEER_ALGOS={"cpo": "CPO", "trpo": "TRPO"},
                                 find_omnisafe_python=lambda python=None: "/opt/omnisafe/bin/python")
    monkeypatch.setitem(sys.modules, "capo_rl.benchmarks.peer.omnisafe", fake)
    calls: list = []
    monkeypatch.setattr(suite_runs, "train_recovering", fake_train(calls))
    args = [*BASE, "--algos", "capo", "--steps", "2500", "--out", str(tmp_path), "--peer", "omnisafe", *TINY]
    assert main(args) == 0  # 3 iterations of 1000 steps for us: 3 whole epochs of 1000 for OmniSafe
    assert peer_calls == [("cpo", "capo_rl/PendulumCost-v0", 0, 3000, 1000, LIMIT,
                           run_dir(tmp_path, peer_key("cpo"), TASK, 0), "/opt/omnisafe/bin/python")]
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["claims"][TASK]["capo_return_ge_omnisafe_cpo"]["holds"] is True  # final 1.0 vs 0.0
    assert results["claims"][TASK]["steps_per_s_ge_omnisafe"]["pairs"][0]["peer_steps_per_s"] == 500.0  # 3000 / 6
    assert main(args) == 0 and len(peer_calls) == 1 and len(calls) == 1  # finished: neither runs again


def _tiny_real(out: Path, workers: int) -> list[list[dict]]:
    """The real trainer on the pendulum suite: CAPO and PG, one seed, 2000 steps each; their metric rows."""
    assert main([*BASE, "--steps", "2000", "--out", str(out), "--workers", str(workers), *TINY]) == 0
    return [[json.loads(line) for line in (run.path / "metrics.jsonl").read_text().splitlines()]
            for run in find_runs(out)]


def test_a_tiny_real_benchmark_on_the_pendulum_suite(tmp_path, monkeypatch):
    """Two runs of the real trainer, the report, then the same command again: nothing retrains."""
    out = tmp_path / "bench"
    runs = _tiny_real(out, workers=1)
    assert [(r.key, r.task, r.seed) for r in find_runs(out)] == [("capo", TASK, 0), ("pg", TASK, 0)]
    for rows in runs:
        assert [r["frames"] for r in rows] == [1000, 2000] and all(r["cost_limit"] == LIMIT for r in rows)
        assert all(r["return_mean"] is not None and r["wall_time_s"] > 0 for r in rows)  # 200-step episodes end
    results = json.loads((out / "results.json").read_text())
    assert [r["key"] for r in results["tasks"][TASK]["table"]] == ["capo", "pg"]
    assert results["runs"][0]["final_return"] == runs[0][-1]["return_mean"]  # 2 rows: the window is the last one
    assert (out / f"{TASK}_curves.png").exists() and "| CAPO | capo-rl | 1 |" in (out / "results.md").read_text()

    def no_training(cfg):
        raise AssertionError(f"{cfg.run_dir} trained again")

    monkeypatch.setattr(suite_runs, "train_recovering", no_training)
    assert main([*BASE, "--steps", "2000", "--out", str(out), *TINY]) == 0


@pytest.mark.slow
def test_two_workers_give_the_same_runs(tmp_path):
    """Runs in two spawned workers (one torch thread each, no per-run bars) equal the sequential ones (~40 s)."""
    timing = ("wall_time_s", "collect_time_s", "update_time_s")
    sequential, parallel = _tiny_real(tmp_path / "one", 1), _tiny_real(tmp_path / "two", 2)
    strip = [[{k: v for k, v in r.items() if k not in timing} for r in rows] for rows in sequential + parallel]
    assert strip[:2] == strip[2:]


def test_an_unfinished_peer_folder_is_left_alone(tmp_path, monkeypatch, capsys):
    """OmniSafe cannot resume (and may be running in the background): its refusal is reported, the rest goes on."""

    def run_omnisafe(algo, env_id, seed, steps, steps_per_epoch, cost_limit, out, python=None, env_kwargs=None,
                     native_env_id=None):
        raise ValueError(f"out={out!r} is not empty and has no summary.json (an unfinished run?)")

    fake = types.SimpleNamespace(run_omnisafe=run_omnisafe, PEER_ALGOS={"cpo": "CPO"},
                                 find_omnisafe_python=lambda python=None: "/opt/omnisafe/bin/python")
    monkeypatch.setitem(sys.modules, "capo_rl.benchmarks.peer.omnisafe", fake)
    calls: list = []
    monkeypatch.setattr(suite_runs, "train_recovering", fake_train(calls))
    assert main([*BASE, "--algos", "cpo", "--steps", "1000", "--out", str(tmp_path), "--peer", "omnisafe", *TINY]) == 0
    assert len(calls) == 1 and "OmniSafe run not made: out=" in capsys.readouterr().err


def test_a_run_the_trainer_refuses_is_one_line(tmp_path, monkeypatch, capsys):
    def refuse(cfg):
        raise ValueError(f"cannot resume {cfg.run_dir!r}: its config differs in ['hidden']")

    monkeypatch.setattr(suite_runs, "train_recovering", refuse)
    assert main([*BASE, "--algos", "pg", "--steps", "1000", "--out", str(tmp_path), *TINY]) == 2
    lines = capsys.readouterr().err.splitlines()  # the bar over the runs, then the one line
    assert lines[-1].startswith("capo-rl: error: cannot resume") and "Traceback" not in "".join(lines)


def test_the_navigation_suite_runs_its_peer_on_the_original_env_and_says_so(tmp_path):
    """``--suite navigation``: our ``capo_rl/Safety*-v0`` ports, OmniSafe on Safety-Gymnasium's own ids, and the
    table's library column names the original env the peer trained on."""
    from capo_rl.benchmarks.suite import report
    from capo_rl.benchmarks.suite.runs import peer_plan
    from capo_rl.benchmarks.suite.suites import SUITES, resolve_tasks

    nav = SUITES["navigation"]
    tasks = resolve_tasks(nav, None)
    assert [t.env_id for t in tasks] == ["capo_rl/SafetyPointGoal1-v0", "capo_rl/SafetyCarGoal1-v0"]
    assert (nav.cost_limit, nav.episode_steps, len(nav.tasks)) == (25.0, 1000, 18)
    jobs = peer_plan(nav, tasks, 20000, 1, tmp_path)
    assert {(j.algo, j.env_id, j.native_env_id) for j in jobs} == {
        (a, f"capo_rl/Safety{t}-v0", f"Safety{t}-v0") for a in ("cpo", "ppo_lag") for t in ("PointGoal1", "CarGoal1")}
    assert all(j.steps == 20000 and j.steps_per_epoch == 10000 for j in jobs)
    row = {"key": "omnisafe_cpo", "library": "OmniSafe"}
    runs = [{"key": "omnisafe_cpo", "task": "PointGoal1", "peer": {"native_env_id": "SafetyPointGoal1-v0",
             "versions": {"omnisafe": "0.5.0", "safety-gymnasium": "1.0.0"}}}]
    assert report._library(row, runs, "PointGoal1") == (
        "OmniSafe 0.5.0 on the original `SafetyPointGoal1-v0` (Safety-Gymnasium 1.0.0)")
    with pytest.raises(ValueError, match="no navigation task 'PointGoal3'"):
        nav.env_id("PointGoal3")
