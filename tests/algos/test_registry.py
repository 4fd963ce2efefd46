"""The algorithm registry: each loss gets exactly its config fields; a set field it ignores is a one-line error."""

from __future__ import annotations

import dataclasses
import inspect
import math

import pytest
import torch

import capo_rl.optim
from capo_rl.algos import config, registry, trainer
from capo_rl.algos.cli import main
from capo_rl.algos.config import TrainConfig, config_for
from capo_rl.algos.registry import ALGORITHMS, ALGOS, LOSS_FIELDS, unused_fields
from capo_rl.algos.trainer import make_loss, train
from capo_rl.benchmarks.paper import pipeline
from capo_rl.modules import GaussianPolicy
from capo_rl.objectives import base

ENV = "capo_rl/PendulumCost-v0"
TINY = ["iterations=1", "trajectories_per_iteration=2", "max_episode_steps=10", "hidden=8"]
NOT_DEFAULT = {"cost_limit": 2.0, "delta": 0.1, "gamma": 0.9, "schedule": "converged", "lr": 0.5,
               "estimator": "reward_to_go", "baseline": True, "action_bound": 1.5, "action_bound_z": 1.0,
               "action_bound_rows": 3, "metric": "fisher", "gae_lambda": 0.9, "value_lr": 1e-3, "value_epochs": 2,
               "value_minibatch": 32, "standardize_advantages": True, "surrogate_mean": "step", "max_grad_norm": 3.0,
               "lr_decay": "linear", "cost_units": "episode", "recovery": "scale", "damping": 10.0, "step_length": "undamped",
               "scale_cost_advantages": False}
"""A valid value, different from the TrainConfig default, for every loss field."""
CONFIG_FIELDS = {f.name for f in dataclasses.fields(TrainConfig)}


def constructor_parameters(cls: type) -> set[str]:
    """The named parameters ``cls(...)`` takes, read with ``inspect.signature`` (not from the registry).

    A constructor with ``**kwargs`` passes them on to its base class (``CPOLoss`` to ``TrustRegionLoss``),
    so the walk goes on up the MRO until a constructor without ``**kwargs``.
    """
    names: set[str] = set()
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        params = inspect.signature(klass.__init__).parameters.values()
        names |= {p.name for p in params if p.name != "self"
                  and p.kind not in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)}
        if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
            break
    return names


# ---------------------------------------------------------------------------- the table
@pytest.mark.parametrize("algo", ALGOS)
def test_registry_fields_are_exactly_the_config_fields_the_loss_takes(algo):
    accepted = constructor_parameters(ALGORITHMS[algo].loss)
    fields = set(ALGORITHMS[algo].fields)
    assert fields <= CONFIG_FIELDS and fields <= accepted
    assert accepted & CONFIG_FIELDS == fields  # none the loss takes is left out


def test_the_choices_have_one_source():
    assert config.ALGOS is registry.ALGOS and tuple(ALGORITHMS) == ALGOS == ("capo", "pg", "trpo", "cpo", "ppo_lag")
    assert config.SCHEDULES is capo_rl.optim.SCHEDULES and config.ESTIMATORS is base.ESTIMATORS
    assert set(config.ALGO_OVERRIDES) <= set(ALGOS)
    for algo, overrides in config.ALGO_OVERRIDES.items():
        assert set(overrides) <= set(ALGORITHMS[algo].fields)  # a default override never trips the check


@pytest.mark.parametrize("algo", ALGOS)
def test_make_loss_passes_exactly_the_registry_fields(algo, monkeypatch):
    seen = {}

    def record(actor, **kwargs):
        seen.update(kwargs)

    monkeypatch.setitem(registry.ALGORITHMS, algo, dataclasses.replace(ALGORITHMS[algo], loss=record))
    cfg = TrainConfig(algo=algo, env=ENV, **{name: NOT_DEFAULT[name] for name in ALGORITHMS[algo].fields})
    make_loss(cfg, GaussianPolicy(obs_dim=3, action_dim=1, hidden=()), (3,))
    if "lr_decay" in ALGORITHMS[algo].fields:  # the rate decays over the run's updates, which the trainer knows
        assert seen.pop("lr_decay_updates") == cfg.iterations
    assert seen == {name: NOT_DEFAULT[name] for name in ALGORITHMS[algo].fields}


def test_make_loss_sets_what_it_is_given():
    actor = GaussianPolicy(obs_dim=3, action_dim=1, hidden=())
    capo = make_loss(TrainConfig(algo="capo", env=ENV, schedule="converged", delta=0.1), actor, (3,))
    pg = make_loss(TrainConfig(algo="pg", env=ENV, lr=0.5), actor, (3,))
    assert (capo.solver.schedule, capo.delta, pg.lr) == ("converged", 0.1, 0.5)
    damped = {algo: make_loss(TrainConfig(algo=algo, env=ENV, damping=10.0), actor, (3,)).damping
              for algo in ("capo", "trpo", "cpo")}
    assert damped == {"capo": 10.0, "trpo": 10.0, "cpo": 10.0}
    assert make_loss(TrainConfig(algo="cpo", env=ENV), actor, (3,)).damping == 0.1  # TRPO's, unless set


