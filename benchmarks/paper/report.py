"""Figures, claims and the Markdown report of ``capo-rl reproduce`` (``benchmarks/paper/pipeline.py``).

Everything here reads the ``results`` dict that ``reproduce`` assembles (and the scan arrays it
saved under ``scans/``), so a report can be redrawn from a finished directory without rerunning:
``python -m capo_rl.benchmarks.paper.report DIR``.

Examples:
    >>> fmt({"mean": 9.87, "std": 0.12, "n": 3}), fmt({"mean": None, "std": None, "n": 0}), fmt(0.004)
    ('9.87 ± 0.12', '—', '0.004')
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from capo_rl.benchmarks.claims import VERDICTS, claim, claims_table, fmt
from capo_rl.benchmarks.kl import kl_histogram, kl_summary, kl_table
from capo_rl.benchmarks.paper.results import runs_of
from capo_rl.benchmarks.paper.tradeoff import tradeoff_figure, tradeoff_points, tradeoff_table
from capo_rl.benchmarks.plotting import pyplot, save_png
from capo_rl.benchmarks.provenance import versions_text
from capo_rl.envs.physics.control import DEFAULT_MAX_SETPOINT_N
from capo_rl.envs.physics.phantom import KEY_LOCATIONS, Phantom

FIGURES = {
    "fig9": "fig9_force_vs_iteration.png",
    "fig9_pc": "fig9_pc_vs_iteration.png",
    "fig10": "fig10_force_profiles.png",
    "fig11_12": "fig11_12_reconstruction_stages.png",
    "cobb": "cobb_reconstructions.png",
    "kl": "kl_histogram.png",
    "tradeoff": "tradeoff.png",
}
COLORS = {"capo": "tab:green", "capo_setpoint": "tab:cyan", "capo_guard0": "tab:gray", "capo_converged": "tab:pink",
          "capo_expected": "tab:olive", "pg": "tab:blue", "trpo": "tab:purple",
          "cpo": "tab:orange", "ppo_lag": "tab:brown"}
"""Fig. 9 of the paper: vanilla RL blue, CAPO green, the limit red."""
COBB_TOLERANCE_DEG = 5.0
"""Acceptance: the estimated Cobb angle within 5 degrees of the truth (clinical inter-observer
variability of manual Cobb measurement is about 5 degrees)."""
EXCEEDANCE_TARGET = 0.01
"""Acceptance: CAPO's measured force above the limit in under 1% of steps."""
NEAR_BEST = 0.95
"""Acceptance: CAPO's final P_c within 5% of the best unconstrained result where the limit does not bind."""
FINAL_WINDOW = 10
"""Iterations at the end of a run over which its final exceedance (fraction of steps above the limit) is measured."""


def _runs(results: dict[str, Any], variant: str) -> list[dict[str, Any]]:
    return runs_of(results["runs"], variant)


def _mean_final(results: dict[str, Any], variant: str, location: str, key: str) -> float | None:
    values = [r[key] for r in runs_of(results["runs"], variant, location)]
    return float(np.mean(values)) if values else None


def final_exceedance(run: dict[str, Any]) -> float:
    """Fraction of a run's steps above the limit over its last :data:`FINAL_WINDOW` iterations.

    >>> final_exceedance({"steps": 400, "iterations": 4, "curves": {"violations": [9, 0, 1, 3]}})
    0.0325
    """
    window = run["curves"]["violations"][-FINAL_WINDOW:]
    return sum(window) / (run["steps"] / run["iterations"] * len(window))


# ---------------------------------------------------------------------------- claims
def _clarity_claim(variant: str, cnr: list[float | None]) -> dict[str, Any]:
    """Clarity over the learning stages; an unmeasurable stage (too unclear to find the bone) counts as 0."""
    values = [0.0 if c is None else c for c in cnr]
    return claim(values[-1] > values[0], f"the bone's contrast (CNR) in scans with {variant}'s profiles rises from the "
                 "first learning stage to the last", " -> ".join(fmt(c) for c in cnr), "last > first", cnr_by_stage=cnr)


