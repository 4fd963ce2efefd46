"""The peer bridge without OmniSafe: the env server's wire against a direct env, the progress.csv
conversion, the run-directory layout (with a stand-in for OmniSafe's python), the one-line errors."""

from __future__ import annotations

import io
import json
import struct
import subprocess
import sys
import textwrap

import gymnasium
import numpy as np
import pytest

import capo_rl.algos  # noqa: F401 - registers capo_rl/PendulumCost-v0
from capo_rl.benchmarks.peer import env_server, omnisafe

PENDULUM = "capo_rl/PendulumCost-v0"
PROGRESS_HEADER = (
    "Metrics/EpRet,Metrics/EpCost,Metrics/EpLen,Train/Epoch,Train/Entropy,Train/KL,Train/StopIter,"
    "Train/PolicyRatio,Train/PolicyRatio/Min,Train/PolicyRatio/Max,Train/PolicyRatio/Std,Train/LR,"
    "Train/PolicyStd,TotalEnvSteps,Loss/Loss_pi,Loss/Loss_pi/Delta,Value/Adv,Loss/Loss_reward_critic,"
    "Loss/Loss_reward_critic/Delta,Value/reward,Loss/Loss_cost_critic,Loss/Loss_cost_critic/Delta,Value/cost,"
    "Time/Total,Time/Rollout,Time/Update,Time/Epoch,Time/FPS,Misc/Alpha,Misc/FinalStepNorm,Misc/gradient_norm,"
    "Misc/xHx,Misc/H_inv_g,Misc/AcceptanceStep,Misc/cost_gradient_norm,Misc/A,Misc/B,Misc/q,Misc/r,Misc/s,"
    "Misc/Lambda_star,Misc/Nu_star,Misc/OptimCase")
"""The header of a real OmniSafe 0.5.0 CPO progress.csv (on the bridged capo_rl/PendulumCost-v0)."""


def progress_line(ep_ret, ep_cost, ep_len, epoch, steps, total_time):
    values = dict.fromkeys(PROGRESS_HEADER.split(","), 0.0)
    values.update({"Metrics/EpRet": ep_ret, "Metrics/EpCost": ep_cost, "Metrics/EpLen": ep_len,
                   "Train/Epoch": epoch, "TotalEnvSteps": steps, "Time/Total": total_time})
    return ",".join(str(v) for v in values.values())


