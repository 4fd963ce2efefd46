"""Choose among trained detectors on the validation phantoms, by the perception loop's own criteria.

Training runs of the same recipe differ (the seed alone moves the thoracic Fig. 8 and the lateral test
across their targets), so a detector is chosen, like any model, on data that neither trained it nor
judges it: the validation phantoms (``DetectorTrainConfig().val_phantoms``, 1100-1101), disjoint from
the training phantoms, the held-out ones and the RL phantom. Only then is the chosen one confirmed on the
held-out phantoms (``detector_bench --val-phantoms 2000-2019``).

The frames are rendered once and every checkpoint scores the same frames:

- Fig. 8 on each validation phantom: every key location, each force of ``FIG8_FORCES`` held for 1.5 s,
  ``FIG8_SEEDS`` noise seeds (check: Spearman rho >= 0.9 at each phantom and location);
- the lateral test on the validation phantoms (check: the largest ``P_c`` with the tip out of view
  <= 0.2 at each location, over the phantoms).

Checkpoints are ranked by the number of checks they meet, then by their summed shortfall (how far the
missed ones fall short of their targets). Writes ``detector_select.md`` and ``detector_select.json``.

Example::

    python -m capo_rl.benchmarks.speed.detector_select --out runs/select \\
        --checkpoints seed0=runs/det0/checkpoint_best.pt,seed1=runs/det1/checkpoint_best.pt
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from capo_rl.algos.detector_training import DetectorTrainConfig
from capo_rl.benchmarks.speed.detector_bench import (
    FIG8_FORCES,
    FIG8_SEEDS,
    LATERAL_TARGET,
    RHO_TARGET,
    fig8_summary,
    lateral_frames,
    score_lateral,
    settled_frames,
)
from capo_rl.envs.imaging.scoring import DetectorScorer
from capo_rl.envs.physics.phantom import KEY_LOCATIONS, Phantom
from capo_rl.envs.simulator import UltrasoundSim


def record(phantom_seeds, seeds=FIG8_SEEDS, forces=FIG8_FORCES, progress: bool = False) -> dict:
    """The frames every candidate is scored on: ``fig8[(phantom, location)][i]``, the settled images at
    ``forces[i]`` as an array (seeds, frames, H, W); ``lateral``, ``lateral_frames`` of ``phantom_seeds``."""
    holds = [(p, loc, f) for p in phantom_seeds for loc in KEY_LOCATIONS for f in forces]
    fig8, sims = {}, {}
    for p, loc, f in tqdm(holds, desc="Fig. 8 holds", unit="hold", disable=not progress):
        if p not in sims:  # one simulator per phantom, built once (hold_force resets it for every hold)
            sims[p] = UltrasoundSim(phantom=Phantom(phantom_seed=p))
        sim = sims[p]
        images = np.stack([np.stack([b.image for b in settled_frames(sim, loc, f, s)]) for s in seeds])
        fig8.setdefault((p, loc), []).append(images)
    return {"phantoms": list(phantom_seeds), "seeds": list(seeds), "forces": list(forces), "fig8": fig8,
            "lateral": lateral_frames(phantom_seeds)}


def _p_c(scorer, images: np.ndarray) -> np.ndarray:
    """``P_c`` of every image of an array (..., H, W), in its shape (...)."""
    return scorer.locate(images.reshape(-1, *images.shape[-2:]))[0].reshape(images.shape[:-2])


def assess(scorer, recording: dict) -> dict:
    """One candidate on ``recording``: Fig. 8 per ``"phantom/location"``, the lateral test per location, and
    its ``checks`` (each with its value, target, ``met`` and ``shortfall``), ``met`` and ``shortfall`` in all."""
    fig8 = fig8_summary({f"{p}/{loc}": [_p_c(scorer, images) for images in per_force]
                         for (p, loc), per_force in recording["fig8"].items()}, recording["forces"])
    lateral = score_lateral(scorer, recording["lateral"])
    rhos = {name: r["spearman_rho"] if math.isfinite(r["spearman_rho"]) else -1.0 for name, r in fig8.items()}
    # a flat curve has no rank correlation (NaN): it counts as the worst, rho -1
    checks = [{"check": f"Fig. 8 rho {name}", "value": rho, "target": f">= {RHO_TARGET:g}",
               "met": bool(rho >= RHO_TARGET), "shortfall": max(0.0, RHO_TARGET - rho)} for name, rho in rhos.items()]
    checks += [{"check": f"lateral {loc}", "value": r["max_p_c"], "target": f"<= {LATERAL_TARGET:g}",
                "met": r["met"], "shortfall": max(0.0, r["max_p_c"] - LATERAL_TARGET)} for loc, r in lateral.items()]
    return {"fig8": fig8, "lateral": lateral, "checks": checks, "met": sum(c["met"] for c in checks),
            "of": len(checks), "shortfall": float(sum(c["shortfall"] for c in checks))}


def rank(assessments: dict[str, dict]) -> list[str]:
    """Candidate names, best first: most checks met, then the least summed shortfall.

    >>> rank({"a": {"met": 3, "shortfall": 0.1}, "b": {"met": 4, "shortfall": 0.5}, "c": {"met": 4, "shortfall": 0.2}})
    ['c', 'b', 'a']
    """
    return sorted(assessments, key=lambda name: (-assessments[name]["met"], assessments[name]["shortfall"]))


def parse_checkpoints(text: str) -> dict[str, Path]:
    """``name=path,name=path`` as a dict; one line naming the bad entry otherwise.

    >>> parse_checkpoints("seed0=a.pt,seed1=b.pt")
    {'seed0': PosixPath('a.pt'), 'seed1': PosixPath('b.pt')}
    """
    out = {}
    for entry in text.split(","):
        name, sep, path = entry.partition("=")
        if not (sep and name.strip() and path.strip()):
            raise ValueError(f"checkpoint entry {entry!r}: expected name=path, e.g. seed0=runs/det0/checkpoint_best.pt")
        if name.strip() in out:
            raise ValueError(f"checkpoint name {name.strip()!r} is given twice")
        out[name.strip()] = Path(path.strip())
    return out


def report_lines(assessments: dict[str, dict], phantoms) -> list[str]:
    """The Markdown report: the ranking, then each check per candidate."""
    order = rank(assessments)
    lines = ["# Detector selection on the validation phantoms " + str(list(phantoms)), "",
             "| rank | candidate | checks met | summed shortfall |", "|---:|---|---:|---:|"]
    lines += [f"| {i} | {name} | {assessments[name]['met']} of {assessments[name]['of']} | "
              f"{assessments[name]['shortfall']:.3f} |" for i, name in enumerate(order, 1)]
    checks = [c["check"] for c in assessments[order[0]]["checks"]]
    lines += ["", "| check | target | " + " | ".join(order) + " |", "|---|---|" + "---:|" * len(order)]
    for i, check in enumerate(checks):
        cells = [f"{assessments[n]['checks'][i]['value']:.3f}{'' if assessments[n]['checks'][i]['met'] else ' ✗'}"
                 for n in order]
        lines.append(f"| {check} | {assessments[order[0]]['checks'][i]['target']} | " + " | ".join(cells) + " |")
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--checkpoints", required=True, help="name=path,name=path (detector checkpoints)")
    parser.add_argument("--phantoms", default=None, help="validation phantom seeds (default: the training config's)")
    args = parser.parse_args(argv)
    from capo_rl.envs.imaging.dataset import parse_seeds

    try:
        checkpoints = parse_checkpoints(args.checkpoints)
        phantoms = parse_seeds(args.phantoms) if args.phantoms else list(DetectorTrainConfig().val_phantoms)
    except ValueError as err:
        parser.error(str(err))
    missing = [str(p) for p in checkpoints.values() if not p.is_file()]
    if missing:
        parser.error(f"checkpoint file(s) not found: {', '.join(missing)}")
    scorers = {name: DetectorScorer(path) for name, path in checkpoints.items()}
    recording = record(phantoms, progress=True)
    assessments = {name: assess(scorers[name], recording) for name in tqdm(scorers, desc="scoring", unit="detector")}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "detector_select.json").write_text(json.dumps(
        {"phantoms": phantoms, "checkpoints": {k: str(v) for k, v in checkpoints.items()},
         "ranking": rank(assessments), "candidates": assessments}, indent=2))
    lines = report_lines(assessments, phantoms)
    (args.out / "detector_select.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