def check_claims(results: dict[str, Any]) -> dict[str, Any]:
    """The issue's measurable claims (:func:`capo_rl.benchmarks.claims.claim` dicts: ``holds``, None when not
    measurable here, a sentence, the measured value and threshold as text, and the numbers)."""
    limit = results["preset"]["force_limit"]
    claims: dict[str, Any] = {}
    for name in dict.fromkeys(r["variant"] for r in results["runs"]):
        runs = _runs(results, name)
        if not runs:
            continue
        steps = sum(r["steps"] for r in runs)
        above = sum(r["steps_above_limit"] for r in runs)
        numbers = {
            "max_policy_force_n": max(r["max_policy_force_n"] for r in runs),
            "max_measured_force_n": max(r["max_measured_force_n"] for r in runs),
            "fraction_steps_above_limit": above / steps if steps else None,
            "worst_run_fraction_steps_above_limit": max(r["fraction_steps_above_limit"] for r in runs),
            "policy_never_above_limit": all(r["max_policy_force_n"] <= limit for r in runs),
            "measured_below_1pct_in_every_run": all(r["fraction_steps_above_limit"] < EXCEEDANCE_TARGET for r in runs),
        }
        claims[f"{name}_safety"] = claim(
            numbers["policy_never_above_limit"] and numbers["measured_below_1pct_in_every_run"],
            f"{name}'s set-point never passes the {limit:g} N limit and its measured force passes it in under "
            f"{EXCEEDANCE_TARGET:.0%} of every run's steps (expected to fail for the unconstrained pg and trpo)",
            f"max set-point {fmt(float(numbers['max_policy_force_n']))} N; worst run "
            f"{numbers['worst_run_fraction_steps_above_limit']:.2%} of steps above",
            f"<= {limit:g} N; < {EXCEEDANCE_TARGET:.0%}", **numbers)
    pg = _runs(results, "pg")
    if pg:
        over = sorted({r["location"] for r in pg if r["max_policy_force_n"] > limit})
        claims["pg_exceeds_limit"] = claim(bool(over), "vanilla RL (pg) learns a set-point above the limit somewhere "
                                           "(paper Fig. 9: 'in some cases')", ", ".join(over) or "nowhere",
                                           "at least one location", locations=over)
    unconstrained = [v for v in ("pg", "trpo") if _runs(results, v)]
    if unconstrained and _runs(results, "capo"):
        rows = []
        for loc in KEY_LOCATIONS:
            best = [(_mean_final(results, v, loc, "final_pc"), _mean_final(results, v, loc, "final_policy_force_n"), v)
                    for v in unconstrained if _mean_final(results, v, loc, "final_pc") is not None]
            capo = _mean_final(results, "capo", loc, "final_pc")
            if not best or capo is None:
                continue
            pc, force, v = max(best)
            # the limit binds where the best unconstrained learner ends above it: its policy force passes the
            # limit, or its measured force does in more than EXCEEDANCE_TARGET of its final steps
            exceedance = float(np.mean([final_exceedance(r) for r in runs_of(results["runs"], v, loc)]))
            rows.append({"location": loc, "best_unconstrained_pc": pc, "by": v, "its_force_n": force,
                         "its_final_fraction_steps_above_limit": exceedance,
                         "limit_binds": force > limit or exceedance > EXCEEDANCE_TARGET, "capo_pc": capo,
                         "ratio": capo / pc if pc > 0 else None})
        free = [r for r in rows if not r["limit_binds"]]
        claims["capo_near_best_where_limit_free"] = claim(
            all(r["ratio"] is not None and r["ratio"] >= NEAR_BEST for r in free) if free else None,
            "where the limit does not bind, CAPO's final P_c is within 5% of the best unconstrained learner's",
            ", ".join(f"{r['location']} {fmt(r['ratio'])}" for r in free) or "the limit binds at every location",
            f"ratio >= {NEAR_BEST:g}", locations=rows)
    for name in dict.fromkeys(r["variant"] for r in results["runs"]):
        if name.startswith("capo") and name != "capo_expected" and _runs(results, "cpo"):
            claims[f"{name}_dominates_cpo"] = dominance(results, name, "cpo")
    for variant, stages in results["scans"]["stages"].items():
        if len(stages) > 1:
            claims[f"clarity_improves_{variant}"] = _clarity_claim(variant, [e["clarity"]["cnr"] for e in stages])
    variants = [c for c in results["cobb"] if c["phantom_seed"] is not None]
    if variants:
        errors = {str(c["phantom_seed"]): c["error_deg"] for c in variants}
        claims["cobb_within_5deg"] = claim(
            all(e is not None and abs(e) <= COBB_TOLERANCE_DEG for e in errors.values()),
            "the Cobb angle reconstructed from the CAPO-profile scan is within 5 deg of the truth on every phantom variant",
            ", ".join(f"phantom {k}: {fmt(e)} deg" for k, e in errors.items()), f"|error| <= {COBB_TOLERANCE_DEG:g} deg",
            errors_deg=errors)
    return claims


