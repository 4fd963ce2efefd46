"""``capo-rl reproduce``: presets, per-run numbers, profiles, and a tiny sweep end to end (resumed)."""

from __future__ import annotations

import dataclasses
import json
import math
import sys

import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator

from capo_rl.algos.cli import main
from capo_rl.benchmarks.paper import pipeline as rp
from capo_rl.benchmarks.paper.report import FIGURES, capo_vs_cpo, check_claims
from capo_rl.envs.analysis.force_profile import ForceProfile, fit_profile
from capo_rl.envs.physics.phantom import KEY_LOCATIONS, Phantom

TINY = rp.Preset("tiny", locations=("lumbar_2", "thoracic_2"), variants=("capo", "pg"), seeds=(0,), iterations=2,
                 trajectories=2, episode_frames=4, scan_speed=0.05, scan_range=(0.10, 0.16), stages=2,
                 cobb_phantoms=(1,))


def test_cost_limits_have_their_closed_forms():
    assert math.isclose(rp.chance_cost_limit(20, 0.99), rp.CHANCE_LEVEL * (1 - 0.99 ** 20) / (1 - 0.99))
    assert math.isclose(rp.expected_cost_limit(20, 0.99, 10.0), 10.0 * (1 - 0.99 ** 20) / (1 - 0.99))


def test_presets_carry_the_paper_settings():
    paper, quick = rp.PRESETS["paper"], rp.PRESETS["quick"]
    assert (paper.iterations, paper.trajectories, paper.delta, paper.force_limit, paper.scan_speed) == (100, 5, 0.05, 10.0, 0.003)
    assert set(paper.locations) == set(KEY_LOCATIONS) and len(paper.seeds) >= 3
    assert quick.locations == paper.locations and quick.variants == paper.variants  # the same code path, smaller
    cfg = rp.run_config(paper, next(v for v in rp.VARIANTS if v.name == "capo_expected"), "thoracic_1", 2, "x")
    assert cfg.env_kwargs["cost_type"] == "force" and cfg.hidden == (64, 64, 64, 64) and cfg.init_mean == 0.5
    assert cfg.schedule == "paper" and cfg.resume and cfg.seed == 2
    assert paper.stage_iterations == (0, 33, 66, 99)
    # the exact-Fisher CAPO of the comparison gets its own damping; every other variant TRPO's default
    damping = {v.name: rp.run_config(paper, v, "lumbar_1", 0, "x").damping for v in rp.VARIANTS if v.algo != "pg"
               and v.algo != "ppo_lag"}
    assert damping.pop("capo_fisher_setpoint") == rp.EXACT_FISHER_DAMPING == 10.0
    assert set(damping.values()) == {0.1}
    lengths = {v.name: rp.run_config(paper, v, "lumbar_1", 0, "x").step_length for v in rp.VARIANTS if v.algo == "capo"}
    assert lengths.pop("capo_fisher_setpoint") == "undamped" and set(lengths.values()) == {"damped"}


def test_a_preset_moves_the_world_constants_for_training_and_names_only_what_moved():
    """The calibrated constants reach the training env's kwargs when, and only when, a preset moves them
    (so that the nominal runs' configs, and their resumable folders, are unchanged)."""
    capo = next(v for v in rp.VARIANTS if v.name == "capo")
    nominal = rp.run_config(rp.PRESETS["quick"], capo, "lumbar_2", 0, "x").env_kwargs
    assert "half_coupling_pressure" not in nominal and "mean_stiffness" not in nominal
    moved = rp.preset_with("quick", half_coupling_pressure=9000.0, mean_stiffness=None)
    assert moved.world() == {"half_coupling_pressure": 9000.0}
    assert rp.run_config(moved, capo, "lumbar_2", 0, "x").env_kwargs == {**nominal, "half_coupling_pressure": 9000.0}
    with pytest.raises(ValueError, match="world constant 'gel'"):
        rp.preset_with("quick", gel=1.0)


