"""Sweeps survive what breaks: a worker killed with SIGKILL, a killed driver, corrupt run files, an unwritable folder.

The kills are real (``os.kill(pid, SIGKILL)`` on real worker processes); the only simulated fault is the full
disk (``shutil.disk_usage`` reports too little free space), which this machine cannot produce without root mounts.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from capo_rl.algos.cli import main
from capo_rl.algos.config import config_for
from capo_rl.algos.trainer import CorruptRunError, read_rows, train, train_recovering
from capo_rl.benchmarks import workers
from capo_rl.benchmarks.paper import pipeline as rp

ROOT = Path(__file__).resolve().parents[2]
PENDULUM = "capo_rl/PendulumCost-v0"
TINY_RUN = ["trajectories_per_iteration=1", "max_episode_steps=10", "hidden=8"]
TIMING = ("wall_time_s", "collect_time_s", "update_time_s")


def _numbers(rows: list[dict]) -> list[dict]:
    """A run's rows without its timings (the only fields that differ between two identical runs)."""
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


# ---------------------------------------------------------------------------- a worker killed with SIGKILL
def _die_once(job: tuple[str, int]) -> int:
    """Square ``n``; the first time job ``n == 1`` runs, its worker kills itself with SIGKILL (a marker file remembers)."""
    marker, n = job
    if n == 1 and not Path(marker).exists():
        Path(marker).write_text("killed")
        os.kill(os.getpid(), signal.SIGKILL)
    return n * n


def test_a_worker_killed_with_sigkill_is_replaced_and_every_job_finishes(tmp_path, capsys):
    marker = str(tmp_path / "killed")
    assert workers.map_jobs(_die_once, [(marker, n) for n in range(4)], workers=2, progress=False) == [0, 1, 4, 9]
    assert Path(marker).exists()  # the kill did happen
    err = capsys.readouterr().err
    assert err.count("capo-rl: warning: a worker process died") == 1 and "resume from their last checkpoints" in err


def _always_die(_: int) -> int:
    os.kill(os.getpid(), signal.SIGKILL)
    return 0


def test_workers_that_keep_dying_end_in_one_clear_error(monkeypatch):
    monkeypatch.setattr(workers, "MAX_POOL_RESTARTS", 1)
    with pytest.raises(RuntimeError, match=r"worker processes died 2 times .*rerun the same command to resume"):
        workers.map_jobs(_always_die, [0, 1], workers=2, progress=False)


def _pid(_: int) -> int:
    return os.getpid()


def test_a_worker_pool_block_keeps_its_processes_and_replaces_a_killed_one(tmp_path, capsys):
    """The sweep's runs and scans share their workers (``worker_pool``); a worker killed inside the block is
    replaced as outside it, and the next call runs in the replacement processes."""
    marker = str(tmp_path / "killed")
    with workers.worker_pool(2):
        first = workers.map_jobs(_pid, range(4), workers=2, progress=False)
        second = workers.map_jobs(_pid, range(4), workers=2, progress=False, order=[3, 2, 1, 0])
        assert workers.map_jobs(_die_once, [(marker, n) for n in range(4)], workers=2, progress=False) == [0, 1, 4, 9]
        after = workers.map_jobs(_pid, range(2), workers=2, progress=False)
    assert len(set(first) | set(second)) <= 2  # no new processes for the second call
    assert set(after).isdisjoint(first) and os.getpid() not in after
    assert capsys.readouterr().err.count("capo-rl: warning: a worker process died") == 1
    assert not workers._SHARED  # the block closed its pool


def test_an_order_changes_the_submission_not_the_results():
    assert workers.map_jobs(abs, [-1, -2, -3], workers=1, progress=False, order=[2, 0, 1]) == [1, 2, 3]
    with pytest.raises(ValueError, match="order must list each of the 3 job indices once"):
        workers.map_jobs(abs, [-1, -2, -3], workers=1, progress=False, order=[0, 0, 1])


KILL_PRESET = rp.Preset("kill", locations=("lumbar_2",), variants=("capo", "pg"), seeds=(0,), iterations=8,
                        trajectories=1, episode_frames=4, scan_speed=0.05, scan_range=(0.10, 0.16), stages=2,
                        cobb_phantoms=())