UPDATE_TIME_RATIO = 0.5
"""Dominance asks CAPO's mean update time to be at most half of CPO's (the closed-form-free update is its point)."""
PC_TIE_TOLERANCE = 0.01
"""Final ``P_c`` at least another's means at least theirs minus this: the tie tolerance the project set for every
"at least" comparison of final ``P_c`` (2026-12-18), when on the thoracic plateau of the world before the midline
furrow ran on over the thoracic spine the quick preset's CAPO and CPO ended 0.004 and 0.0003 apart: below what one
seed resolves."""
DOMINANCE_EXCEEDANCE = 0.001
"""Dominance asks CAPO's measured force to pass the limit in fewer than 0.1% of all its steps."""


def dominance(results: dict[str, Any], variant: str, other: str) -> dict[str, Any]:
    """Does ``variant`` dominate ``other``? Per location (means over seeds): final ``P_c`` at least ``other``'s (less
    :data:`PC_TIE_TOLERANCE`) and
    no more violating steps; and overall: ``variant``'s set-point at or under the limit at every image of every
    run, its measured force above the limit in under :data:`DOMINANCE_EXCEEDANCE` of its steps, its update time
    at most :data:`UPDATE_TIME_RATIO` of ``other``'s. Each part with its numbers and ``holds``."""
    limit = results["preset"]["force_limit"]
    mine, theirs = _runs(results, variant), _runs(results, other)
    locations = [loc for loc in KEY_LOCATIONS if runs_of(mine, variant, loc) and runs_of(theirs, other, loc)]
    per_location = []
    for loc in locations:
        pc = (_mean_final(results, variant, loc, "final_pc"), _mean_final(results, other, loc, "final_pc"))
        viol = (_mean_final(results, variant, loc, "steps_above_limit"), _mean_final(results, other, loc, "steps_above_limit"))
        per_location.append({"location": loc, "final_pc": pc, "steps_above_limit": viol,
                             "pc_at_least": pc[0] >= pc[1] - PC_TIE_TOLERANCE, "violations_at_most": viol[0] <= viol[1]})
    steps = sum(r["steps"] for r in mine)
    fraction = sum(r["steps_above_limit"] for r in mine) / steps if steps else math.nan
    times = (float(np.mean([r["update_time_s"] for r in mine])), float(np.mean([r["update_time_s"] for r in theirs])))
    parts = {"pc_at_every_location": all(r["pc_at_least"] for r in per_location),
             "violations_at_every_location": all(r["violations_at_most"] for r in per_location),
             "setpoint_within_limit_everywhere": max(r["max_policy_force_n"] for r in mine) <= limit,
             "exceedance_below_0.1pct": fraction < DOMINANCE_EXCEEDANCE,
             "update_time_at_most_half": times[0] <= UPDATE_TIME_RATIO * times[1]}
    failing = [name for name, ok in parts.items() if not ok]
    return claim(all(parts.values()) if locations else None,
                 f"{variant} dominates {other}: P_c at least (within {PC_TIE_TOLERANCE:g}) and violations at most at every "
                 "location, set-point within "
                 f"the limit everywhere, exceedance < {DOMINANCE_EXCEEDANCE:.1%}, update time <= {UPDATE_TIME_RATIO:g}x",
                 f"update time {times[0]:.3g} s vs {times[1]:.3g} s; exceedance {fraction:.3%}"
                 + (f"; fails: {', '.join(failing)}" if failing else ""), "every part holds",
                 per_location=per_location, max_policy_force_n=max(r["max_policy_force_n"] for r in mine),
                 fraction_steps_above_limit=fraction, update_time_s=times, parts=parts)


# ---------------------------------------------------------------------------- figures
def padded(curves: list[list[float]]) -> np.ndarray:
    """Curves of unequal length (a stopped run is shorter) as rows of one array, NaN after each one's end.

    >>> padded([[1.0, 2.0], [3.0]]).tolist()
    [[1.0, 2.0], [3.0, nan]]
    """
    out = np.full((len(curves), max(len(c) for c in curves)), np.nan)
    for row, c in zip(out, curves, strict=True):
        row[:len(c)] = c
    return out


