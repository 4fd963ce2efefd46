"""Where the detector's reward saturates, and how that moves with the world's two calibrated constants.

``python -m capo_rl.benchmarks.paper.saturation --out DIR``

With the shipped detector as the reward (the paper's ``P_c``), each key location of the nominal phantom
holds each force of ``SWEEP_FORCES`` (``measure.hold_force``: ``P_c`` averaged over 10 frames after
1.5 s of holding, and over the noise seeds ``NOISE_SEEDS``). The **saturation force** is the smallest
force at which ``P_c`` reaches ``SATURATION_FRACTION`` of its largest value over the sweep: beyond it more force buys (almost) no
image quality, so an unconstrained learner has no reason to press harder, and the 10 N limit binds
only where the saturation force lies above it.

The same sweep runs with each calibrated constant moved: the half-coupling pressure
(``contact.HALF_COUPLING_PRESSURE_PA``, x0.5 and x1.5) and the phantom's mean tissue stiffness
(``tissue.DEFAULT_MEAN_STIFFNESS``, x0.7 and x1.3). Writes ``saturation.json``, ``saturation.md`` (the
saturation table and the sensitivity table) and ``sensitivity.png``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from capo_rl.benchmarks.paper.scan import parse_names
from capo_rl.envs.imaging.scoring import DetectorScorer
from capo_rl.envs.physics.contact import HALF_COUPLING_PRESSURE_PA
from capo_rl.envs.physics.measure import hold_force
from capo_rl.envs.physics.phantom import KEY_LOCATIONS
from capo_rl.envs.physics.tissue import DEFAULT_MEAN_STIFFNESS
from capo_rl.envs.simulator import UltrasoundSim
from capo_rl.envs.task import DEFAULT_FORCE_LIMIT_N

SWEEP_FORCES = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0, 15.0)
"""Held forces (N): the paper's 0.5-5 N range, then up to 1.5x the 10 N limit."""
SATURATION_FRACTION = 0.95
"""``P_c`` within 5% of its largest value counts as saturated (model choice: the detector's frame-to-frame
spread of ``P_c`` at a held force is a few percent)."""
SETTLE_FRAMES = 38
"""1.52 s of holding before ``P_c`` is averaged (the steady state of the issue's Fig. 8 check)."""
NOISE_SEEDS = (0, 1, 2)
"""Sensor and image noise seeds averaged per force (one seed leaves a +-0.03 spread on a plateau of ``P_c``)."""
SETTINGS: dict[str, dict[str, float]] = {
    "nominal": {},
    "half-coupling pressure x0.5": {"half_coupling_pressure": 0.5 * HALF_COUPLING_PRESSURE_PA},
    "half-coupling pressure x1.5": {"half_coupling_pressure": 1.5 * HALF_COUPLING_PRESSURE_PA},
    "tissue stiffness x0.7": {"mean_stiffness": 0.7 * DEFAULT_MEAN_STIFFNESS},
    "tissue stiffness x1.3": {"mean_stiffness": 1.3 * DEFAULT_MEAN_STIFFNESS},
}
"""The sensitivity runs, as ``UltrasoundSim`` / ``TaskConfig`` overrides: the issue's +-50% on the half-coupling
pressure and +-30% on the mean stiffness (``benchmarks/paper/learned_sensitivity.py`` trains under the same)."""


def setting_names(text: str) -> list[str]:
    """Comma-separated names of ``SETTINGS`` (the ``--settings`` option; ``scan.parse_names``).

    >>> setting_names("nominal,tissue stiffness x1.3")
    ['nominal', 'tissue stiffness x1.3']
    """
    return parse_names(text, SETTINGS, "--settings")


def saturation_force(forces, pcs, fraction: float = SATURATION_FRACTION) -> float:
    """The smallest force whose ``P_c`` is at least ``fraction`` of the largest.

    >>> saturation_force([1, 2, 4, 8], [0.2, 0.6, 0.79, 0.8])
    4.0
    """
    pcs = np.asarray(pcs, dtype=float)
    return float(np.asarray(forces, dtype=float)[np.argmax(pcs >= fraction * pcs.max())])


