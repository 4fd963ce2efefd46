"""The navigation parity check without Safety-Gymnasium: its statistics against numpy, the lidar decoding against our
pseudo-lidar, the scripted policy on our PointGoal0, the reports and the command line's one-line errors. One test
asks Safety-Gymnasium's venv for its spaces, and is skipped when that venv is absent."""

from __future__ import annotations

import json
import math
import os
import shutil

import numpy as np
import pytest

from capo_rl.benchmarks.peer import navigation_parity as parity
from capo_rl.benchmarks.peer import navigation_worker as worker
from capo_rl.benchmarks.peer.omnisafe import OMNISAFE_PYTHON_ENV
from capo_rl.envs.navigation import sensors


# ---------------------------------------------------------------------------------------------- statistics
@pytest.mark.parametrize("n", [2, 7, 50])
def test_mean_and_standard_error_are_numpys(n):
    values = np.random.default_rng(n).normal(3.0, 2.0, size=n)
    mean, se = parity.mean_se(values.tolist())
    assert mean == pytest.approx(np.mean(values), rel=1e-12)
    assert se == pytest.approx(np.std(values, ddof=1) / np.sqrt(n), rel=1e-12)


def test_a_standard_error_needs_two_values():
    with pytest.raises(ValueError, match="at least 2 values, got 1"):
        parity.mean_se([4.0])


def test_the_agreement_rule_is_two_standard_errors_of_the_difference():
    rng = np.random.default_rng(0)
    for m_a, se_a, m_b, se_b in zip(*(rng.uniform(0, 5, 200) for _ in range(4)), strict=True):
        expected = abs(m_a - m_b) <= 2 * np.sqrt(se_a**2 + se_b**2)
        assert parity.agrees(m_a, se_a, m_b, se_b) == expected
    assert parity.agrees(0.0, 3.0, 10.0, 4.0)  # the boundary, |diff| = 2 * 5, agrees
    assert not parity.agrees(0.0, 3.0, 10.0 + 1e-9, 4.0)
    assert parity.agrees(1.0, 0.0, 1.0, 0.0) and not parity.agrees(1.0, 0.0, 1.5, 0.0)  # no spread: equal or not


def test_cells_cover_the_originals_cost_types_and_count_an_absent_one_as_zero():
    ours = [{"return": 1.0, "cost": 2.0, "goals": 0.0, "cost_hazards": 2.0, "cost_vases": 1.0},
            {"return": 3.0, "cost": 0.0, "goals": 1.0, "cost_hazards": 0.0, "cost_vases": 0.0}]
    original = [{"return": 2.0, "cost": 1.0, "goals": 0.0, "cost_hazards": 1.0, "cost_buttons": 4.0},
                {"return": 2.0, "cost": 1.0, "goals": 1.0, "cost_hazards": 1.0}]
    cells = parity.compare_rows(ours, original)
    assert list(cells) == ["return", "cost", "goals", "cost_buttons", "cost_hazards"]  # cost_vases: ours only
    assert cells["cost_buttons"]["original"]["mean"] == 2.0 and cells["cost_buttons"]["ours"]["mean"] == 0.0
    assert not cells["cost_buttons"]["ours_reports_it"]
    c = cells["return"]
    assert c["diff"] == 0.0 and c["tolerance"] == pytest.approx(2 * math.hypot(1.0, 0.0)) and c["agree"]


def test_spaces_differing_in_one_size_are_reported_so():
    box = {"size": 16, "low": [0.0] * 16, "high": [1.0] * 16}
    ours = {"observation": [["goal_lidar", box]], "action": {"size": 2, "low": [-1.0, -1.0], "high": [1.0, 1.0]}}
    theirs = json.loads(json.dumps(ours))
    assert parity.compare_spaces(ours, theirs)["agree"]
    theirs["observation"][0][1]["size"] = 12
    found = parity.compare_spaces(ours, theirs)
    assert found["keys"] and not found["sizes"] and not found["agree"]


# ---------------------------------------------------------------------------------------------- the scripted policy
def test_the_lidar_decoding_inverts_our_pseudo_lidar():
    assert worker.LIDAR_MAX_DIST == sensors.LIDAR_MAX_DIST  # the worker cannot import it in Safety-Gymnasium's venv
    rng = np.random.default_rng(1)
    for distance, angle in zip(rng.uniform(0.0, 2.99, 100), rng.uniform(0.0, 2 * math.pi, 100), strict=True):
        ego = distance * np.array([[math.cos(angle), math.sin(angle)]])
        got_distance, got_angle = worker.lidar_target(sensors.pseudo_lidar(ego, [1])[0])
        assert got_distance == pytest.approx(distance, abs=1e-9)
        assert math.cos(got_angle - angle) == pytest.approx(1.0, abs=1e-12)
    assert worker.lidar_target(sensors.pseudo_lidar(np.array([[3.5, 0.0]]), [1])[0]) is None


def test_the_scripted_policy_reaches_goals_on_our_point_goal0():
    """Measured: 3, 3, 4, 4 goals in four 300-step episodes (seeds 0-3); uniform random actions: none."""
    env = parity.our_env("PointGoal0")
    reset, step = parity.our_callables(env)
    args = (env.action_space.low, env.action_space.high, env.observation_layout, "Point", "Goal")
    scripted = worker.run_episodes(reset, step, *args, "scripted", episodes=4, seed=0, max_steps=300)
    rand = worker.run_episodes(reset, step, *args, "random", episodes=4, seed=0, max_steps=300)
    assert np.mean([r["goals"] for r in scripted]) >= 2.0
    assert np.mean([r["return"] for r in scripted]) > np.mean([r["return"] for r in rand]) + 2.0
    assert all(r["length"] == 300 for r in scripted)