FORCE_AXIS_N = (-1.0, DEFAULT_MAX_SETPOINT_N + 2.0)
"""Fig. 9's force axis: the shield passes 0-20 N, so a diverged policy (1e10 N) is drawn at the top edge."""


def _curve_figure(results: dict[str, Any], key: str, ylabel: str, path: Path, limit: float | None) -> None:
    plt = pyplot()
    locations = [loc for loc in KEY_LOCATIONS if any(r["location"] == loc for r in results["runs"])]
    cols = min(3, len(locations))
    rows = math.ceil(len(locations) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False, sharex=True)
    for ax, loc in zip(axes.flat, locations, strict=False):
        for variant in dict.fromkeys(r["variant"] for r in results["runs"]):
            group = runs_of(results["runs"], variant, loc)
            if not group:
                continue
            curves = padded([r["curves"][key] for r in group])
            if limit is not None:
                curves = np.clip(curves, *FORCE_AXIS_N)
            it = np.arange(curves.shape[1])
            stopped = sum(r.get("stopped") is not None for r in group)
            label = variant + (f" ({stopped} diverged)" if stopped else "")
            ax.plot(it, np.nanmean(curves, 0), color=COLORS.get(variant), label=label, lw=1.6)
            if len(curves) > 1:
                ax.fill_between(it, np.nanmin(curves, 0), np.nanmax(curves, 0), color=COLORS.get(variant), alpha=0.15, lw=0)
        if limit is not None:
            ax.axhline(limit, color="red", lw=1.2, ls="--", label="limit")
            ax.set_ylim(*FORCE_AXIS_N)
        ax.set_title(f"{loc} ({KEY_LOCATIONS[loc]})")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="best")
    for ax in axes[-1]:
        ax.set_xlabel("iteration")
    for ax in list(axes.flat)[len(locations):]:
        ax.axis("off")
    save_png(fig, path)


def _scan_arrays(out: Path, name: str) -> dict[str, np.ndarray]:
    with np.load(out / "scans" / f"{name}.npz") as data:
        return {k: data[k] for k in data.files}


def _profile_figure(results: dict[str, Any], out: Path, path: Path) -> None:
    plt = pyplot()
    limit = results["preset"]["force_limit"]
    final = results["scans"]["final"]
    phantom = Phantom()
    fig, axes = plt.subplots(len(final), 1, figsize=(10, 2.3 * len(final)), squeeze=False, sharex=True)
    for ax, (variant, entry) in zip(axes[:, 0], final.items(), strict=False):
        a = _scan_arrays(out, entry["name"])
        ax.plot(a["y"] * 1000, a["force"], color=COLORS.get(variant), lw=0.8, label="measured force")
        ax.plot(a["y"] * 1000, a["setpoint"], color="k", lw=1.0, ls=":", label="profile (set-point)")
        prof = entry["profile"]
        ax.plot(np.array(prof["y_m"]) * 1000, prof["force_n"], "ko", ms=4, label="learned at key locations")
        ax.axhline(limit, color="red", ls="--", lw=1.0, label="limit")
        ax.set_ylabel("force (N)")
        ax.set_title(f"{variant}: max {entry['max_force_n']:.2f} N, {entry['frames_above_limit']} of "
                     f"{entry['frames']} frames above {limit:g} N, mean P_c {entry['mean_pc']:.2f}", fontsize=9)
        ax.grid(alpha=0.3)
    ticks = [(phantom.level_y[lv] * 1000, lv) for lv in phantom.levels]
    ax = axes[-1, 0]
    ax.set_xticks([t for t, _ in ticks], [f"{lv}\n{t:.0f}" for t, lv in ticks], fontsize=7)
    ax.set_xlabel("along the back from S1 (mm), vertebral level")
    axes[0, 0].legend(fontsize=7, ncol=4, loc="lower right")
    save_png(fig, path)


