"""The bad-input matrix: every command and the public Python APIs refuse a bad value in one line.

Each command row asserts what a user sees: exit status 2, exactly one line on stderr that starts with
``capo-rl`` and names the bad value (and what is allowed), no traceback, and no ``--out`` directory
left behind. ``test_a_bad_value_never_touches_a_finished_run`` checks that nothing already written is
overwritten. The Python rows assert a one-line ``ValueError`` naming the value.
"""

from __future__ import annotations

import math

import pytest
import torch

from capo_rl.algos.cli import main
from capo_rl.algos.config import config_for
from capo_rl.modules import GaussianPolicy
from capo_rl.objectives import CAPOLoss, CPOLoss, PPOLagLoss, TRPOLoss

PENDULUM = "capo_rl/PendulumCost-v0"
TRAIN = ["train", "--algo", "capo", "--env", PENDULUM]
STANDARD = ["train", "--algo", "cpo", "--env", PENDULUM, "--preset", "standard"]
REPRODUCE = ["reproduce", "--preset", "quick"]
BENCHMARK = ["benchmark", "--suite", "pendulum", "--algos", "capo"]
DETECTOR = ["train-detector", "--size", "small"]

ROWS = {
    # limits: negative, zero, NaN, inf
    "limit negative": ([*TRAIN, "cost_limit=-1"], "cost_limit=-1.0 must be > 0"),
    "limit zero": ([*TRAIN, "cost_limit=0"], "cost_limit=0.0 must be > 0"),
    "limit nan": ([*TRAIN, "cost_limit=nan"], "cost_limit=nan must be finite"),
    "limit inf": ([*TRAIN, "cost_limit=inf"], "cost_limit=inf must be finite"),
    "one of two limits nan": ([*TRAIN, "cost_keys=a,b", "cost_limit=1,nan"], "must be finite"),
    # the KL bound delta
    "delta zero": ([*TRAIN, "delta=0"], "delta=0.0 must be a positive finite number"),
    "delta negative": ([*TRAIN, "delta=-0.1"], "delta=-0.1 must be a positive finite number"),
    "delta nan": ([*TRAIN, "delta=nan"], "delta=nan must be a positive finite number"),
    "delta inf": ([*TRAIN, "delta=inf"], "delta=inf must be a positive finite number"),
    # learning rates
    "lr zero": (["train", "--algo", "pg", "--env", PENDULUM, "lr=0"], "lr=0.0 must be a positive finite number"),
    "lr nan": (["train", "--algo", "pg", "--env", PENDULUM, "lr=nan"], "lr=nan must be a positive finite number"),
    "lr inf": (["train", "--algo", "pg", "--env", PENDULUM, "lr=inf"], "lr=inf must be a positive finite number"),
    "lr negative": (["train", "--algo", "pg", "--env", PENDULUM, "lr=-1"], "lr=-1.0 must be a positive finite number"),
    "value lr nan": ([*STANDARD, "value_lr=nan"], "value_lr=nan"),
    # K (the inner iterations of the paper schedule are fixed; the trajectories per update I)
    "trajectories zero": ([*TRAIN, "trajectories_per_iteration=0"], "trajectories_per_iteration=0 must be >= 1"),
    "gamma above one": ([*TRAIN, "gamma=2"], "gamma=2.0 must lie in [0, 1]"),
    "gamma nan": ([*TRAIN, "gamma=nan"], "gamma=nan must lie in [0, 1]"),
    # iterations and steps
    "iterations zero": ([*TRAIN, "iterations=0"], "iterations=0 must be >= 1"),
    "iterations negative": ([*TRAIN, "iterations=-3"], "iterations=-3 must be >= 1"),
    "iterations nan": ([*TRAIN, "iterations=nan"], "'nan' is not an int"),
    "steps zero": ([*STANDARD, "steps_per_iteration=0"], "steps_per_iteration=0 must be a positive multiple"),
    "steps negative": ([*STANDARD, "steps_per_iteration=-5"], "steps_per_iteration=-5 must be a positive multiple"),
    # unknown names
    "threads zero": ([*TRAIN, "--threads", "0"], "'0' is not an integer >= 1"),
    "threads not a number": ([*TRAIN, "--threads", "two"], "'two' is not an integer >= 1"),
    "unknown algorithm": (["train", "--algo", "sac", "--env", PENDULUM], "invalid choice: 'sac'"),
    "unknown preset": ([*TRAIN, "--preset", "fast"], "invalid choice: 'fast'"),
    "unknown env id": (["train", "--algo", "capo", "--env", "NoSuchEnv-v9"], "'NoSuchEnv-v9' is not a registered"),
    "unknown env module": (["train", "--algo", "capo", "--env", "no_such_module:Env-v0"],
                           "module 'no_such_module' cannot be imported"),
    "unknown config key": ([*TRAIN, "colour=red"], "unknown config key 'colour'"),
    "unknown schedule": ([*TRAIN, "schedule=fast"], "schedule='fast' is not one of"),
    "unknown activation": ([*TRAIN, "activation=gelu"], "activation='gelu' is not one of"),
    # malformed key=value and env_kwargs JSON
    "override without =": ([*TRAIN, "iterations"], "override 'iterations' is not key=value"),
    "override without key": ([*TRAIN, "=3"], "unknown config key ''"),
    "env_kwargs not JSON": ([*TRAIN, "env_kwargs={bad"], "'{bad' is not a JSON object"),
    "env_kwargs a list": ([*TRAIN, "env_kwargs=[1,2]"], "'[1,2]' is not a JSON object"),
    "env_kwargs unknown keyword": ([*TRAIN, 'env_kwargs={"colour": 1}'], "not accepted by 'capo_rl/PendulumCost-v0'"),
    # envs that cannot be trained here
    "env without info cost": (["train", "--algo", "capo", "--env", "Pendulum-v1"], "returned no info['cost']"),
    "discrete action space": (["train", "--algo", "capo", "--env", "CartPole-v1"], "discrete"),
    # reproduce
    "reproduce unknown preset": (["reproduce", "--preset", "huge"], "invalid choice: 'huge'"),
    "reproduce unknown location": ([*REPRODUCE, "--locations", "neck"], "location 'neck' is not one of"),
    "reproduce unknown variant": ([*REPRODUCE, "--variants", "sac"], "variant 'sac' is not one of"),
    "reproduce iterations zero": ([*REPRODUCE, "--iterations", "0"], "iterations=0 must be a whole number >= 1"),
    "reproduce iterations negative": ([*REPRODUCE, "--iterations", "-2"], "iterations=-2 must be a whole number >= 1"),
    "reproduce iterations nan": ([*REPRODUCE, "--iterations", "nan"], "invalid int value: 'nan'"),
    "reproduce workers zero": ([*REPRODUCE, "--workers", "0"], "--workers=0 must be >= 1"),
    "reproduce bad seeds": ([*REPRODUCE, "--seeds", "a-b"], "'a-b': expected integers"),
    # benchmark
    "benchmark unknown suite": ([*BENCHMARK, "--suite", "atari", "--steps", "10"], "suite 'atari' is not one of"),
    "benchmark unknown task": ([*BENCHMARK, "--tasks", "Pong", "--steps", "10"], "task 'Pong' is not in suite"),
    "benchmark unknown algorithm": ([*BENCHMARK, "--algos", "sac", "--steps", "10"], "algorithm 'sac' is not one of"),
    "benchmark steps zero": ([*BENCHMARK, "--steps", "0"], "--steps='0' must be a positive whole number"),
    "benchmark steps nan": ([*BENCHMARK, "--steps", "nan"], "--steps='nan' must be a positive whole number"),
    "benchmark steps inf": ([*BENCHMARK, "--steps", "inf"], "--steps='inf' must be a positive whole number"),
    "benchmark steps negative": ([*BENCHMARK, "--steps", "-1"], "--steps='-1' must be a positive whole number"),
    "benchmark seeds zero": ([*BENCHMARK, "--steps", "10", "--seeds", "0"], "--seeds='0' must be a positive integer"),
    "benchmark reserved override": ([*BENCHMARK, "--steps", "10", "cost_limit=nan"], "sets 'cost_limit'"),
    "benchmark unknown peer": ([*BENCHMARK, "--steps", "10", "--peer", "garage"], "--peer='garage' is not one of"),
    # train-detector
    "detector epochs zero": ([*DETECTOR, "--epochs", "0"], "epochs=0 must be a positive integer"),
    "detector epochs negative": ([*DETECTOR, "--epochs", "-1"], "epochs=-1 must be a positive integer"),
    "detector frames zero": ([*DETECTOR, "--frames-per-phantom", "0"], "frames_per_phantom=0 must be a positive integer"),
    "detector unknown size": (["train-detector", "--size", "huge"], "invalid choice: 'huge'"),
    "detector bad phantoms": ([*DETECTOR, "--train-phantoms", "x"], "phantom seeds 'x'"),
}