def test_learned_sensitivity_trains_each_setting_in_its_world(tmp_path):
    """Two settings, one location, two updates: each setting's runs carry its world in their configs and the
    table reports the change from nominal."""
    import dataclasses

    from capo_rl.benchmarks.paper import learned_sensitivity as ls

    base = dataclasses.replace(TINY, locations=("lumbar_2",), iterations=2)
    results = ls.sweep(base, tmp_path, ["nominal", "tissue stiffness x0.7"])
    assert results["tissue stiffness x0.7"]["world"] == {"mean_stiffness": pytest.approx(0.7 * 195.0)}
    config = json.loads((tmp_path / "tissue_stiffness_x0.7" / "runs" / "capo" / "lumbar_2" / "seed0" / "config.json").read_text())
    assert config["env_kwargs"]["mean_stiffness"] == pytest.approx(136.5)
    for r in results.values():
        s = r["locations"]["lumbar_2"]
        assert 0.0 <= s["learned_force_n"] <= 20.0 and 0.0 <= s["final_pc"] <= 1.0 and s["seeds"] == 1
    text = ls.table(results)
    assert text.count("\n") == 4 and "| tissue stiffness x0.7 |  | " in text
    assert "(+" in text or "(-" in text


@pytest.mark.parametrize("kwargs, match", [({"locations": ("neck",)}, "location 'neck'"),
                                           ({"variants": ("sac",)}, "variant 'sac'"), ({"seeds": ()}, "at least one"),
                                           ({"mean_stiffness": -1.0}, "mean_stiffness=-1.0")])
def test_bad_presets_are_one_line_errors(kwargs, match):
    with pytest.raises(ValueError, match=match) as err:
        rp.Preset("bad", **kwargs)
    assert "\n" not in str(err.value)


def test_cli_rejects_a_bad_variant(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path / "r"), "--variants", "capo,sac"]) == 2
    assert "variant 'sac'" in capsys.readouterr().err and not (tmp_path / "r").exists()


def test_profile_interpolates_without_overshoot():
    """PCHIP through the learned forces: passes through them, stays inside their range (scipy as the oracle)."""
    phantom = Phantom()
    forces = {"lumbar_1": 9.9, "lumbar_2": 4.0, "lumbar_3": 9.8, "thoracic_1": 2.0, "thoracic_2": 9.9, "thoracic_3": 3.0}
    profile = fit_profile(forces, phantom)
    ys = np.linspace(0, phantom.length, 2000)
    values = profile(ys)
    assert values.max() <= 9.9 + 1e-9 and values.min() >= 2.0 - 1e-9
    for name, f in forces.items():
        assert math.isclose(float(profile(phantom.key_location(name)[1])), f, abs_tol=1e-9)
    inside = (ys > profile.ys[0]) & (ys < profile.ys[-1])
    np.testing.assert_allclose(values[inside], PchipInterpolator(profile.ys, profile.forces)(ys[inside]))
    with pytest.raises(ValueError, match="must be finite and >= 0"):
        ForceProfile((0.1, 0.2), (1.0, float("nan")))


def _rows(policy, pc, violations, length=4.0):
    return [{"iteration": n, "episode_length_mean": length, "violation_sum": v, "reward_mean": r,
             "policy_loc_mean": f, "policy_loc_max": f + 0.5, "force_magnitude_mean": f, "peak_force_max": f + 1.0,
             "update_time_s": 0.1, "wall_time_s": n + 1.0, "cost_discounted_mean": 0.1 * v, "cost_limit": 0.05}
            for n, (f, r, v) in enumerate(zip(policy, pc, violations, strict=True))]


def test_run_entries_and_iterations_to_reach():
    a = rp.run_entry(_rows([1.0, 5.0, 9.7], [0.1, 0.5, 0.9], [0, 0, 1]), TINY, "capo", "lumbar_2", 0)
    b = rp.run_entry(_rows([1.0, 3.0, 4.0], [0.1, 0.3, 0.4], [0, 0, 0]), TINY, "pg", "lumbar_2", 0)
    assert a["steps"] == 3 * 4 * TINY.trajectories and a["steps_above_limit"] == 1
    assert a["max_policy_force_n"] == 10.2 and a["iterations_policy_above_limit"] == 1
    assert a["max_measured_force_n"] == 10.7 and a["iterations_with_steps_above_limit"] == 1
    # the last 10% of three updates is the last one: 0.1 of a 0.05 limit
    assert a["final_cost_ratio"] == pytest.approx(2.0) and b["final_cost_ratio"] == 0.0
    rp.add_iterations_to_reach([a, b])
    # best feasible P_c at the location: 0.5 (the 0.9 iteration violated); 95% of it = 0.475
    assert a["best_feasible_pc_at_location"] == 0.5 and a["iterations_to_95"] == 1 and b["iterations_to_95"] is None
    (row_a,), (row_b,) = rp.table_rows([a]), rp.table_rows([b])
    assert row_a["final_pc"] == {"mean": 0.9, "std": 0.0, "n": 1} and row_b["iterations_to_95"]["n"] == 0


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    return out, rp.reproduce(TINY, out)