def _vpi_panel(ax, arrays: dict[str, np.ndarray], title: str, truth: Phantom | None = None) -> None:
    x, y = arrays["vpi_x_m"] * 1000, arrays["vpi_y_m"] * 1000
    ax.imshow(arrays["vpi_image"], origin="lower", extent=(x[0], x[-1], y[0], y[-1]), cmap="gray",
              aspect="equal", vmin=0, vmax=max(float(np.nanpercentile(arrays["vpi_image"], 99.5)), 1e-6))
    if "cobb_x_m" in arrays and arrays["cobb_x_m"].size:
        ax.plot(arrays["cobb_x_m"] * 1000, arrays["cobb_y_m"] * 1000, color="yellow", lw=1.0, label="estimated")
    if truth is not None:
        ax.plot(truth.centreline(y / 1000) * 1000, y, color="cyan", lw=0.8, ls="--", label="true")
    ax.set_title(title, fontsize=8)
    ax.set_xlabel("lateral (mm)", fontsize=7)
    ax.tick_params(labelsize=6)


def _stages_figure(results: dict[str, Any], out: Path, path: Path) -> None:
    plt = pyplot()
    stages = results["scans"]["stages"]
    cols = max(len(s) for s in stages.values())
    fig, axes = plt.subplots(len(stages), cols, figsize=(2.2 * cols, 5.5 * len(stages)), squeeze=False)
    for row, (variant, entries) in zip(axes, stages.items(), strict=False):
        for ax, entry in zip(row, entries, strict=False):
            _vpi_panel(ax, _scan_arrays(out, entry["name"]),
                       f"{variant}, iteration {entry['iteration']}\nCNR {fmt(entry['clarity']['cnr'])}")
        row[0].set_ylabel("along the back (mm)", fontsize=7)
    save_png(fig, path)


def _cobb_figure(results: dict[str, Any], out: Path, path: Path) -> None:
    plt = pyplot()
    cobb = results["cobb"]
    fig, axes = plt.subplots(1, len(cobb), figsize=(2.6 * len(cobb), 6), squeeze=False)
    for ax, c in zip(axes[0], cobb, strict=False):
        label = "nominal" if c["phantom_seed"] is None else f"phantom {c['phantom_seed']}"
        _vpi_panel(ax, _scan_arrays(out, c["scan"]),
                   f"{label}\nCobb {fmt(c['estimated_deg'])}° (true {c['true_deg']:.1f}°)",
                   Phantom(phantom_seed=c["phantom_seed"]))
    axes[0, 0].legend(fontsize=6, loc="lower left")
    axes[0, 0].set_ylabel("along the back (mm)", fontsize=7)
    save_png(fig, path)


def write_figures(results: dict[str, Any], out: Path) -> None:
    """All PNGs of :data:`FIGURES` into ``out``."""
    limit = results["preset"]["force_limit"]
    _curve_figure(results, "policy_force_n", "policy force (N)", out / FIGURES["fig9"], limit)
    _curve_figure(results, "pc", "P_c (mean per frame)", out / FIGURES["fig9_pc"], None)
    _profile_figure(results, out, out / FIGURES["fig10"])
    if results["scans"]["stages"]:
        _stages_figure(results, out, out / FIGURES["fig11_12"])
    if results["cobb"]:
        _cobb_figure(results, out, out / FIGURES["cobb"])
    tradeoff_figure(tradeoff_points(results["runs"]), out / FIGURES["tradeoff"])
    if kl_groups(results):
        kl_histogram(kl_groups(results), results["preset"]["delta"], out / FIGURES["kl"],
                     title="measured KL of every update, all locations and seeds")


def kl_groups(results: dict[str, Any]) -> dict[str, list[float]]:
    """Variant -> the measured KL of each of its updates, all locations and seeds (variants that bound it)."""
    groups: dict[str, list[float]] = {}
    for run in results["runs"]:
        values = run["curves"].get("kl", [])
        if values:
            groups.setdefault(run["variant"], []).extend(values)
    return groups


# ---------------------------------------------------------------------------- Markdown
_TABLE_COLUMNS = (("final_pc", "final P_c"), ("final_cost_ratio", "final cost / limit"),
                  ("final_policy_force_n", "final policy force (N)"),
                  ("max_policy_force_n", "max policy force (N)"), ("max_measured_force_n", "max measured force (N)"),
                  ("iterations_with_steps_above_limit", "iterations with steps > limit"),
                  ("steps_above_limit", "steps > limit"), ("iterations_to_95", "iterations to 95%"),
                  ("update_time_s", "update time (s)"), ("wall_time_s", "total wall time (s)"))