def test_an_undamped_step_length_beside_the_euclidean_metric_raises_one_line():
    with pytest.raises(ValueError) as err:
        config_for("capo", ENV, ["step_length=undamped"])
    assert str(err.value) == "step_length='undamped' needs metric='fisher' (metric='euclidean' has no damping to leave out)"
    assert TrainConfig(algo="capo", env=ENV, metric="fisher", step_length="undamped").step_length == "undamped"


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_a_damping_that_is_not_a_positive_number_raises_one_line(bad):
    with pytest.raises(ValueError) as err:
        TrainConfig(algo="capo", env=ENV, damping=bad)
    assert str(err.value) == f"damping={bad!r} must be a finite number > 0 (F + damping I)"


# ---------------------------------------------------------------------------- an ignored field
@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("name", LOSS_FIELDS)
def test_a_set_field_the_algorithm_ignores_raises_one_line(algo, name):
    if name not in unused_fields(algo):
        needs = {"metric": "fisher"} if name == "step_length" else {}  # the undamped length needs the Fisher metric
        assert getattr(TrainConfig(algo=algo, env=ENV, **needs, **{name: NOT_DEFAULT[name]}), name) == NOT_DEFAULT[name]
        return
    uses = ", ".join(ALGORITHMS[algo].fields)
    message = f"{name}={NOT_DEFAULT[name]!r} is not used by algo {algo!r} (it uses: {uses})"
    with pytest.raises(ValueError) as err:
        TrainConfig(algo=algo, env=ENV, **{name: NOT_DEFAULT[name]})
    assert str(err.value) == message
    with pytest.raises(ValueError) as err:
        config_for(algo, ENV, [f"{name}={NOT_DEFAULT[name]}"])
    assert str(err.value) == message


def test_an_ignored_field_at_its_default_is_not_set():
    cfg = TrainConfig(algo="cpo", env=ENV, schedule="paper", lr=TrainConfig(algo="capo", env=ENV).lr)
    assert cfg.schedule == "paper"
    with pytest.raises(ValueError, match=r"^schedule='converged', lr=0.5 are not used by algo 'cpo' \(it uses: "):
        TrainConfig(algo="cpo", env=ENV, schedule="converged", lr=0.5)
    with pytest.raises(ValueError, match="schedule='converged' is not used by algo 'pg'"):
        dataclasses.replace(TrainConfig(algo="capo", env=ENV, schedule="converged"), algo="pg")


def test_every_algorithm_takes_a_cost_limit_for_its_feasibility_report():
    """pg and trpo ignore the cost in their update, but each metric row's ``feasible`` reads cost_limit."""
    for algo in ALGOS:
        assert TrainConfig(algo=algo, env=ENV, cost_limit=2.0).cost_limit == 2.0


def test_cli_refuses_an_ignored_field_with_exit_2_and_one_line(tmp_path, capsys):
    out = tmp_path / "cpo"
    assert main(["train", "--algo", "cpo", "--env", ENV, "--out", str(out), *TINY, "schedule=converged"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "schedule='converged' is not used by algo 'cpo' (it uses: cost_limit," in err
    assert not out.exists()


def test_the_paper_sweep_passes_no_ignored_field():
    for variant in pipeline.VARIANTS:  # each would raise in TrainConfig otherwise
        cfg = pipeline.run_config(pipeline.PRESETS["paper"], variant, "lumbar_2", 0, "x")
        default = TrainConfig(algo=cfg.algo, env=cfg.env)
        assert all(getattr(cfg, name) == getattr(default, name) for name in unused_fields(cfg.algo)), variant


# ---------------------------------------------------------------------------- estimators
@pytest.mark.parametrize("estimator", ["gae", "td0", "td_lambda"])
def test_the_trainer_builds_critics_for_every_critic_estimator(estimator, tmp_path):
    cfg = config_for("capo", ENV, [*TINY, f"estimator={estimator}", "iterations=2", f"out={tmp_path / estimator}"])
    summary = train(cfg)
    rows = trainer.read_rows(cfg.run_dir)
    state = torch.load(tmp_path / estimator / trainer.CHECKPOINT, weights_only=True)
    assert summary["stopped"] is None and tuple(trainer.CRITIC_ESTIMATORS) == ("gae", "td0", "td_lambda")
    # the critics are fitted (their loss is reported) and saved with the actor
    assert all(math.isfinite(r["algo/value_loss"]) and r["algo/value_loss"] > 0 for r in rows)
    assert any(k.startswith("value_network.") for k in state["loss"]) and "value_optimizer" in state["optimizers"]


# ---------------------------------------------------------------------------- every algorithm trains
@pytest.mark.parametrize("algo", ALGOS)
def test_every_algorithm_runs_one_update_on_pendulum_cost(algo, tmp_path):
    summary = train(config_for(algo, ENV, [*TINY, f"out={tmp_path / algo}"]))
    assert summary["iterations"] == 1 and summary["stopped"] is None
    assert (tmp_path / algo / "metrics.jsonl").read_text().count("algo/") > 0
