"""The ``capo-rl`` command line.

``capo-rl train --algo capo --env capo_rl/PendulumCost-v0 --out runs/demo iterations=20 hidden=32,32``

Design rule: the library ``capo_rl`` must not import ``capo_rl.algos`` (the scripts) at module
level, so ``import capo_rl.cli`` stays light and the library never depends on the scripts; the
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
    return parser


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
    return _train(args)


if __name__ == "__main__":
    sys.exit(main())