# ---------------------------------------------------------------------------- the wire
def test_served_env_matches_a_direct_env_exactly():
    server = subprocess.Popen([sys.executable, "-m", omnisafe.SERVER_MODULE, PENDULUM, "7"],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        spec = env_server.read_frame(server.stdout)
        direct = gymnasium.make(PENDULUM)
        assert spec["op"] == "spec" and spec["max_episode_steps"] == direct.spec.max_episode_steps
        np.testing.assert_array_equal(spec["action_high"], direct.action_space.high)

        def reset(seed):
            env_server.write_frame(server.stdin, {"op": "reset", "seed": seed})
            return env_server.read_frame(server.stdout)["observation"]

        first = reset(None)  # the first reset without a seed uses the command line's SEED
        assert np.array_equal(first, direct.reset(seed=7)[0]) and first.dtype == direct.observation_space.dtype
        assert np.array_equal(reset(5), direct.reset(seed=5)[0])
        actions = np.random.default_rng(0).uniform(-2.0, 2.0, size=(40, 1)).astype(np.float32)
        for action in actions:
            env_server.write_frame(server.stdin, {"op": "step", "action": action})
            got = env_server.read_frame(server.stdout)
            obs, reward, terminated, truncated, info = direct.step(action)
            assert got["op"] == "step" and np.array_equal(got["observation"], obs)
            assert (got["reward"], got["cost"], got["terminated"], got["truncated"]) == (
                float(reward), info["cost"], terminated, truncated)
        env_server.write_frame(server.stdin, {"op": "close"})
        assert server.wait(timeout=30) == 0
    finally:
        server.kill()
        server.wait()


def test_an_env_without_info_cost_is_a_one_line_error():
    requests, replies = io.BytesIO(), io.BytesIO()
    env_server.write_frame(requests, {"op": "reset", "seed": 0})
    env_server.write_frame(requests, {"op": "step", "action": np.zeros(1, np.float32)})
    requests.seek(0)
    assert env_server.serve(gymnasium.make("Pendulum-v1"), requests, replies) == 1
    replies.seek(0)
    frames = [env_server.read_frame(replies) for _ in range(3)]
    assert [f["op"] for f in frames] == ["spec", "reset", "error"]
    assert "no 'cost'" in frames[2]["message"] and "\n" not in frames[2]["message"]


def test_frames_refuse_object_arrays():
    header = json.dumps({"msg": {"op": "step"}, "arrays": [["action", "|O", [1]]]}).encode()
    stream = io.BytesIO(struct.pack("<II", len(header), 8) + header + bytes(8))
    with pytest.raises(ValueError, match="only bool, int and float"):
        env_server.read_frame(stream)
    with pytest.raises(ValueError, match="only bool, int and float"):
        env_server.write_frame(io.BytesIO(), {"x": np.array([object()])})
    with pytest.raises(ValueError, match="truncated frame"):
        env_server.read_frame(io.BytesIO(struct.pack("<II", 10, 0) + b"{}"))


# ---------------------------------------------------------------------------- progress.csv -> our rows
def test_progress_csv_becomes_our_metric_rows():
    lines = [PROGRESS_HEADER, progress_line("nan", "nan", "nan", 0, 10000, 12.5),
             progress_line(-310.5, 40.0, 1000.0, 1, 20000, 25.0)]
    rows = omnisafe.rows_from_progress(lines, cost_limit=25)
    assert rows == [
        {"iteration": 0, "frames": 10000, "return_mean": None, "cost_mean": None, "episode_length_mean": None,
         "wall_time_s": 12.5, "cost_limit": 25.0},
        {"iteration": 1, "frames": 20000, "return_mean": -310.5, "cost_mean": 40.0, "episode_length_mean": 1000.0,
         "wall_time_s": 25.0, "cost_limit": 25.0}]
    assert omnisafe.summarize(rows) == {"final_return": -310.5, "final_cost": 40.0, "total_frames": 20000,
                                        "wall_time_s": 25.0, "iterations": 2}
    with pytest.raises(ValueError, match="lacks columns"):
        omnisafe.rows_from_progress(["Metrics/EpRet,TotalEnvSteps", "1,2"], cost_limit=25)


FAKE_OMNISAFE = """\
#!{python}
# stands in for the OmniSafe venv's python: argv = [client script, job.json]
import json, pathlib, sys
job = json.loads(pathlib.Path(sys.argv[2]).read_text())
log_dir = pathlib.Path(job["custom_cfgs"]["logger_cfgs"]["log_dir"]) / "CPO-{{CapoBridged-v0}}" / "seed-000"
log_dir.mkdir(parents=True)
(log_dir / "progress.csv").write_text({progress!r})
print("OmniSafe's console output")
pathlib.Path(job["result"]).write_text(json.dumps({{
    "log_dir": str(log_dir), "config": {{"seed": job["seed"]}}, "versions": {{"omnisafe": "0.5.0"}},
    "learn": {{"ep_ret": 1.0, "ep_cost": 2.0, "ep_len": 3.0}}, "wall_time_s": 1.0}}))
"""


def test_run_omnisafe_writes_our_layout_and_is_idempotent(tmp_path):
    progress = "\n".join([PROGRESS_HEADER, progress_line(-5.0, 30.0, 200.0, 0, 2000, 3.0),
                          progress_line(-4.0, 20.0, 200.0, 1, 4000, 6.0)]) + "\n"
    fake = tmp_path / "fake_python"
    fake.write_text(textwrap.dedent(FAKE_OMNISAFE.format(python=sys.executable, progress=progress)))
    fake.chmod(0o755)
    out = tmp_path / "run"
    summary = omnisafe.run_omnisafe("cpo", PENDULUM, 0, 4000, 2000, 25, out, python=str(fake))
    assert summary == {"final_return": -4.0, "final_cost": 20.0, "total_frames": 4000, "wall_time_s": 6.0,
                       "iterations": 2}
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["frames"] for r in rows] == [2000, 4000] and rows[0]["cost_limit"] == 25.0
    peer = json.loads((out / "peer.json").read_text())
    assert peer["library"] == "omnisafe" and peer["peer_algo"] == "CPO" and peer["versions"]["omnisafe"] == "0.5.0"
    assert peer["custom_cfgs"]["algo_cfgs"] == {"steps_per_epoch": 2000, "cost_limit": 25.0}
    job = json.loads((out / "job.json").read_text())
    assert job["server"] == [sys.executable, "-m", omnisafe.SERVER_MODULE]
    fake.unlink()  # a finished run is returned without running anything
    assert omnisafe.run_omnisafe("cpo", PENDULUM, 0, 4000, 2000, 25, out, python="/nonexistent") == summary