@pytest.mark.parametrize("argv, match", ROWS.values(), ids=ROWS.keys())
def test_a_bad_command_line_value_is_one_line_and_leaves_no_directory(argv, match, tmp_path, capsys):
    out = tmp_path / "out"
    command, rest = argv[0], argv[1:]
    assert main([command, "--out", str(out), *rest]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("capo-rl"), captured.err
    assert match in lines[0] and "Traceback" not in captured.err
    assert not out.exists()


def test_a_bad_value_never_touches_a_finished_run(tmp_path, capsys):
    out = tmp_path / "run"
    assert main([*TRAIN[:1], "--out", str(out), *TRAIN[1:], "iterations=1", "trajectories_per_iteration=1",
                 "max_episode_steps=5", "hidden=8"]) == 0
    before = {p: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    assert main([*TRAIN[:1], "--out", str(out), *TRAIN[1:], "iterations=2"]) == 2  # exists: not overwritten
    assert main([*TRAIN[:1], "--out", str(out), "--overwrite", *TRAIN[1:], "delta=nan"]) == 2  # refused before writing
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 2 and str(out) in errors[0] and "delta=nan" in errors[1]
    assert {p: p.read_bytes() for p in out.iterdir()} == before


def _policy() -> GaussianPolicy:
    return GaussianPolicy(obs_dim=2, action_dim=1, hidden=(4,))


API_ROWS = {
    "policy std zero": (lambda: GaussianPolicy(2, 1, init_std=0.0), "init_std=0.0 must be > 0"),
    "policy std nan": (lambda: GaussianPolicy(2, 1, init_std=math.nan), "init_std=nan must be > 0"),
    "policy no action": (lambda: GaussianPolicy(2, 0), "action_dim=0 must be >= 1"),
    "policy bad bounds": (lambda: GaussianPolicy(2, 1, action_bounds=(1.0, 0.0)), "action_bounds=(1.0, 0.0)"),
    "capo limit nan": (lambda: CAPOLoss(_policy(), cost_limit=math.nan), "cost_limit=nan"),
    "capo limit inf": (lambda: CAPOLoss(_policy(), cost_limit=math.inf), "cost_limit=inf"),
    "capo delta negative": (lambda: CAPOLoss(_policy(), cost_limit=1.0, delta=-1.0), "delta=-1.0"),
    "capo delta nan": (lambda: CAPOLoss(_policy(), cost_limit=1.0, delta=math.nan), "delta=nan"),
    "cpo delta zero": (lambda: CPOLoss(_policy(), cost_limit=1.0, delta=0.0), "delta=0.0"),
    "cpo two limits": (lambda: CPOLoss(_policy(), cost_limit=[1.0, 2.0]), "exactly one constraint"),
    "trpo cg iterations zero": (lambda: TRPOLoss(_policy(), cg_iters=0), "cg_iters=0"),
    "ppo-lag lr nan": (lambda: PPOLagLoss(_policy(), cost_limit=1.0, lr=math.nan), "nan"),
    "config limit negative": (lambda: config_for("capo", PENDULUM, ["cost_limit=-2"]), "cost_limit=-2.0 must be > 0"),
    "config unknown algorithm": (lambda: config_for("sac", PENDULUM), "'sac'"),
}


@pytest.mark.parametrize("make, match", API_ROWS.values(), ids=API_ROWS.keys())
def test_a_bad_python_argument_is_a_one_line_value_error(make, match):
    with pytest.raises(ValueError) as err:
        make()
    assert match in str(err.value) and "\n" not in str(err.value)


def test_infeasible_constraints_get_a_status_and_a_message_not_a_nan():
    from capo_rl.optim import InteriorPointSolver, SolverStatus

    c = torch.tensor([1.0, 0.0], dtype=torch.float64)
    A = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=torch.float64)
    result = InteriorPointSolver().solve_qp(1.0, c, A, torch.tensor([-1.0, -1.0], dtype=torch.float64))  # x0 <= -1, >= 1
    assert result.status is SolverStatus.INFEASIBLE and result.message and bool(torch.isfinite(result.x).all())