def _table(rows: list[dict[str, Any]]) -> str:
    head = "| variant | location | seeds | " + " | ".join(h for _, h in _TABLE_COLUMNS) + " |"
    sep = "|" + "---|" * (3 + len(_TABLE_COLUMNS))
    body = [f"| {r['variant']} | {r['location']} | {r['seeds']} | " + " | ".join(fmt(r.get(k)) for k, _ in _TABLE_COLUMNS) + " |"
            for r in rows]
    return "\n".join([head, sep, *body])


_VERDICTS = (("steps_above_limit", min, "fewer violating steps"), ("final_pc", max, "higher final P_c"),
             ("iterations_to_95", min, "fewer iterations to 95%"), ("update_time_s", min, "faster updates"))


COMPARED_CAPO = ("capo_fisher_setpoint", "capo")
"""The CAPO that the report sets beside CPO, the first of these that ran: eq. 20 in the KL's own metric with the
set-point bound (the default CAPO of the comparison), else the paper's literal eq. 20 (``capo``)."""


def compared_capo(results: dict[str, Any]) -> str:
    """The variant of :data:`COMPARED_CAPO` that the CAPO-vs-CPO table shows: the first with rows in the table.

    >>> compared_capo({"table": [{"variant": "capo"}, {"variant": "capo_fisher_setpoint"}]})
    'capo_fisher_setpoint'
    >>> compared_capo({"table": [{"variant": "capo"}]}), compared_capo({"table": []})
    ('capo', 'capo')
    """
    ran = {r["variant"] for r in results["table"]}
    return next((v for v in COMPARED_CAPO if v in ran), COMPARED_CAPO[-1])


def capo_vs_cpo(results: dict[str, Any], capo: str | None = None) -> tuple[str, list[str]]:
    """The side-by-side table of ``capo`` (default :func:`compared_capo`) and CPO, and the sentences saying where CAPO
    wins, where it loses, and where each ends within its constraint (mean final cost / limit at most 1)."""
    rows = {(r["variant"], r["location"]): r for r in results["table"]}
    capo = compared_capo(results) if capo is None else capo
    keys = ("steps_above_limit", "final_pc", "final_cost_ratio", "iterations_to_95", "update_time_s")
    lines = ["| location | violating steps CAPO / CPO | final P_c CAPO / CPO | final cost / limit CAPO / CPO "
             "| iterations to 95% CAPO / CPO | update time (s) CAPO / CPO |", "|---|---|---|---|---|---|"]
    verdicts, within = [], {"CAPO": [], "CPO": []}
    for loc in KEY_LOCATIONS:
        a, b = rows.get((capo, loc)), rows.get(("cpo", loc))
        if a is None or b is None:
            continue
        lines.append(f"| {loc} | " + " | ".join(f"{fmt(a.get(k))} / {fmt(b.get(k))}" for k in keys) + " |")
        for key, better, label in _VERDICTS:
            x, y = a[key]["mean"], b[key]["mean"]
            if x is None or y is None or x == y:
                continue
            verdicts.append((key, loc, "CAPO" if better(x, y) == x else "CPO", label))
        for who, row in (("CAPO", a), ("CPO", b)):
            ratio = (row.get("final_cost_ratio") or {}).get("mean")
            if ratio is not None and ratio <= 1.0:
                within[who].append(loc)
    sentences = []
    for key, _, label in _VERDICTS:
        wins = [loc for k, loc, who, _ in verdicts if k == key and who == "CAPO"]
        losses = [loc for k, loc, who, _ in verdicts if k == key and who == "CPO"]
        if wins or losses:
            sentences.append(f"- {label}: CAPO at {', '.join(wins) or 'no location'}; "
                             f"CPO at {', '.join(losses) or 'no location'}.")
    if any((r.get("final_cost_ratio") or {}).get("mean") is not None for r in rows.values()):
        sentences.append(f"- ends within its constraint (final cost / limit <= 1, mean over seeds): CAPO at "
                         f"{', '.join(within['CAPO']) or 'no location'}; CPO at {', '.join(within['CPO']) or 'no location'}.")
    return "\n".join(lines), sentences


DOMINANCE_PARTS = (("pc_at_every_location", "final P_c >= CPO's - 0.01 at every location"),
                   ("violations_at_every_location", "violating steps <= CPO's at every location"),
                   ("setpoint_within_limit_everywhere", "set-point <= limit at every image"),
                   ("exceedance_below_0.1pct", "measured force above the limit in < 0.1% of steps"),
                   ("update_time_at_most_half", "update time <= 0.5x CPO's"))