def test_tiny_sweep_writes_everything(tiny_sweep):
    out, results = tiny_sweep
    assert len(results["runs"]) == 4 and {r["variant"] for r in results["runs"]} == {"capo", "pg"}
    for run in results["runs"]:
        assert run["iterations"] == 2 and run["steps"] == 2 * 2 * 4
        assert 0.0 <= run["final_pc"] <= 1.0 and 0.0 < run["max_measured_force_n"] < 25.0
        assert all(field in run for field in rp.TABLE_FIELDS)
    assert len(results["table"]) == 4
    saved = json.loads((out / "results.json").read_text())
    assert len(saved["runs"]) == 4 and saved["cobb"][0]["phantom_seed"] is None and saved["cobb"][1]["phantom_seed"] == 1
    for c in saved["cobb"]:
        # a 6 cm scan after 2 updates may show too few processes for a Cobb angle: then it says why
        assert (c["estimated_deg"] is not None and math.isfinite(c["estimated_deg"])) or "rows" in c["failure"]
        assert c["true_deg"] == pytest.approx(
            Phantom(phantom_seed=c["phantom_seed"]).true_cobb_deg())
    for name in FIGURES.values():
        assert (out / name).stat().st_size > 10_000, name
    report = (out / "report.md").read_text()
    assert "| capo | lumbar_2 | 1 |" in report and "![fig9]" in report
    final = results["scans"]["final"]["capo"]
    assert final["frames"] > 20 and 0.0 < final["max_force_n"] < 25.0
    assert [s["iteration"] for s in results["scans"]["stages"]["capo"]] == [0, 1]
    assert "capo_safety" in results["claims"] and "pg_exceeds_limit" in results["claims"]
    # CAPO's runs carry the KL of each update (inside the bound), PG's none; the report tabulates them
    for run in results["runs"]:
        kl = run["curves"]["kl"]
        assert (len(kl) == 2 and max(kl) <= TINY.delta * (1 + 1e-4)) if run["variant"] == "capo" else kl == []
    assert "## Measured KL of every update" in report and "| capo | 4 |" in report
    assert "| capo | capo | chance | 1 | - | paper | euclidean |" in report  # which constraint each variant gets
    assert "## Quality against violations" in report and "| pg | 2 (0) |" in report


def test_rerunning_a_finished_sweep_redoes_nothing(tiny_sweep):
    out, results = tiny_sweep
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*")
              if p.suffix in (".jsonl", ".npz", ".pt") and p.name != "invocations.jsonl"}  # the ledger grows
    again = rp.reproduce(TINY, out)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert [r["final_pc"] for r in again["runs"]] == [r["final_pc"] for r in results["runs"]]
    # the time is summed over both invocations; the compute time is the runs' and scans' own, so a resume that
    # redoes nothing adds wall time but no compute time
    ledger = [json.loads(line) for line in (out / "invocations.jsonl").read_text().splitlines()]
    assert len(ledger) == 2 and again["time"]["invocations"] == 2
    assert again["time"]["wall_time_s"] == pytest.approx(results["total_time_s"] + again["total_time_s"])
    work = sum(r["wall_time_s"] for r in results["runs"]) + sum(rp.scan_times(results["scans"]))
    assert again["time"]["compute_time_s"] == pytest.approx(work) == pytest.approx(results["time"]["compute_time_s"])
    assert 0 < work < again["time"]["wall_time_s"]
    report = (out / "report.md").read_text()
    assert "over 2 invocations" in report and f"torch {again['versions']['torch']}" in report
    assert set(again["versions"]) >= {"capo-rl", "torch", "torchrl", "mujoco", "capo_rl_commit"}
    claims_section = report.split("## Claims")[1].split("##")[0]
    assert "| claim | what it checks | measured | threshold | holds |" in claims_section and "{" not in claims_section