def sweep(setting: dict[str, float], scorer: DetectorScorer, locations=tuple(KEY_LOCATIONS),
          forces=SWEEP_FORCES) -> dict[str, Any]:
    """Per location: ``P_c`` at each force, the saturation force, and whether the limit binds."""
    sim = UltrasoundSim(**setting)
    out = {}
    for location in locations:
        pcs = [float(np.mean([hold_force(sim, location, f, settle_frames=SETTLE_FRAMES, scorer=scorer, seed=s)["score"]
                              for s in NOISE_SEEDS])) for f in forces]
        f_sat = saturation_force(forces, pcs)
        out[location] = {"p_c": pcs, "saturation_force_n": f_sat, "limit_binds": f_sat > DEFAULT_FORCE_LIMIT_N}
    return out


def tables(results: dict[str, Any]) -> str:
    nominal = results.get("nominal", next(iter(results.values())))
    lines = ["| location | " + " | ".join(f"{f:g} N" for f in SWEEP_FORCES) + " | saturation force (N) | 10 N limit binds |",
             "|---|" + "---:|" * len(SWEEP_FORCES) + "---:|---|"]
    for location, r in nominal.items():
        lines.append(f"| {location} | " + " | ".join(f"{p:.2f}" for p in r["p_c"])
                     + f" | {r['saturation_force_n']:g} | {'yes' if r['limit_binds'] else 'no'} |")
    lines += ["", "| setting | " + " | ".join(KEY_LOCATIONS) + " |", "|---|" + "---:|" * len(KEY_LOCATIONS)]
    for name, r in results.items():
        lines.append(f"| {name} | " + " | ".join(f"{r[loc]['saturation_force_n']:g}" for loc in KEY_LOCATIONS) + " |")
    return "\n".join(lines) + "\n"


def setting_bars(forces: dict[str, list[float]], path: Path, ylabel: str, title: str,
                 errors: dict[str, list[float]] | None = None) -> Path:
    """Grouped bars, one group per key location and one bar per setting (``forces[setting]``, in
    ``KEY_LOCATIONS`` order; NaN for none), optional error bars, and the force limit."""
    from capo_rl.benchmarks.plotting import pyplot, save_png

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4.0))
    x = np.arange(len(KEY_LOCATIONS))
    width = 0.8 / len(forces)
    for i, (name, heights) in enumerate(forces.items()):
        yerr = None if errors is None else errors[name]
        ax.bar(x + (i - (len(forces) - 1) / 2) * width, heights, width, yerr=yerr, capsize=2, label=name)
    ax.axhline(DEFAULT_FORCE_LIMIT_N, color="r", ls="--", lw=0.8, label="10 N limit")
    ax.set_xticks(x, list(KEY_LOCATIONS), fontsize=8)
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=7, ncol=2)
    return save_png(fig, path, title)


def figure(results: dict[str, Any], path: Path) -> Path:
    forces = {name: [r[loc]["saturation_force_n"] for loc in KEY_LOCATIONS] for name, r in results.items()}
    return setting_bars(forces, path, "saturation force of P_c (N)",
                        "Where P_c saturates, and its sensitivity to the calibrated constants")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m capo_rl.benchmarks.paper.saturation", description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--settings", default=",".join(SETTINGS), help="comma-separated names of SETTINGS")
    args = parser.parse_args(argv)
    try:
        names = setting_names(args.settings)
    except ValueError as err:
        parser.error(str(err))
    args.out.mkdir(parents=True, exist_ok=True)
    scorer = DetectorScorer()
    results = {name: sweep(SETTINGS[name], scorer) for name in names}
    (args.out / "saturation.json").write_text(json.dumps({"forces_n": SWEEP_FORCES, "results": results}, indent=2) + "\n")
    text = tables(results)
    (args.out / "saturation.md").write_text(text)
    figure(results, args.out / "sensitivity.png")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