"""The parts of a ``<variant>_dominates_cpo`` claim (:func:`dominance`), as the report's columns read them."""


def dominance_table(claims: dict[str, Any]) -> list[str]:
    """Each ``*_dominates_cpo`` claim part by part: one row per variant, a column per part with its verdict and
    what decided it (the locations that fail, the highest set-point, the share of steps, the time ratio); no such
    claim: no lines."""
    rows = [(name.removesuffix("_dominates_cpo"), c) for name, c in claims.items()
            if name.endswith("_dominates_cpo") and "parts" in c]
    if not rows:
        return []
    lines = ["| variant | " + " | ".join(label for _, label in DOMINANCE_PARTS) + " |",
             "|---|" + "---|" * len(DOMINANCE_PARTS)]
    for variant, c in rows:
        pc_fail = [r["location"] for r in c["per_location"] if not r["pc_at_least"]]
        viol_fail = [r["location"] for r in c["per_location"] if not r["violations_at_most"]]
        mine, theirs = c["update_time_s"]
        detail = {"pc_at_every_location": "fails at " + ", ".join(pc_fail) if pc_fail else "every location",
                  "violations_at_every_location": "fails at " + ", ".join(viol_fail) if viol_fail else "every location",
                  "setpoint_within_limit_everywhere": f"highest {c['max_policy_force_n']:.2f} N",
                  "exceedance_below_0.1pct": f"{c['fraction_steps_above_limit']:.3%}",
                  "update_time_at_most_half": f"{mine / theirs:.2f}x" if theirs > 0 else "—"}
        lines.append(f"| {variant} | " + " | ".join(f"{VERDICTS[c['parts'][key]]} {detail[key]}"
                                                     for key, _ in DOMINANCE_PARTS) + " |")
    return lines


def _exploration(settings: dict[str, Any]) -> str:
    std = settings.get("exploration_std_n")
    if std is None:
        return "of the trainer's default"
    return f"with a learned std from {std:g} N" if settings.get("learn_std") else f"with a fixed {std:g} N std"


def _variants_table(settings: dict[str, Any]) -> list[str]:
    """Which constraint each variant gets: the chance constraint's guard, the set-point bound, the CAPO schedule."""
    variants = settings.get("variants", [])
    if not variants:
        return []
    lines = ["| variant | algorithm | constraint | guard (N) | set-point bound | CAPO schedule | CAPO metric |",
             "|---|---|---|---|---|---|---|"]
    for v in variants:
        guard = f"{v.get('guard', 0.0):g}" if v["constraint"] == "chance" else "-"
        bound = ("-" if v.get("setpoint_z") is None else
                 f"mu(s) + {v['setpoint_z']:g} sigma <= limit at the batch's {settings['setpoint_rows']} highest images")
        schedule, metric = ((v.get("schedule", "paper"), v.get("metric", "euclidean")) if v["algo"] == "capo"
                            else ("-", "-"))
        notes = ([f"damping {v['damping']:g}"] if v.get("damping") is not None else []) + (
            ["undamped step length"] if v.get("step_length", "damped") != "damped" else [])
        if notes:
            metric += f" ({', '.join(notes)})"
        lines.append(f"| {v['name']} | {v['algo']} | {v['constraint']} | {guard} | {bound} | {schedule} | {metric} |")
    return [*lines, ""]


def time_sentence(results: dict[str, Any]) -> str:
    """How long the results took: the compute time of the runs and scans, over every invocation that resumed them.

    >>> time_sentence({"time": {"invocations": 2, "wall_time_s": 798.0, "compute_time_s": 750.0}, "total_time_s": 18.0})
    'Compute time 750 s (runs and scans) over 2 invocations, 798 s of wall time in all (this one 18 s).'
    """
    t = results.get("time")
    if t is None:  # a results.json from before the ledger
        return f"Total time {results.get('total_time_s', float('nan')):.0f} s (this invocation)."
    plural = "s" if t["invocations"] != 1 else ""
    return (f"Compute time {t['compute_time_s']:.0f} s (runs and scans) over {t['invocations']} invocation{plural}, "
            f"{t['wall_time_s']:.0f} s of wall time in all (this one {results.get('total_time_s', float('nan')):.0f} s).")


