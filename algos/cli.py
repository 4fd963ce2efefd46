"""The ``capo-rl`` command line.

``capo-rl train --algo capo --env capo_rl/PendulumCost-v0 --out runs/demo iterations=20 hidden=32,32``
``capo-rl train-detector --size small --out runs/detector --seed 0``
``capo-rl reproduce --preset quick --out runs/reproduce_quick``

Design rule: the library ``capo_rl`` must not import ``capo_rl.algos`` (the scripts) at module
level, so ``import capo_rl.algos.cli`` stays light and the library never depends on the scripts; the
trainer and its config are imported inside the functions below, when a command runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

EXIT_USAGE = 2
"""Exit status for a configuration error (argparse's own usage-error status)."""


def build_parser() -> argparse.ArgumentParser:
    """The ``capo-rl`` argument parser (``train`` sub-command)."""
    from capo_rl.algos.config import ALGOS, TrainConfig  # lazy: see the module docstring

    parser = argparse.ArgumentParser(prog="capo-rl", description="Constraint-aware policy optimization on TorchRL.")
    commands = parser.add_subparsers(dest="command", required=True)
    train = commands.add_parser(
        "train", help="train one algorithm on one environment",
        description="Train ALGO on ENV; any TrainConfig field can be set as key=value "
                    f"(keys: {', '.join(f.name for f in TrainConfig.__dataclass_fields__.values())}).",
        epilog="example: capo-rl train --algo capo --env capo_rl/PendulumCost-v0 --out runs/demo "
               "iterations=20 max_episode_steps=100 cost_limit=5")
    train.add_argument("--algo", required=True, choices=ALGOS, help="the policy-optimization algorithm")
    train.add_argument("--env", required=True,
                       help="a Gymnasium id (also module:Env-v0) or a TorchRL env factory module:function")
    train.add_argument("--out", default=None, help="run directory (default runs/<algo>_<env>_s<seed>)")
    train.add_argument("--overwrite", action="store_true", help="reuse an existing non-empty run directory")
    train.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. seed=1 hidden=32,32")
    detector = commands.add_parser(
        "train-detector", help="train the spinous-process detector on simulator frames",
        description="Render labelled B-mode frames from phantom variants, train the detector (ResNet18 topology, "
                    "heatmap head), validate on unseen variants; writes checkpoints, metrics.csv and summary.json.",
        epilog="example: capo-rl train-detector --size small --out runs/detector --seed 0")
    detector.add_argument("--size", default="small", choices=("small", "paper"), help="network width preset")
    detector.add_argument("--out", required=True, help="run directory (must be new or empty)")
    detector.add_argument("--seed", type=int, default=0)
    detector.add_argument("--epochs", type=int, default=None)
    detector.add_argument("--frames-per-phantom", type=int, default=None)
    detector.add_argument("--train-phantoms", default=None, help="phantom seeds, e.g. 0-5")
    detector.add_argument("--val-phantoms", default=None, help="held-out phantom seeds, e.g. 100,101")
    from capo_rl.benchmarks.paper.pipeline import add_arguments  # lazy: see the module docstring

    reproduce = commands.add_parser(
        "reproduce", help="the paper's experiment end to end (Sec. VI-B): learn, profile, scan, reconstruct, report",
        description="Per-location learning at the six key locations for CAPO and the baselines, Fig. 9-12, the Cobb "
                    "angle from the reconstruction, report.md and results.json in --out. Rerun to resume.",
        epilog="example: capo-rl reproduce --preset quick --out runs/reproduce_quick")
    add_arguments(reproduce)
    return parser


def _train_detector(args: argparse.Namespace) -> int:
    """Run ``train-detector``; a configuration error prints one line and returns :data:`EXIT_USAGE`."""
    from capo_rl.algos.detector_training import DetectorTrainConfig, train_detector
    from capo_rl.envs.imaging.dataset import parse_seeds  # lazy: see the module docstring

    fields = {"size": args.size, "seed": args.seed}
    for name in ("epochs", "frames_per_phantom"):
        if getattr(args, name) is not None:
            fields[name] = getattr(args, name)
    try:
        for name in ("train_phantoms", "val_phantoms"):
            if getattr(args, name) is not None:
                fields[name] = tuple(parse_seeds(getattr(args, name)))
        summary = train_detector(DetectorTrainConfig(**fields), args.out)
    except (ValueError, FileExistsError) as err:
        print(f"capo-rl: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    print(json.dumps(summary["best"]))
    return 0


def _train(args: argparse.Namespace) -> int:
    """Run ``train``; a configuration error prints one line to stderr and returns :data:`EXIT_USAGE`."""
    from capo_rl.algos.config import config_for  # lazy: see the module docstring
    from capo_rl.algos.trainer import AlgorithmUnavailableError, train

    fields = {"overwrite": True} if args.overwrite else {}
    if args.out is not None:
        fields["out"] = args.out
    try:
        cfg = config_for(args.algo, args.env, args.overrides, **fields)
        summary = train(cfg)
    except (ValueError, FileExistsError, AlgorithmUnavailableError) as err:
        print(f"capo-rl: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    print(json.dumps({"run_dir": cfg.run_dir, **summary}))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``capo-rl`` console script; returns the exit status.

    A configuration error (bad key or value, an existing run directory, an unavailable
    algorithm) prints one line to stderr and returns :data:`EXIT_USAGE`.
    """
    args = build_parser().parse_args(argv)
    if args.command == "reproduce":
        from capo_rl.benchmarks.paper.pipeline import run_from_args

        return run_from_args(args)
    return _train_detector(args) if args.command == "train-detector" else _train(args)


if __name__ == "__main__":
    sys.exit(main())
