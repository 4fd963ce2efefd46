"""The ``capo-rl`` command line.

``capo-rl train --algo capo --env capo_rl/PendulumCost-v0 --out runs/demo iterations=20 hidden=32,32``
``capo-rl train --algo cpo --env capo_rl/SafetyHalfCheetahVelocity-v1 --preset standard seed=1``
``capo-rl train-detector --size small --out runs/detector --seed 0``
``capo-rl reproduce --preset quick --out runs/reproduce_quick``

``train`` and ``train-detector`` live here; ``reproduce``, ``benchmark`` and ``scan`` come from ``capo_rl.benchmarks``
through the :data:`COMMAND_GROUP` entry points, so this module imports only what lies below it (``capo_rl.algos``,
``capo_rl.envs``).

``capo-rl --help`` (and each command's) stays light: every parser is built from modules that import neither
torch nor the simulator (:mod:`capo_rl.algos.choices`, :mod:`capo_rl.algos.presets`, the plugins' light
``register`` modules); a command imports its heavy modules only when it runs (``tests/algos/test_cli_imports.py``).
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import sys
from collections.abc import Sequence

from capo_rl.algos.choices import ALGOS, DETECTOR_SIZE_NAMES, train_config_keys
from capo_rl.algos.presets import PRESET_NAMES

EXIT_USAGE = 2
TRAIN_THREADS = 1
"""``capo-rl train --threads`` default: torch's intra-op threads per run, also every benchmark's and sweep's
(``capo_rl.benchmarks.workers.RUN_THREADS`` is this value). Measured 2026-12-24 on the 2-core machine with two other training runs
beside it: one PPO-Lag update (4 epochs of 64-step minibatches, 64x64 policy, 10000 steps) took 1.7 s on one thread
and 12.7 s on two (torch's default, one per core), the threads waiting on each other."""
"""Exit status for a configuration error (argparse's own usage-error status)."""


COMMAND_GROUP = "capo_rl.commands"
"""Entry-point group of the commands other layers add to ``capo-rl`` (``setup.cfg``): each entry is a
``register(subparsers)`` that adds one sub-command and sets ``run_command(args) -> int`` as its default.
The paper reproduction (``capo_rl.benchmarks``) is one; this module never imports it, so the layers'
imports keep pointing down (benchmarks -> algos). ``register`` must build its parser without importing torch or the
simulator (``capo-rl --help`` loads every entry); ``run_command`` imports what the command needs."""


def plugin_commands() -> list:
    """The ``register`` functions of the installed :data:`COMMAND_GROUP` entry points, sorted by name.

    >>> "reproduce" in [e.name for e in importlib.metadata.entry_points(group=COMMAND_GROUP)]
    True
    """
    entries = sorted(importlib.metadata.entry_points(group=COMMAND_GROUP), key=lambda e: e.name)
    return [entry.load() for entry in entries]


class OneLineParser(argparse.ArgumentParser):
    """argparse with a one-line usage error (``capo-rl train: error: ...``, exit :data:`EXIT_USAGE`), without the usage
    block argparse prints first; ``--help`` still shows it. Sub-commands inherit the class."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``capo-rl`` argument parser (``train`` sub-command)."""

    parser = OneLineParser(prog="capo-rl", description="Constraint-aware policy optimization on TorchRL.")
    commands = parser.add_subparsers(dest="command", required=True)
    train = commands.add_parser(
        "train", help="train one algorithm on one environment",
        description="Train ALGO on ENV; any TrainConfig field can be set as key=value "
                    f"(keys: {', '.join(train_config_keys())}).",
        epilog="example: capo-rl train --algo capo --env capo_rl/PendulumCost-v0 --out runs/demo "
               "iterations=20 max_episode_steps=100 cost_limit=5")
    train.add_argument("--algo", required=True, choices=ALGOS, help="the policy-optimization algorithm")
    train.add_argument("--env", required=True,
                       help="a Gymnasium id (also module:Env-v0) or a TorchRL env factory module:function")
    train.add_argument("--preset", default="paper", choices=PRESET_NAMES,
                       help="starting settings: 'paper' (the paper's Sec. VI-B) or 'standard' (continuous-control "
                            "safe RL as OmniSafe configures it: GAE critics, 10000-step batches, observation "
                            "normalization, cost limit 25 on the undiscounted episode cost); key=value overrides win")
    train.add_argument("--out", default=None, help="run directory (default runs/<algo>_<env>_s<seed>)")
    train.add_argument("--overwrite", action="store_true", help="reuse an existing non-empty run directory")
    train.add_argument("--threads", type=_positive_int, default=TRAIN_THREADS,
                       help=f"torch intra-op threads (default {TRAIN_THREADS}, the benchmarks' setting; more can help "
                            "a large image policy on an otherwise idle machine)")
    train.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. seed=1 hidden=32,32")
    detector = commands.add_parser(
        "train-detector", help="train the spinous-process detector on simulator frames",
        description="Render labelled B-mode frames from phantom variants, train the detector (ResNet18 topology, "
                    "heatmap head), validate on unseen variants; writes checkpoints, metrics.csv and summary.json.",
        epilog="example: capo-rl train-detector --size small --out runs/detector --seed 0")
    detector.add_argument("--size", default="small", choices=DETECTOR_SIZE_NAMES, help="network width preset")
    detector.add_argument("--out", required=True, help="run directory (must be new or empty)")
    detector.add_argument("--seed", type=int, default=0)
    detector.add_argument("--epochs", type=int, default=None)
    detector.add_argument("--frames-per-phantom", type=int, default=None)
    detector.add_argument("--train-phantoms", default=None, help="phantom seeds, e.g. 0-5")
    detector.add_argument("--val-phantoms", default=None, help="held-out phantom seeds, e.g. 100,101")
    detector.add_argument("--lr", type=float, default=None, help="peak learning rate (default 2e-3)")
    detector.add_argument("--init-from", default=None, metavar="CHECKPOINT",
                          help="start from this detector's weights (fine-tuning after a change of the world)")
    for register in plugin_commands():
        register(commands)
    return parser


def _train_detector(args: argparse.Namespace) -> int:
    """Run ``train-detector``; a configuration error prints one line and returns :data:`EXIT_USAGE`."""
    # the trainer (torchrl's collectors) before the simulator: importing dm_control.composer turns every
    # DeprecationWarning on for the process (warnings.simplefilter("always")), and torchrl's collectors warn on import
    import capo_rl.algos.trainer as trainer
    from capo_rl.algos.detector_training import DetectorTrainConfig, train_detector
    from capo_rl.envs.imaging.dataset import parse_seeds

    fields = {"size": args.size, "seed": args.seed}
    for name in ("epochs", "frames_per_phantom", "lr", "init_from"):
        if getattr(args, name) is not None:
            fields[name] = getattr(args, name)
    try:
        for name in ("train_phantoms", "val_phantoms"):
            if getattr(args, name) is not None:
                fields[name] = tuple(parse_seeds(getattr(args, name)))
        trainer.check_writable(args.out)
        summary = train_detector(DetectorTrainConfig(**fields), args.out)
    except (ValueError, FileExistsError, FileNotFoundError) as err:
        print(f"capo-rl: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    print(json.dumps(summary["best"]))
    return 0


def _positive_int(text: str) -> int:
    """An integer >= 1 (``--threads``), else argparse's one-line error naming the value."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer >= 1")
    return value


def _train(args: argparse.Namespace) -> int:
    """Run ``train``; a configuration error prints one line to stderr and returns :data:`EXIT_USAGE`."""
    import torch

    from capo_rl.algos.config import config_for
    from capo_rl.algos.trainer import train

    torch.set_num_threads(args.threads)

    fields = {"overwrite": True} if args.overwrite else {}
    if args.out is not None:
        fields["out"] = args.out
    try:
        cfg = config_for(args.algo, args.env, args.overrides, preset=args.preset, **fields)
        summary = train(cfg)
    except (ValueError, FileExistsError) as err:
        print(f"capo-rl: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    print(json.dumps({"run_dir": cfg.run_dir, **summary}))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``capo-rl`` console script; returns the exit status.

    A configuration error (bad key or value, a field the algorithm does not use, an existing run
    directory) prints one line to stderr and returns :data:`EXIT_USAGE`.
    """
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as done:  # --help (0) or a one-line usage error (EXIT_USAGE), already printed
        return int(done.code or 0)
    if hasattr(args, "run_command"):  # a plugin command (see plugin_commands)
        return args.run_command(args)
    return _train_detector(args) if args.command == "train-detector" else _train(args)


if __name__ == "__main__":
    sys.exit(main())