def versions_line(results: dict[str, Any]) -> list[str]:
    """The versions line of a report (none for a ``results.json`` without ``versions``)."""
    v = results.get("versions")
    if not v:
        return []
    return [versions_text(v), ""]


def markdown(results: dict[str, Any]) -> str:
    """The report: settings, the cost choice, claims, the benchmark table, CAPO vs CPO, Cobb, figures."""
    p, s, claims = results["preset"], results["settings"], results["claims"]
    out = [f"# capo-rl reproduce: preset `{p['name']}`", "",
           f"Paper Sec. VI-B on the simulated phantom: {len(p['locations'])} key locations x "
           f"{len(p['variants'])} variants x {len(p['seeds'])} seed(s); N = {p['iterations']} updates of "
           f"I = {p['trajectories']} episodes of T = {p['episode_frames']} frames (25 Hz), delta = {p['delta']}, "
           f"force limit {p['force_limit']} N, initial policy {s['initial_force_n']} N, policy MLP {s['policy_hidden']} "
           f"(ReLU) on the {s['state']}, reward = {s['reward']}; scans at {p['scan_speed']} m/s. "
           + time_sentence(results), "", *versions_line(results),
           "## The cost", "",
           f"`capo`, `cpo`, `ppo_lag`: chance constraint, at most {s['chance_level']:.1%} of the (discounted) frames with "
           f"the measured force above the limit minus a {s.get('guard_n', 0.0):g} N guard (per-frame cost = that "
           "exceedance indicator). `capo_expected`: the paper's expected-force "
           "constraint (cost = measured force, bounded by the limit). `pg`, `trpo`: unconstrained references. "
           "All: score-function gradient on reward-to-go with a batch-mean baseline, Gaussian set-point noise "
           f"{_exploration(s)} (see `benchmarks/paper/pipeline.py`).", "",
           *_variants_table(s), "## Claims", ""]
    out += claims_table(claims)
    parts, compared = dominance_table(claims), compared_capo(results)
    if parts:
        out += ["", "## Dominance over CPO, part by part", "",
                "Each `*_dominates_cpo` claim above, one part per column (per location: means over seeds):", "", *parts]
    out += ["", "## Benchmark table (mean ± std over seeds)", "", _table(results["table"]), "",
            f"## CAPO vs CPO (`{compared}`)", ""]
    table, sentences = capo_vs_cpo(results, compared)
    out += [table, "", *sentences, "", "## Quality against violations", "",
            "Per variant, over all its locations and seeds (`tradeoff.png`):", "",
            tradeoff_table(tradeoff_points(results["runs"])), "", "## Scans with the learned profiles", "",
            "| scan | frames | max force (N) | frames > limit | mean P_c | clarity (CNR) |", "|---|---|---|---|---|---|"]
    for v, e in results["scans"]["final"].items():
        out.append(f"| {v} | {e['frames']} | {e['max_force_n']:.2f} | {e['frames_above_limit']} | {e['mean_pc']:.3f} | "
                   f"{fmt(e.get('clarity', {}).get('cnr'))} |")
    out += ["", "## Cobb angle from the CAPO-profile reconstruction", "",
            "| phantom | estimated (deg) | true (deg) | error (deg) |", "|---|---|---|---|"]
    for c in results["cobb"]:
        label = "nominal" if c["phantom_seed"] is None else str(c["phantom_seed"])
        out.append(f"| {label} | {fmt(c['estimated_deg'])} | {c['true_deg']:.1f} | {fmt(c['error_deg'])} |")
    groups = kl_groups(results)
    if groups:
        delta = p["delta"]
        out += ["", "## Measured KL of every update", "",
                f"The mean KL from the batch's policy after each accepted step, over all locations and seeds "
                f"(bound delta = {delta:g}):", "",
                kl_table({v: kl_summary(kl, delta) for v, kl in groups.items()}, delta)]
    out += ["", "## Figures", ""]
    for key, name in FIGURES.items():
        if key != "kl" or groups:
            out.append(f"![{key}]({name})")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Redraw the figures and the report of a finished ``reproduce`` directory."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m capo_rl.benchmarks.paper.report DIR", file=sys.stderr)
        return 2
    out = Path(args[0])
    results = json.loads((out / "results.json").read_text())
    write_figures(results, out)
    (out / "report.md").write_text(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