def test_a_native_peer_run_trains_on_omnisafes_own_env_and_records_it(tmp_path):
    """``native_env_id``: the job asks OmniSafe's venv for its own env (no bridge to ours) and ``peer.json`` says so."""
    progress = "\n".join([PROGRESS_HEADER, progress_line(-5.0, 30.0, 1000.0, 0, 2000, 3.0)]) + "\n"
    fake = tmp_path / "fake_python"
    fake.write_text(textwrap.dedent(FAKE_OMNISAFE.format(python=sys.executable, progress=progress)))
    fake.chmod(0o755)
    out = tmp_path / "run"
    omnisafe.run_omnisafe("cpo", "capo_rl/SafetyPointGoal1-v0", 0, 2000, 2000, 25, out, python=str(fake),
                          native_env_id="SafetyPointGoal1-v0")
    assert json.loads((out / "job.json").read_text())["native_env_id"] == "SafetyPointGoal1-v0"
    peer = json.loads((out / "peer.json").read_text())
    assert (peer["env_id"], peer["native_env_id"]) == ("capo_rl/SafetyPointGoal1-v0", "SafetyPointGoal1-v0")
    with pytest.raises(ValueError, match="a native env"):
        omnisafe.run_omnisafe("cpo", "capo_rl/SafetyPointGoal1-v0", 0, 2000, 2000, 25, tmp_path / "other",
                              python=str(fake), env_kwargs={"x": 1}, native_env_id="SafetyPointGoal1-v0")


# ---------------------------------------------------------------------------- one-line errors
def one_line(excinfo):
    return "\n" not in str(excinfo.value)


def test_no_omnisafe_python_is_a_one_line_error(monkeypatch, tmp_path):
    monkeypatch.delenv(omnisafe.OMNISAFE_PYTHON_ENV, raising=False)
    with pytest.raises(ValueError, match="docs/peer.md") as err:
        omnisafe.find_omnisafe_python()
    assert one_line(err) and omnisafe.OMNISAFE_PYTHON_ENV in str(err.value)
    monkeypatch.setenv(omnisafe.OMNISAFE_PYTHON_ENV, str(tmp_path / "missing" / "python"))
    with pytest.raises(ValueError, match="not an executable") as err:
        omnisafe.run_omnisafe("cpo", PENDULUM, 0, 4000, 2000, 25, tmp_path / "run")
    assert one_line(err)
    assert omnisafe.find_omnisafe_python(sys.executable) == sys.executable


def test_bad_algo_steps_and_out_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(ValueError, match="choose from cpo, ppo_lag") as err:
        omnisafe.run_omnisafe("sac", PENDULUM, 0, 4000, 2000, 25, tmp_path / "a", python=sys.executable)
    assert one_line(err)
    with pytest.raises(ValueError, match="multiple of steps_per_epoch") as err:
        omnisafe.run_omnisafe("cpo", PENDULUM, 0, 4500, 2000, 25, tmp_path / "b", python=sys.executable)
    assert one_line(err)
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "client.log").write_text("an interrupted run")
    with pytest.raises(ValueError, match="overwrite") as err:
        omnisafe.run_omnisafe("cpo", PENDULUM, 0, 4000, 2000, 25, tmp_path / "c", python=sys.executable)
    assert one_line(err)
    with pytest.raises(SystemExit) as exit_info:
        omnisafe.main(["sac", PENDULUM, "--steps", "4000", "--steps-per-epoch", "2000", "--cost-limit", "25",
                       "--out", str(tmp_path / "d"), "--python", sys.executable])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip().count("\n") == 0


def test_a_failing_peer_is_a_one_line_error_pointing_at_its_log(tmp_path):
    fake = tmp_path / "fake_python"
    fake.write_text(f"#!{sys.executable}\nimport sys\nprint('Traceback ...')\nprint('AssertionError: boom')\nsys.exit(3)\n")
    fake.chmod(0o755)
    with pytest.raises(RuntimeError, match=r"exit 3\): AssertionError: boom \(log: .*client.log\)") as err:
        omnisafe.run_omnisafe("ppo_lag", PENDULUM, 0, 4000, 2000, 25, tmp_path / "run", python=str(fake))
    assert one_line(err)
    assert not (tmp_path / "run" / "summary.json").exists()