DRIVER = ("import sys; from capo_rl.benchmarks.paper import pipeline as rp; "
          "from tests.benchmarks.test_faults import KILL_PRESET; "
          "rp.train_all(KILL_PRESET, sys.argv[1], workers=int(sys.argv[2]))")


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(c) for c in path.read_text().split()] if path.exists() else []


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="finds the worker processes through /proc")
def test_a_sweep_with_a_worker_killed_mid_run_completes_with_the_rows_of_an_uninterrupted_one(tmp_path):
    reference, killed = tmp_path / "reference", tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}", "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-c", DRIVER, str(reference), "1"], check=True, env=env, capture_output=True)
    driver = subprocess.Popen([sys.executable, "-c", DRIVER, str(killed), "2"], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    victim, deadline = None, time.monotonic() + 300
    while victim is None and time.monotonic() < deadline and driver.poll() is None:
        started = [p for p in killed.glob("runs/*/*/seed0/checkpoint.pt") if not (p.parent / "summary.json").exists()]
        if started:  # a run is past its first update and not finished: kill a worker now
            spawned = [c for c in _children(driver.pid) if "spawn_main" in _cmdline(c)]
            if spawned:
                victim = spawned[0]
                os.kill(victim, signal.SIGKILL)
        time.sleep(0.02)
    _, err = driver.communicate(timeout=600)
    assert victim is not None, "no run was caught mid-way: the kill did not happen"
    assert driver.returncode == 0, err
    assert "a worker process died" in err
    for run in reference.glob("runs/*/*/seed0"):
        twin = killed / run.relative_to(reference)
        assert (twin / "summary.json").exists(), twin
        assert _numbers(read_rows(twin)) == _numbers(read_rows(run)), twin  # resumed: the same rows


def _report_and_wait(job: tuple[str, int]) -> int:
    """Write this worker's pid to ``folder/<n>``, then wait far longer than the test (a run still training)."""
    folder, n = job
    Path(folder, str(n)).write_text(str(os.getpid()))
    time.sleep(600)
    return n


ORPHANING_DRIVER = """
import sys
from capo_rl.benchmarks import workers
from tests.benchmarks.test_faults import _report_and_wait
workers.map_jobs(_report_and_wait, [(sys.argv[1], n) for n in range(2)], workers=2, progress=False)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not yet reaped by its new parent) is gone too
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def test_the_workers_of_a_killed_driver_exit_with_it(tmp_path):
    """SIGKILL to the sweep's process: its two spawned workers, each in the middle of a job, exit within a few of
    their parent checks (``workers.PARENT_POLL_S``) instead of training on."""
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}", "OMP_NUM_THREADS": "1"}
    driver = subprocess.Popen([sys.executable, "-c", ORPHANING_DRIVER, str(tmp_path)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while len(list(tmp_path.iterdir())) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    pids = [int(p.read_text()) for p in tmp_path.iterdir()]
    assert len(pids) == 2 and all(_alive(pid) for pid in pids)
    driver.send_signal(signal.SIGKILL)
    driver.wait(timeout=60)
    deadline = time.monotonic() + 5 * workers.PARENT_POLL_S
    while any(_alive(pid) for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(pid) for pid in pids)


def test_a_killed_driver_is_resumed_by_rerunning_the_same_command(tmp_path):
    out = tmp_path / "sweep"
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}", "OMP_NUM_THREADS": "1"}
    driver = subprocess.Popen([sys.executable, "-c", DRIVER, str(out), "1"], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while not list(out.glob("runs/*/*/seed0/checkpoint.pt")) and time.monotonic() < deadline:
        time.sleep(0.02)
    driver.send_signal(signal.SIGKILL)
    driver.wait(timeout=60)
    assert not all((p / "summary.json").exists() for p in out.glob("runs/*/*/seed0"))  # killed before the end
    subprocess.run([sys.executable, "-c", DRIVER, str(out), "1"], check=True, env=env, capture_output=True)
    runs = list(out.glob("runs/*/*/seed0"))
    assert len(runs) == 2 and all(len(read_rows(p)) == KILL_PRESET.iterations for p in runs)


# ---------------------------------------------------------------------------- corrupt run files
def _tiny(tmp_path: Path, name: str, iterations: int, *extra: str):
    return config_for("capo", PENDULUM, [*TINY_RUN, f"iterations={iterations}", f"out={tmp_path / name}", *extra])


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _garble_middle_line(path: Path) -> None:
    lines = path.read_text().splitlines(keepends=True)
    lines[1] = '{"iteration": 1, "return_mean": \n'
    path.write_text("".join(lines))


@pytest.mark.parametrize(("name", "damage"), [("checkpoint.pt", _truncate), ("metrics.jsonl", _garble_middle_line)])
def test_a_corrupt_run_file_is_one_line_for_train_and_restarts_cleanly_in_a_sweep(name, damage, tmp_path, capsys):
    fresh = train(_tiny(tmp_path, "fresh", 3))
    assert fresh["iterations"] == 3
    train(_tiny(tmp_path, "run", 2))
    damage(tmp_path / "run" / name)
    before = {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir()}
    capsys.readouterr()  # the progress bars of the runs above
    # capo-rl train: exit 2, one line naming the file, nothing changed
    args = ["train", "--algo", "capo", "--env", PENDULUM, "--out", str(tmp_path / "run"), *TINY_RUN, "iterations=3",
            "resume=true"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(tmp_path / "run" / name) in err[0] and "truncated or corrupt" in err[0]
    assert {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir()} == before
    # a sweep's job: the damaged run is moved aside (kept) and trained again from the start
    summary = train_recovering(_tiny(tmp_path, "run", 3, "resume=true"))
    assert summary["iterations"] == 3
    assert "moved the run to" in capsys.readouterr().err
    aside = tmp_path / "run.corrupt-1"
    assert {p.name: p.read_bytes() for p in aside.iterdir()} == before
    assert _numbers(read_rows(tmp_path / "run")) == _numbers(read_rows(tmp_path / "fresh"))


def test_a_last_row_cut_short_by_a_kill_is_redone_not_an_error(tmp_path):
    train(_tiny(tmp_path, "fresh", 3))
    train(_tiny(tmp_path, "run", 2))
    path = tmp_path / "run" / "metrics.jsonl"
    path.write_text(path.read_text() + '{"iteration": 2, "retu')  # a write the kill cut short: no newline
    assert len(read_rows(tmp_path / "run")) == 2
    train(_tiny(tmp_path, "run", 3, "resume=true"))
    assert _numbers(read_rows(tmp_path / "run")) == _numbers(read_rows(tmp_path / "fresh"))


def test_read_rows_names_the_line_that_is_not_a_row(tmp_path):
    (tmp_path / "metrics.jsonl").write_text('{"iteration": 0}\n[1, 2]\n')
    with pytest.raises(CorruptRunError, match=r"metrics.jsonl: the file is truncated or corrupt \(line 2 is not a "):
        read_rows(tmp_path)


# ---------------------------------------------------------------------------- output folders
@pytest.mark.parametrize("command", [["train", "--algo", "capo", "--env", PENDULUM], ["reproduce", "--preset", "quick"],
                                     ["benchmark", "--suite", "pendulum", "--algos", "capo", "--steps", "400"],
                                     ["train-detector"]])
def test_an_output_folder_under_a_file_is_refused_before_any_work(command, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    assert main([*command, "--out", str(blocker / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a file, not a folder" in err[0]
    assert blocker.read_text() == "not a folder"


@pytest.mark.parametrize("command", [["train", "--algo", "capo", "--env", PENDULUM], ["reproduce", "--preset", "quick"],
                                     ["benchmark", "--suite", "pendulum", "--algos", "capo", "--steps", "400"]])
def test_a_full_disk_is_refused_before_any_work(command, tmp_path, capsys, monkeypatch):
    import shutil

    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(shutil, "disk_usage", lambda _: usage._replace(free=10 * 2**20))  # simulated: 10 MiB left
    out = tmp_path / "out"
    assert main([*command, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "10.0 MiB free" in err[0] and not out.exists()


def test_rows_of_two_identical_tiny_runs_differ_only_in_their_timings(tmp_path):
    """The oracle of the kill tests: without any fault, two runs of one config write the same numbers."""
    train(_tiny(tmp_path, "a", 2))
    train(_tiny(tmp_path, "b", 2))
    a, b = read_rows(tmp_path / "a"), read_rows(tmp_path / "b")
    assert _numbers(a) == _numbers(b) and len(a) == 2
    assert json.dumps(_numbers(a)) == json.dumps(_numbers(b))
