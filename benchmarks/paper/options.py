"""The ``capo-rl reproduce`` and ``capo-rl scan`` options, in a module that imports nothing heavy.

``capo-rl --help`` builds these parsers, and the modules that own the names and defaults they show
(:mod:`~capo_rl.benchmarks.paper.pipeline`, :mod:`~capo_rl.benchmarks.paper.scan`, the world's modules under
``capo_rl.envs``) import torch, MuJoCo or numba. So the values live here as plain copies, and each owner's
user checks them on import (:func:`capo_rl.algos.choices.check_listed`): a drift is an ImportError-time
AssertionError, never a stale ``--help``.

| copy here | source | checked by |
|---|---|---|
| :data:`PRESET_NAMES` | ``pipeline.PRESETS`` (sorted) | ``pipeline`` |
| :data:`VARIANT_NAMES` | ``pipeline.VARIANTS`` | ``pipeline`` |
| :data:`KEY_LOCATION_NAMES` | ``capo_rl.envs.physics.phantom.KEY_LOCATIONS`` | ``pipeline`` |
| :data:`HALF_COUPLING_PRESSURE_PA` | ``capo_rl.envs.physics.contact`` | ``pipeline`` |
| :data:`DEFAULT_MEAN_STIFFNESS` | ``capo_rl.envs.physics.tissue`` | ``pipeline`` |
| :data:`PLANNERS` | ``capo_rl.envs.task.PLANNERS`` | ``scan`` |
| :data:`SCAN_SPEED_M_PER_S` | ``capo_rl.envs.physics.control`` | ``scan`` |
| :data:`DEFAULT_FORCE_LIMIT_N` | ``capo_rl.envs.task`` | ``scan`` |

The commands themselves are registered by :mod:`capo_rl.benchmarks.paper.cli`.

Examples:
    >>> import argparse
    >>> parser = argparse.ArgumentParser()
    >>> add_scan_arguments(parser)
    >>> args = parser.parse_args(["--out", "x"])
    >>> args.planner, args.scan_speed, args.force_limit, args.profile
    ('detector', 0.003, 10.0, 'constant:8')
"""

from __future__ import annotations

import argparse

PRESET_NAMES = ("paper", "quick")
"""``reproduce --preset`` choices: the sweep presets of :data:`capo_rl.benchmarks.paper.pipeline.PRESETS`, sorted."""
VARIANT_NAMES = ("capo", "capo_setpoint", "capo_guard0", "capo_converged", "capo_fisher", "capo_fisher_setpoint",
                 "capo_expected", "pg", "trpo", "cpo", "cpo_guard0", "ppo_lag")
"""The names of :data:`capo_rl.benchmarks.paper.pipeline.VARIANTS`, in order (``reproduce --variants``)."""
KEY_LOCATION_NAMES = ("lumbar_1", "lumbar_2", "lumbar_3", "thoracic_1", "thoracic_2", "thoracic_3")
"""The six key locations of :data:`capo_rl.envs.physics.phantom.KEY_LOCATIONS`, in order (``reproduce --locations``)."""
HALF_COUPLING_PRESSURE_PA = 6.0e3
"""The world's calibrated half-coupling pressure (:data:`capo_rl.envs.physics.contact.HALF_COUPLING_PRESSURE_PA`)."""
DEFAULT_MEAN_STIFFNESS = 195.0
"""The phantom's mean tissue stiffness, N/m (:data:`capo_rl.envs.physics.tissue.DEFAULT_MEAN_STIFFNESS`)."""
PLANNERS = ("detector", "truth")
"""``scan --planner`` choices (:data:`capo_rl.envs.task.PLANNERS`)."""
SCAN_SPEED_M_PER_S = 0.003
"""``scan --scan-speed`` default (:data:`capo_rl.envs.physics.control.SCAN_SPEED_M_PER_S`)."""
DEFAULT_FORCE_LIMIT_N = 10.0
"""``scan --force-limit`` default (:data:`capo_rl.envs.task.DEFAULT_FORCE_LIMIT_N`)."""


def add_reproduce_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``capo-rl reproduce`` options (also ``python -m capo_rl.benchmarks.paper.pipeline``'s)."""
    parser.add_argument("--preset", default="quick", choices=PRESET_NAMES,
                        help="quick: 1 seed, 20 updates, faster scans (about 6 min on 2 cores); "
                             "paper: the paper's settings, 3 seeds")
    parser.add_argument("--out", required=True, help="output directory; rerun the same command to resume")
    parser.add_argument("--seeds", default=None, help="override the preset's seeds, e.g. 0-2 or 0,3")
    parser.add_argument("--locations", default=None, help=f"comma-separated subset of {','.join(KEY_LOCATION_NAMES)}")
    parser.add_argument("--variants", default=None, help=f"comma-separated subset of {','.join(VARIANT_NAMES)}")
    parser.add_argument("--iterations", type=int, default=None, help="override N")
    parser.add_argument("--half-coupling-pressure", type=float, default=None, metavar="PA",
                        help=f"the world's half-coupling pressure (default {HALF_COUPLING_PRESSURE_PA:g} Pa, calibrated)")
    parser.add_argument("--mean-stiffness", type=float, default=None, metavar="N_PER_M",
                        help=f"the phantom's mean tissue stiffness (default {DEFAULT_MEAN_STIFFNESS:g} N/m, the paper's)")
    parser.add_argument("--workers", type=int, default=1, help="runs trained (and scans made) at once (processes)")
    parser.add_argument("--ray", nargs="?", const="auto", default=None, metavar="ADDRESS",
                        help="every run and scan a Ray task: 'auto' (the default with a bare --ray) joins the "
                             "running cluster (ray start / RAY_ADDRESS) or starts a local one, 'local' starts one, "
                             "else a cluster address; the output folder must be shared by the cluster's machines")


def add_scan_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``capo-rl scan`` options."""
    parser.add_argument("--phantom-seed", type=int, default=None,
                        help="phantom variant (PhantomConfig.sample); default the nominal phantom")
    parser.add_argument("--profile", default="constant:8", help="constant:F or PATH.json (default constant:8)")
    parser.add_argument("--variant", default="capo", help="which variant's profile a reproduce results.json gives")
    parser.add_argument("--out", required=True, help="output directory (new or empty)")
    parser.add_argument("--planner", choices=PLANNERS, default="detector",
                        help="steer on the detector (the paper's) or on the true process (ablation)")
    parser.add_argument("--no-tracking-noise", action="store_true", help="record the true lens poses")
    parser.add_argument("--scan-speed", type=float, default=SCAN_SPEED_M_PER_S, help="m/s (paper: 0.003)")
    parser.add_argument("--scan-range", default=None, help="START,END in m from S1 (default S1 to T1)")
    parser.add_argument("--force-limit", type=float, default=DEFAULT_FORCE_LIMIT_N, help="N, for the report")
    parser.add_argument("--seed", type=int, default=0, help="sensor, image and tracking noise")