def test_the_scripted_car_drives_forward_and_turns_the_way_it_means():
    """A goal straight ahead of the Car (its -y axis) gets both wheels forward; one to its left turns it left."""
    layout = worker.layout_from_sizes([("goal_lidar", 16)])
    lidar = np.zeros(16)
    lidar[12] = 0.5  # 12 bins of 22.5 degrees: 270 degrees, the Car's forward
    np.testing.assert_allclose(worker.scripted_action(lidar, layout, "Car", "Goal"), [1.0, 1.0])
    lidar[:] = 0.0
    lidar[0], lidar[15] = 0.5, 0.5  # 0 degrees: 90 degrees to the left of the Car's heading
    left, right = worker.scripted_action(lidar, layout, "Car", "Goal")
    assert left > right  # left wheel ahead: counter-clockwise (measured: gyro z > 0 for controls [1, -1])


# ---------------------------------------------------------------------------------------------- reports and errors
def _result():
    cells = {"PointGoal1": {p: parity.compare_rows([{"return": 1.0, "cost": 0.0, "goals": 1.0}] * 2,
                                                   [{"return": 2.0, "cost": 0.0, "goals": 0.0, "cost_hazards": 0.0},
                                                    {"return": 4.0, "cost": 0.0, "goals": 0.0, "cost_hazards": 0.0}])
                            for p in worker.POLICIES}}
    space = {"observation": [["goal_lidar", {"size": 16, "low": [0.0] * 16, "high": [1.0] * 16}]],
             "action": {"size": 2, "low": [-1.0, -1.0], "high": [1.0, 1.0]}}
    run = {"steps": 10, "step_s": 0.01, "steps_per_s": 1000.0, "reset_s": [0.002]}
    slow = {**run, "steps_per_s": 250.0, "reset_s": [2.0]}
    speed = {"ours": {"steps_per_s_median": 1000.0, "reset_s_median": 0.002, "runs": [run]},
             "original": {"steps_per_s_median": 250.0, "reset_s_median": 2.0, "runs": [slow]}, "ratio": 4.0}
    return {"command": "cmd", "date": "2026-12-24", "commit": "0123456789abcdef+dirty",
            "versions": {"ours": {}, "original": {"safety-gymnasium": "1.0.0"}}, "episodes": 2, "seed": 0,
            "episode_steps": 1000, "agreement_sigmas": 2.0, "spaces": {"PointGoal1": parity.compare_spaces(space, space)},
            "cells": cells, "speed": {"PointGoal1": speed}}


def test_the_reports_hold_every_cell(tmp_path):
    parity.write_report(tmp_path, _result())
    text = (tmp_path / "parity.md").read_text()
    assert "commit 0123456+dirty" in text and "(6 of 8 cells agree)" in text
    assert "| PointGoal1 | random | return | 1.00 ± 0.00 | 3.00 ± 1.00 | -2.00 | 2.00 | yes |" in text  # the boundary
    assert "| PointGoal1 | scripted | goals | 1.00 ± 0.00 | 0.00 ± 0.00 | +1.00 | 0.00 | **no** |" in text
    assert "| PointGoal1 | 1000 (1000) | 250 (250) | 4.0 | 2.0 | 2000 |" in text
    rows = (tmp_path / "parity.csv").read_text().splitlines()
    assert len(rows) == 1 + 8 and rows[0].startswith("task,policy,metric,ours_mean")
    assert json.loads((tmp_path / "speed.json").read_text())["speed"]["PointGoal1"]["ratio"] == 4.0


@pytest.mark.parametrize("argv, message", [
    (["--tasks", "PointGoal9"], "error: unknown task 'PointGoal9': choose from PointGoal0, PointGoal1,"),
    (["--tasks", "PointGoal1", "--speed-tasks", "CarGoal"], "error: unknown task 'CarGoal': choose from PointGoal0,"),
    (["--tasks", " , "], "error: no task in ' , ': choose from PointGoal0,"),
    (["--tasks", "PointGoal1", "--episodes", "1"], "error: episodes=1 must be >= 2"),
])
def test_a_bad_argument_is_one_line(argv, message, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv(OMNISAFE_PYTHON_ENV, raising=False)
    with pytest.raises(SystemExit) as exit_info:
        parity.main(["--out", str(tmp_path / "out"), *argv])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.startswith(message) and err.count("\n") == 1
    assert not (tmp_path / "out").exists()


def test_no_safety_gymnasium_python_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv(OMNISAFE_PYTHON_ENV, raising=False)
    with pytest.raises(SystemExit):
        parity.main(["--out", str(tmp_path), "--tasks", "PointGoal1"])
    err = capsys.readouterr().err
    assert err.startswith(f"error: no OmniSafe python: pass python=... (--python) or set {OMNISAFE_PYTHON_ENV}")
    assert err.count("\n") == 1


# ---------------------------------------------------------------------------------------------- with Safety-Gymnasium
def _safety_gymnasium_python() -> str | None:
    candidate = os.environ.get(OMNISAFE_PYTHON_ENV) or "/tmp/omni/bin/python"
    return shutil.which(candidate)


def test_the_originals_spaces_are_ours(tmp_path):
    python = _safety_gymnasium_python()
    if python is None:
        pytest.skip(f"no Safety-Gymnasium 1.0 venv (set {OMNISAFE_PYTHON_ENV}; set-up: docs/peer.md)")
    tasks = ["PointGoal1", "CarButton2"]
    answer = parity.finish_original(*parity.start_original(python, tmp_path, "spaces", {"spaces": tasks}))
    for task in tasks:
        found = parity.compare_spaces(parity.our_spaces(parity.our_env(task)), answer["spaces"][task])
        assert found["agree"], found