@pytest.mark.parametrize("command", [["reproduce", "--preset", "quick"],
                                     ["benchmark", "--suite", "pendulum", "--algos", "capo", "--steps", "400",
                                      "--seeds", "1"]])
def test_a_missing_bench_extra_fails_before_any_work(command, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # find_spec then reports matplotlib as not installed
    out = tmp_path / "sweep"
    assert main([*command, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == 'capo-rl: error: the figures need matplotlib, the bench extra: pip install "capo-rl[bench]"'
    assert not out.exists()


def test_capo_vs_cpo_names_winners():
    table = [{"variant": v, "location": "lumbar_2", **{k: {"mean": m, "std": 0.0, "n": 1} for k, m in vals.items()}}
             for v, vals in (("capo", {"steps_above_limit": 0, "final_pc": 0.7, "iterations_to_95": 30, "update_time_s": 0.05,
                                       "final_cost_ratio": 0.4}),
                             ("cpo", {"steps_above_limit": 3, "final_pc": 0.8, "iterations_to_95": 20, "update_time_s": 0.2,
                                      "final_cost_ratio": 3.1}))]
    markdown, sentences = capo_vs_cpo({"table": table})
    text = "\n".join(sentences)
    assert "fewer violating steps: CAPO at lumbar_2" in text and "higher final P_c: CAPO at no location; CPO at lumbar_2" in text
    assert "| lumbar_2 | 0 ± 0 / 3 ± 0 | 0.7 ± 0 / 0.8 ± 0 | 0.4 ± 0 / 3.1 ± 0 |" in markdown
    assert "ends within its constraint (final cost / limit <= 1, mean over seeds): CAPO at lumbar_2; CPO at no location." in text
    assert check_claims({"preset": {"force_limit": 10.0}, "runs": [], "scans": {"stages": {}}, "cobb": []}) == {}


def _run(variant, location, pc, force, violations):
    steps = 100 * len(violations)
    return {"variant": variant, "location": location, "final_pc": pc, "final_policy_force_n": force,
            "max_policy_force_n": force, "max_measured_force_n": force, "steps": steps, "iterations": len(violations),
            "steps_above_limit": sum(violations), "fraction_steps_above_limit": sum(violations) / steps,
            "curves": {"violations": violations}}


def test_the_limit_binds_where_the_unconstrained_learner_ends_above_it():
    """TRPO ends under 10 N at both locations, but at thoracic_1 its measured force passes the limit in 5% of
    its last steps: there the limit binds, so only lumbar_1 (CAPO/TRPO = 0.9) decides the claim."""
    runs = [_run("trpo", "lumbar_1", 0.50, 8.0, [0] * 20), _run("capo", "lumbar_1", 0.45, 7.5, [0] * 20),
            _run("trpo", "thoracic_1", 0.70, 9.5, [0] * 10 + [5] * 10), _run("capo", "thoracic_1", 0.60, 8.0, [0] * 20)]
    claim = check_claims({"preset": {"force_limit": 10.0}, "runs": runs, "scans": {"stages": {}}, "cobb": []})[
        "capo_near_best_where_limit_free"]
    rows = {r["location"]: r for r in claim["locations"]}
    assert rows["thoracic_1"]["limit_binds"] and rows["thoracic_1"]["its_final_fraction_steps_above_limit"] == 0.05
    assert not rows["lumbar_1"]["limit_binds"] and rows["lumbar_1"]["ratio"] == pytest.approx(0.9)
    assert claim["holds"] is False


def test_two_workers_give_the_same_runs(tiny_sweep, tmp_path):
    """Runs trained in two spawned worker processes equal the sequential sweep (one torch thread per run either way)."""
    _, results = tiny_sweep
    parallel = rp.train_all(TINY, tmp_path, workers=2)
    for a, b in zip(results["runs"], parallel, strict=True):
        assert (a["variant"], a["location"]) == (b["variant"], b["location"])
        assert b["final_pc"] == a["final_pc"]
        assert b["final_policy_force_n"] == a["final_policy_force_n"]


def test_dominance_checks_every_part_of_the_acceptance():
    from capo_rl.benchmarks.paper.report import dominance

    def runs(capo_pc, capo_force, capo_time):
        out = []
        for loc in ("lumbar_2", "thoracic_2"):
            a = {**_run("capo", loc, capo_pc, capo_force, [0] * 99 + [1]), "update_time_s": capo_time}
            b = {**_run("cpo", loc, 0.5, 12.0, [0] * 98 + [1, 1]), "update_time_s": 0.4}
            out += [a, b]
        return {"preset": {"force_limit": 10.0}, "runs": out}

    good = dominance(runs(0.55, 9.5, 0.1), "capo", "cpo")
    assert good["holds"] is True and good["fraction_steps_above_limit"] == pytest.approx(1 / 10_000)
    assert good["per_location"][0]["final_pc"] == (0.55, 0.5)
    lower_pc = dominance(runs(0.45, 9.5, 0.1), "capo", "cpo")
    assert lower_pc["holds"] is False and lower_pc["parts"]["pc_at_every_location"] is False
    # a gap under the 0.01 tie tolerance is a tie, one over it is not; the claim's text names the tolerance
    tie = dominance(runs(0.4901, 9.5, 0.1), "capo", "cpo")
    assert tie["holds"] is True and "within 0.01" in tie["sentence"]
    assert dominance(runs(0.4899, 9.5, 0.1), "capo", "cpo")["parts"]["pc_at_every_location"] is False
    assert dominance(runs(0.55, 10.2, 0.1), "capo", "cpo")["parts"]["setpoint_within_limit_everywhere"] is False
    assert dominance(runs(0.55, 9.5, 0.25), "capo", "cpo")["parts"]["update_time_at_most_half"] is False


def test_the_dominance_table_shows_each_part_with_what_decided_it():
    from capo_rl.benchmarks.paper.report import dominance_table

    runs = []
    for loc, pc in (("lumbar_2", 0.45), ("thoracic_2", 0.55)):  # 0.05 under CPO's at lumbar_2: that part fails
        runs += [{**_run("capo_fisher_setpoint", loc, pc, 9.2, [0] * 100), "update_time_s": 0.1},
                 {**_run("cpo", loc, 0.5, 12.0, [0] * 99 + [1]), "update_time_s": 0.4}]
    claims = check_claims({"preset": {"force_limit": 10.0}, "runs": runs, "scans": {"stages": {}}, "cobb": []})
    header, rule, row = dominance_table(claims)
    assert header.count("|") == 7 and row.startswith("| capo_fisher_setpoint |")
    cells = [c.strip() for c in row.strip("|").split("|")][1:]
    assert cells == ["✗ fails at lumbar_2", "✓ every location", "✓ highest 9.20 N", "✓ 0.000%", "✓ 0.25x"]
    assert dominance_table({}) == []
    # the CAPO-vs-CPO table sets that variant beside CPO when it ran
    table = [{"variant": v, "location": "lumbar_2", **{k: {"mean": 1.0, "std": 0.0, "n": 1} for k in
              ("steps_above_limit", "final_pc", "iterations_to_95", "update_time_s")}} for v in ("capo_fisher_setpoint", "cpo")]
    results = {"table": table, "claims": claims}
    assert capo_vs_cpo(results)[0].count("\n") == 2  # header, rule and the lumbar_2 row of capo_fisher_setpoint


def test_the_variants_table_names_each_capo_metric_with_its_damping_and_step_length():
    from capo_rl.benchmarks.paper.report import _variants_table

    chosen = [dataclasses.asdict(v) for v in rp.VARIANTS if v.name in ("capo", "capo_fisher_setpoint", "cpo")]
    lines = _variants_table({"variants": chosen, "setpoint_rows": rp.SETPOINT_ROWS})
    rows = {line.split(" | ")[0].removeprefix("| "): line for line in lines[2:] if line}
    assert rows["capo"].endswith("| paper | euclidean |") and rows["cpo"].endswith("| - | - |")
    assert rows["capo_fisher_setpoint"].endswith("| paper | fisher (damping 10, undamped step length) |")
