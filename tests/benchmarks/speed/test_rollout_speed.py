"""The training-speed benchmark: its rows, their physical order, its files and its argument errors."""

from __future__ import annotations

import json

import pytest

from capo_rl.benchmarks.speed import rollout_speed

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def test_one_small_run_writes_the_table_the_json_and_the_plot(tmp_path, capsys):
    assert rollout_speed.main(["--out", str(tmp_path), "--tasks", "HalfCheetah", "--envs", "1,2", "--iterations", "2",
                               "--steps", "1000", "--loop-steps", "400"]) == 0
    result = json.loads((tmp_path / "rollout_speed.json").read_text())["results"]["HalfCheetah"]
    rows = result["rows"]
    assert [(r["collector"], r["num_envs"], r["steps_per_iteration"]) for r in rows] == [
        ("torchrl", 1, 1000), ("vector", 1, 1000), ("vector", 2, 2000)]  # raised to N * T (T = 1000)
    bare, naive = result["bare_steps_per_s"], result["naive_steps_per_s"]
    assert naive < bare  # the MLP call adds work to every step
    for r in rows:
        # the trainer never beats the plain loop, and an iteration is its collection plus an update
        assert 0 < r["iteration_steps_per_s"] < r["collect_steps_per_s"] < bare
        assert r["collect_vs_bare"] == pytest.approx(r["collect_steps_per_s"] / bare)
    text = (tmp_path / "rollout_speed.md").read_text()
    assert "| vector | 2 | 2000 |" in text and "bare `env.step` loop" in text and text in capsys.readouterr().out
    assert (tmp_path / "rollout_speed.png").read_bytes()[:8] == PNG_SIGNATURE


@pytest.mark.parametrize("argv, message", [
    (["--tasks", "Walker"], "--tasks='Walker': each must be one of"),
    (["--envs", "0,2"], "--envs=0,2 must be integers >= 1"),
    (["--envs", "two"], "--envs='two' must be comma-separated integers"),
    (["--iterations", "1"], "--iterations=1 >= 2"),
])
def test_bad_arguments_fail_with_one_line_naming_the_value(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        rollout_speed.main(["--out", str(tmp_path / "never"), *argv])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


def test_the_quick_preset_row_times_the_main_jobs_own_training_run(tmp_path):
    row = rollout_speed.quick_preset_rate(tmp_path, iterations=2)
    assert row["steps_per_iteration"] == 100  # I = 5 episodes of 20 frames
    assert 0 < row["iteration_steps_per_s"] < row["collect_steps_per_s"]
    assert (tmp_path / "runs" / "capo" / "lumbar_2" / "seed0" / "metrics.jsonl").exists()
