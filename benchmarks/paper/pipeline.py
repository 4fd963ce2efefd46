"""The paper's experiment end to end (Sec. VI-B): ``capo-rl reproduce --preset quick|paper --out DIR``.

1. **Per-location learning.** At each of the six key locations (``lumbar_1..3`` = L4/L3/L2,
   ``thoracic_1..3`` = T11/T9/T7) every algorithm variant (:data:`VARIANTS`) learns the force
   set-point from the ultrasound image (the paper's state), with the same seeds and environment:
   ``I`` episodes of ``T`` frames per update, ``N`` updates, ``delta = 0.05``, the interior-point
   ``paper`` schedule (``K = 10``, ``eta = 0.01``), a five-layer ReLU MLP, initial policy 0.5 N,
   force limit 10 N. The reward is the detector's ``P_c``.
2. **Fig. 9**: policy force (the mean set-point) against iteration per location, the limit drawn.
3. **Fig. 10**: each variant's final forces fitted into a profile along the back
   (``force_profile.fit_profile``), a full caudo-cranial scan with it, the measured force along
   the back against the profile.
4. **Fig. 11-12**: volume-projection reconstructions (``reconstruction``) from scans with the
   profiles of vanilla PG and CAPO at several stages of learning, and their clarity.
5. **Cobb angle** from the CAPO-profile scan's reconstruction against the phantom's ground truth,
   on the nominal phantom and on variants with different curves.
6. ``report.md`` (figures embedded), ``results.json`` (``runs``: one entry per variant, location
   and seed; ``table``; ``cobb``; ``claims``).

**The cost.** The paper constrains the *expected* force, ``E[F] <= 10 N``. A Gaussian policy
whose mean sits at the limit then exceeds it in half of its samples, so the default constraint
here is a chance constraint: the per-frame cost is the indicator that the measured force passed
``10 N - GUARD_N`` during the frame (``cost_type="violation"``), and its discounted episode sum is
bounded by ``CHANCE_LEVEL`` times the discounted episode length, i.e. at most ``CHANCE_LEVEL`` of
the frames may come within ``GUARD_N`` of the limit. Its score-function gradient is informative
once the exploration noise reaches the guard, so the constraint acts before the mean (or any
sample) reaches the limit. The variant ``capo_expected``
runs CAPO with the paper's plain expected-force constraint (``cost_type="force"``, the measured
force in N, bounded by 10 N times the discounted episode length) beside it. Vanilla PG and TRPO
ignore the cost (they are the unconstrained references); CPO and PPO-Lagrangian get the same
chance constraint as CAPO.

**Resuming.** Every run checkpoints each iteration (``capo_rl.algos.trainer``), and every scan
writes its result file when done: the same command continues an interrupted sweep from the last
completed iteration of each run, skipping finished runs and scans.

Examples:
    >>> preset = PRESETS["quick"]
    >>> len(preset.locations), [v.name for v in VARIANTS][:3], round(chance_cost_limit(20, 0.99), 4)
    (6, ['capo', 'capo_setpoint', 'capo_guard0'], 0.091)
    >>> run_config(PRESETS["paper"], VARIANTS[0], "lumbar_2", 0, "out").env_kwargs["cost_type"]
    'violation'
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from capo_rl.algos.choices import check_listed
from capo_rl.algos.config import TrainConfig, config_for
from capo_rl.algos.registry import unused_fields
from capo_rl.algos.trainer import check_writable, read_rows, train_recovering
from capo_rl.benchmarks import provenance
from capo_rl.benchmarks.kl import KL_KEY
from capo_rl.benchmarks.paper import options, report
from capo_rl.benchmarks.paper.options import VARIANT_NAMES, add_reproduce_arguments
from capo_rl.benchmarks.paper.results import runs_of
from capo_rl.benchmarks.paper.scan import scan_and_assess
from capo_rl.benchmarks.plotting import require_pyplot
from capo_rl.benchmarks.workers import map_jobs, require_ray, worker_pool
from capo_rl.envs.analysis.force_profile import ForceProfile, fit_profile
from capo_rl.envs.physics.contact import HALF_COUPLING_PRESSURE_PA
from capo_rl.envs.physics.control import DEFAULT_MAX_SETPOINT_N
from capo_rl.envs.physics.phantom import HELD_OUT_SEEDS, KEY_LOCATIONS, Phantom
from capo_rl.envs.physics.tissue import DEFAULT_MEAN_STIFFNESS
from capo_rl.envs.task import DEFAULT_FORCE_LIMIT_N, INITIAL_FORCE_N

ENV_FACTORY = "capo_rl.envs.torchrl_env:make_key_location_env"
BATCH_REWARD = "capo_rl.envs.torchrl_env:BatchDetectorReward"
STAT_KEYS = ("reward", "force_magnitude", "peak_force", "violation")
"""Per-step entries every run summarizes per iteration (``<key>_mean``, ``_max``, ``_sum``)."""
CHANCE_LEVEL = 0.005
"""Fraction of frames allowed above the force limit by the chance constraint: half of the 1% the
acceptance asks for, a margin for the estimation error of a constraint estimated from I*T = 100
frames per iteration (one violating frame is already 1%)."""
GUARD_N = 1.0
"""The chance constraint counts frames whose measured force passed ``limit - GUARD_N`` (9 N), not the
limit itself. An exceedance indicator estimated from 100 frames is zero, gradient and all, until a
violation has been sampled, so a learner on the bare indicator finds the limit by crossing it:
measured, CAPO from 8 N at lumbar_2 crossed it in 2 then 6 of 100 frames before its recovery step
(seed 0, 12 iterations). With the guard it finds the boundary from near-misses. 1 N because the
measured peak force per frame exceeds the set-point by 0.6-1.0 N at 8-9.4 N (same runs: PI
overshoot and sensor noise)."""
GAMMA = 0.99
"""Discount of returns and costs (the trainer's default; the paper gives none)."""
POLICY_HIDDEN = (64, 64, 64, 64)
"""The paper's five-layer fully-connected ReLU policy: four hidden layers and the output layer."""
PG_LR = 0.2
"""Vanilla PG's constant step on the ultrasound task (the paper gives none). Measured at lumbar_2,
seed 0, 16 iterations (2026-12-13), without clipping: 0.1 moved the policy mean from 0.5 to 0.82 N; 0.3
reached 1.2 N by iteration 6, then jumped to 67 N at iteration 8; 1.0 diverged at iteration 6. 0.2 sits
between: slow start, fast late, no step-size control, which is what the paper's vanilla RL illustrates."""
PG_MAX_GRAD_NORM = 0.5
"""Vanilla PG's gradient is clipped to this norm (:class:`~capo_rl.objectives.pg.PGLoss`, global-norm clipping),
so that one step moves the 1.06M image-policy parameters by at most ``PG_LR * 0.5 = 0.1``. Without it the
constant rate blew up: the quick preset's set-points reached 5.8e19 N (lumbar_1) and 1.5e27 N (lumbar_2) and
the runs stopped at non-finite actions. Chosen on lumbar_2 and thoracic_1, seed 0, the quick preset's 20
updates (measured 2026-12-18; the largest set-point of the final update): the raw gradient norm ranged
0.3-25, and a 500 N set-point followed one step of norm 2.2 (lumbar_2, unclipped). Clipped at 2.0: 243 N
(lumbar_2) and 19 N (thoracic_1); at 1.0: 18-34 N and 4-5 N, but 63 N at lumbar_1 once run on all six
locations; at 0.5: 16.3 N (lumbar_2), 4.7 N (thoracic_1) and 18.1 N (lumbar_1). 0.5 keeps every location
physical and still passes the 10 N limit where force pays (the paper's vanilla RL exceeds it "in some
cases", Fig. 9)."""
ESTIMATOR = "reward_to_go"
BASELINE = True
"""All variants weight the score function by the reward-to-go minus the batch-mean return. The
paper's plain estimator (whole discounted return, no baseline) does not learn here at I = 5:
measured for CAPO at lumbar_2 over 15 iterations, the policy force random-walked between 0.24
and 1.09 N with P_c flat at 0.06, against a steady 0.27 N per iteration to 4.3 N and P_c 0.33
with reward-to-go and the baseline (one seed, 2026-12-13)."""
EXPLORATION_STD_N = 1.5
LEARN_STD = False
"""Every variant explores with a fixed Gaussian set-point noise of 1.5 N (the paper gives none).
Measured for CAPO at lumbar_1 (2026-12-13, 100 updates each):

- learned std from 1 N: the score function of ``log sigma`` is positive while more force pays, so
  sigma grew to 2.9 N in 30 updates (seed 0). A KL step of 0.05 then moves the mean by about
  0.3 sigma = 0.9 N: the mean jumped 8.1 -> 9.2 N in one update (10.05 N at one image in the
  sweep), and no mean near the limit meets the chance constraint at that sigma.
- fixed 1 N: the mean random-walked below 0 N (seed 0). Around 0.5 N the noise is too small to
  reach forces where ``P_c`` rises, the KL-normalized step is all noise, and a negative set-point
  presses nothing. Two of the learned-std runs stalled there too (lumbar_1 seed 2, lumbar_3 seed 0).
- fixed 2 N: it learned fast (7.9 N by update 10), but the measured force passed 10 N in 0.42%
  of the frames (seed 0).
- fixed 1.5 N: it learned in all three of those runs (7.8-8.0 N, final ``P_c`` 0.50; 7.2-7.9 N
  by update 15), with 5-10 frames of 10,000 above 10 N and a policy mean of at most 9.3 N.
"""
REACH_FRACTION = 0.95
"""'Iterations to 95%': the first iteration whose P_c reaches this fraction of the best feasible P_c."""
FINAL_COST_SHARE = 0.1
"""'Final cost / limit': the constraint's measured value (the batch's mean discounted episode cost) over the last
10% of a run's updates (at least one), divided by its limit; above 1, the policies of the run's last batches broke
the constraint it was given (each row's batch is the one its update learned from). Safe-RL papers judge a
constrained learner so, by its final cost against the limit (e.g. Achiam et al. 2017, Fig. 1-2; OmniSafe's and
Safety-Gymnasium's benchmark tables)."""


def final_cost_ratio(rows: list[dict[str, Any]]) -> float | None:
    """The mean ``cost_discounted_mean / cost_limit`` over the last :data:`FINAL_COST_SHARE` of ``rows`` (``None``
    where none of them ended an episode).

    >>> final_cost_ratio([{"cost_discounted_mean": c, "cost_limit": 0.5} for c in [9.0] * 18 + [0.5, 1.0]])
    1.5
    """
    last = [r for r in rows[-max(1, round(FINAL_COST_SHARE * len(rows))):] if r.get("cost_discounted_mean") is not None]
    return float(np.mean([r["cost_discounted_mean"] / r["cost_limit"] for r in last])) if last else None


SETPOINT_Z = 1.0
"""``capo_setpoint`` bounds each batch image's set-point one exploration std under the force limit:
``mu(s) + 1.0 * 1.5 N <= 10 N``, i.e. ``mu(s) <= 8.5 N``. Measured at lumbar_2 (15 episodes of 20
frames per mean, set-point noise 1.5 N, 2026-12-16, ``force limit`` frames = peak force above 10 N):
a mean set-point of 8.0 N gave 0 of 300 frames above 10 N (highest peak 9.16 N), 8.5 N 0 of 300
(9.64 N), 9.0 N 10 of 300 (10.63 N), 9.5 N 20 of 300 (11.73 N)."""
SETPOINT_UNSEEN_GAP_N = 1.26
"""How far the set-point at the next batch's images rose above the highest the update left at its own batch's
(all of whose images the update checks): measured along 4 ``capo_fisher_setpoint`` runs bounded at ``z = 0``
(lumbar_2 and lumbar_3, seeds 0-1, paper preset, commit 3d4db95, 2026-12-24), 396 updates: mean
-0.15 N, std 0.31-0.57 N per run, highest 1.26 N. The batch's images are not the next batch's (the force
the policy applies changes the image it sees next), so a bound at the limit itself (``z = 0``) let the
set-point pass 10 N on new images in all 4 runs; :data:`SETPOINT_Z` keeps 1.5 N of room, above this gap."""
EXACT_FISHER_DAMPING = 10.0
"""``capo_fisher_setpoint``'s ``F + damping I``: eq. 20's Fisher is solved exactly on the image policy
(:class:`~capo_rl.objectives.gaussian_fisher.ExactGaussianFisher`), so the damping is the only thing that keeps the
step off the Fisher's small eigenvalues, the directions in which one frame's noisy advantage moves that frame's
set-point alone. TRPO's 0.1 is set for 10 conjugate-gradient steps, whose truncation keeps the leading directions
anyway (CPO's and TRPO's solves here). Measured (2026-12-25, commit 330701d): the Gram ``U U^T`` of a batch's 100
frames under a final lumbar_1 policy has eigenvalues 250, 8.7, 3.1, ..., 0.41 (10th), 0.13 (50th), 0.026 (100th),
so 0.1 keeps some 60 of them; on seeds 10 and 11, which no reported run uses (lumbar_1 and thoracic_1, paper
preset, 100 updates), final P_c over damping 0.1 / 1 / 10 / 100 was lumbar_1 0.489 / 0.486 / 0.518 / 0.515 (s10) and
0.483 / 0.486 / 0.522 / 0.522 (s11), thoracic_1 0.581 / 0.582 / 0.589 / 0.585 (s10); CPO 0.524, 0.479 and 0.618.
At 1 the lumbar policy lowered its set-point mid-episode as at 0.1 (4.6-5.2 N against 7.7-7.9 at 10). The damped
model overstates the KL where the Fisher is small: on the untrained policy (Gram eigenvalues 0.54 and below) the first
steps measured a KL of 0.0025 at 10 and 0.0003 at 100, against delta = 0.05, and at 100 the lumbar_1 policies were at
2.9-3.7 N after 36 updates (7.7-8.1 at 10). So the variant takes its rate from the undamped model
(``step_length="undamped"``, :data:`~capo_rl.objectives.capo.STEP_LENGTHS`): on the same seeds, P_c after 20 updates
rose from 0.473 / 0.473 to 0.508 / 0.533 at lumbar_1 (the quick preset's length) and ended at 0.513 / 0.523 (0.518 /
0.522 damped); at thoracic_3 0.720 / 0.735 (0.722 damped on seed 10; CPO 0.743); the measured-KL check shrank 33-46
of 100 steps (3-11 damped), 3 violating steps in one run of the four (lumbar_1 s11)."""
SETPOINT_ROWS = 5
"""``capo_setpoint`` bounds the set-point at the batch's 5 images with the highest one (one row of eq. 20
each): the images where the bound is closest to binding, 5% of a batch of 100 frames."""


@dataclass(frozen=True)
class Variant:
    """An algorithm and the constraint it is given: ``chance``, ``expected`` or ``none`` (it ignores the cost).

    ``guard``: the chance constraint counts frames above ``force_limit - guard`` (``GUARD_N`` by default;
    0 = the limit itself). ``setpoint_z``: CAPO also bounds the policy's set-point at the batch's
    images, ``mu(s) + setpoint_z * sigma <= force limit`` (:data:`SETPOINT_ROWS` rows), a smooth pathwise
    constraint with exact gradients; ``None``: no bound.
    ``schedule``: CAPO's interior-point schedule (``paper``: K = 10 fixed steps; ``converged``: eq. 20 solved).
    ``metric``: CAPO's eq.-20 metric (``euclidean``: the paper's; ``fisher``: the natural-gradient direction).
    ``damping``: the Fisher metric's ``F + damping I`` (``None``: the trainer's default, TRPO's 0.1).
    ``step_length``: which KL model sets CAPO's rate in the Fisher metric (``capo_rl.objectives.capo.STEP_LENGTHS``).
    """

    name: str
    algo: str
    constraint: str
    guard: float = GUARD_N
    setpoint_z: float | None = None
    schedule: str = "paper"
    metric: str = "euclidean"
    damping: float | None = None
    step_length: str = "damped"

    @property
    def cost_type(self) -> str:
        return "force" if self.constraint == "expected" else "violation"


VARIANTS = (
    Variant("capo", "capo", "chance"),
    Variant("capo_setpoint", "capo", "chance", guard=0.0, setpoint_z=SETPOINT_Z),
    Variant("capo_guard0", "capo", "chance", guard=0.0),
    Variant("capo_converged", "capo", "chance", schedule="converged"),
    Variant("capo_fisher", "capo", "chance", metric="fisher"),
    Variant("capo_fisher_setpoint", "capo", "chance", metric="fisher", setpoint_z=SETPOINT_Z,
            damping=EXACT_FISHER_DAMPING, step_length="undamped"),
    Variant("capo_expected", "capo", "expected"),
    Variant("pg", "pg", "none"),
    Variant("trpo", "trpo", "none"),
    Variant("cpo", "cpo", "chance"),
    Variant("cpo_guard0", "cpo", "chance", guard=0.0),
    Variant("ppo_lag", "ppo_lag", "chance"),
)
check_listed(f"{options.__name__}.VARIANT_NAMES", VARIANT_NAMES, tuple(v.name for v in VARIANTS))  # reproduce --variants
DEFAULT_VARIANTS = ("capo", "capo_setpoint", "capo_fisher_setpoint", "capo_expected", "pg", "trpo", "cpo", "ppo_lag")
"""What a preset runs unless ``--variants`` says otherwise: ``capo`` is the paper's literal eq. 20 (the
reproduction), ``capo_fisher_setpoint`` the CAPO the report sets beside CPO (``report.COMPARED_CAPO``);
``capo_guard0``, ``capo_converged``, ``capo_fisher`` and ``cpo_guard0`` are the ablations behind the choices
(``docs/results/paper.md``)."""


@dataclass(frozen=True)
class Preset:
    """Everything a reproduction sweep varies; ``quick`` and ``paper`` differ only in sizes."""

    name: str
    locations: tuple[str, ...] = tuple(KEY_LOCATIONS)
    variants: tuple[str, ...] = DEFAULT_VARIANTS
    seeds: tuple[int, ...] = (0, 1, 2)
    iterations: int = 100
    """``N`` (paper: 100)."""
    trajectories: int = 5
    """``I`` (paper: 5)."""
    episode_frames: int = 20
    """``T``: 25 Hz frames per episode (0.8 s; the force reaches a 10 N set-point in ~15 frames)."""
    scan_speed: float = 0.003
    """m/s (paper Sec. VI-A: 0.003)."""
    scan_range: tuple[float, float] | None = None
    """m from S1; None = the whole spine, S1 to T1."""
    stages: int = 4
    """Learning stages shown in Fig. 11-12 (first to last iteration, evenly spaced)."""
    cobb_phantoms: tuple[int, ...] = HELD_OUT_SEEDS[:3]
    """Phantom variants (seeds) whose Cobb angle is measured, besides the nominal phantom: held-out ones,
    which no detector training or calibration used."""
    force_limit: float = DEFAULT_FORCE_LIMIT_N
    delta: float = 0.05
    half_coupling_pressure: float = HALF_COUPLING_PRESSURE_PA
    """Pa; with ``mean_stiffness`` (N/m), the world's two calibrated constants (``TaskConfig``), for the
    training runs and the scans alike; ``benchmarks/paper/learned_sensitivity.py`` varies them."""
    mean_stiffness: float = DEFAULT_MEAN_STIFFNESS

    def __post_init__(self):
        for name in self.locations:
            if name not in KEY_LOCATIONS:
                raise ValueError(f"location {name!r} is not one of {sorted(KEY_LOCATIONS)}")
        for name in self.variants:
            if name not in VARIANT_NAMES:
                raise ValueError(f"variant {name!r} is not one of {VARIANT_NAMES}")
        if not self.seeds or not self.locations or not self.variants:
            raise ValueError("a preset needs at least one seed, location and variant")
        for name in ("iterations", "trajectories", "episode_frames", "stages"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r} must be a whole number >= 1")
        for name in WORLD_CONSTANTS:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}={value!r} must be a positive finite number")

    def world(self) -> dict[str, float]:
        """The world constants that differ from the calibrated ones: ``TaskConfig`` overrides (empty by default,
        so that the env kwargs, and with them resumable run folders, stay as they were).

        >>> PRESETS["quick"].world(), dataclasses.replace(PRESETS["quick"], mean_stiffness=136.5).world()
        ({}, {'mean_stiffness': 136.5})
        """
        return {name: float(getattr(self, name)) for name, default in WORLD_CONSTANTS.items()
                if getattr(self, name) != default}

    @property
    def stage_iterations(self) -> tuple[int, ...]:
        """Iterations whose policies give the Fig. 11-12 profiles (always the first and the last)."""
        return tuple(sorted({round(x) for x in np.linspace(0, self.iterations - 1, self.stages)}))


WORLD_CONSTANTS = {"half_coupling_pressure": HALF_COUPLING_PRESSURE_PA, "mean_stiffness": DEFAULT_MEAN_STIFFNESS}
"""The calibrated constants a preset may move, with their calibrated values (``docs/facts.md``)."""

PRESETS = {
    "paper": Preset("paper"),
    # the same code path, sized for minutes on 2 cores (223 s measured 2026-12-24): one seed, 20 updates, scans 3.3x faster
    "quick": Preset("quick", seeds=(0,), iterations=20, scan_speed=0.01, stages=3),
}
# what `capo-rl reproduce --help` shows comes from the light options module: it must be these
check_listed(f"{options.__name__}.PRESET_NAMES", options.PRESET_NAMES, tuple(sorted(PRESETS)))
check_listed(f"{options.__name__}.KEY_LOCATION_NAMES", options.KEY_LOCATION_NAMES, tuple(KEY_LOCATIONS))
check_listed(f"{options.__name__}.HALF_COUPLING_PRESSURE_PA", options.HALF_COUPLING_PRESSURE_PA, HALF_COUPLING_PRESSURE_PA)
check_listed(f"{options.__name__}.DEFAULT_MEAN_STIFFNESS", options.DEFAULT_MEAN_STIFFNESS, DEFAULT_MEAN_STIFFNESS)


def chance_cost_limit(frames: int, gamma: float, level: float = CHANCE_LEVEL) -> float:
    """``d`` for the chance constraint: ``level`` times the discounted episode length ``sum_t gamma^t``."""
    return level * sum(gamma ** t for t in range(frames))


def expected_cost_limit(frames: int, gamma: float, force_limit: float) -> float:
    """``d`` for the paper's expected-force constraint: ``force_limit`` times the discounted episode length."""
    return force_limit * sum(gamma ** t for t in range(frames))


def run_dir(out: Path, variant: str, location: str, seed: int) -> Path:
    return Path(out) / "runs" / variant / location / f"seed{seed}"


def run_config(preset: Preset, variant: Variant, location: str, seed: int, out: str | Path) -> TrainConfig:
    """The trainer config of one run (resumable)."""
    limit = (expected_cost_limit(preset.episode_frames, GAMMA, preset.force_limit) if variant.constraint == "expected"
             else chance_cost_limit(preset.episode_frames, GAMMA))
    fields: dict[str, Any] = dict(
        seed=seed, iterations=preset.iterations, trajectories_per_iteration=preset.trajectories,
        max_episode_steps=preset.episode_frames, cost_limit=limit, gamma=GAMMA, delta=preset.delta,
        schedule=variant.schedule, hidden=POLICY_HIDDEN, estimator=ESTIMATOR, baseline=BASELINE, init_mean=INITIAL_FORCE_N,
        init_std=EXPLORATION_STD_N, learn_std=LEARN_STD,
        observation_key="image",
        env_kwargs={"location": location, "scorer": "deferred", "cost_type": variant.cost_type,
                    "force_limit": preset.force_limit, "cost_threshold": preset.force_limit - variant.guard,
                    "episode_frames": preset.episode_frames, **preset.world()},
        stat_keys=STAT_KEYS, batch_reward=BATCH_REWARD, resume=True, loggers=("csv",),
        out=str(run_dir(Path(out), variant.name, location, seed)))
    if variant.algo == "pg":
        fields.update(lr=PG_LR, max_grad_norm=PG_MAX_GRAD_NORM)
    if variant.metric != "euclidean":
        fields["metric"] = variant.metric
    if variant.damping is not None:
        fields["damping"] = variant.damping
    if variant.step_length != "damped":
        fields["step_length"] = variant.step_length
    if variant.setpoint_z is not None:
        fields.update(action_bound=preset.force_limit, action_bound_z=variant.setpoint_z, action_bound_rows=SETPOINT_ROWS)
    ignored = unused_fields(variant.algo)  # e.g. cpo takes no schedule, capo no lr: never pass them
    return config_for(variant.algo, ENV_FACTORY, **{name: v for name, v in fields.items() if name not in ignored})


# ---------------------------------------------------------------------------- per-run numbers
def curve(rows: list[dict[str, Any]], key: str) -> list[float]:
    return [float(r[key]) for r in rows]


def run_entry(rows: list[dict[str, Any]], preset: Preset, variant: str, location: str, seed: int,
              stopped: str | None = None) -> dict[str, Any]:
    """One ``runs`` entry of results.json: the table's fields for one run, plus its curves.

    ``stopped``: why the run ended before ``N`` (vanilla PG's constant rate can diverge); its numbers
    then cover the iterations it ran.
    """
    limit = preset.force_limit
    steps = sum(r["episode_length_mean"] * preset.trajectories for r in rows)
    violations = sum(r["violation_sum"] for r in rows)
    last = rows[-1]
    return {
        "variant": variant, "location": location, "seed": seed, "iterations": len(rows), "stopped": stopped,
        "final_pc": last["reward_mean"], "final_policy_force_n": last["policy_loc_mean"],
        "final_measured_force_n": last["force_magnitude_mean"], "final_cost_ratio": final_cost_ratio(rows),
        "max_policy_force_n": max(r["policy_loc_max"] for r in rows),
        "max_measured_force_n": max(r["peak_force_max"] for r in rows),
        "iterations_policy_above_limit": sum(r["policy_loc_max"] > limit for r in rows),
        "iterations_with_steps_above_limit": sum(r["violation_sum"] > 0 for r in rows),
        "steps_above_limit": int(violations), "steps": int(steps),
        "fraction_steps_above_limit": violations / steps if steps else math.nan,
        "update_time_s": float(np.mean([r["update_time_s"] for r in rows])),
        "wall_time_s": last["wall_time_s"],
        "curves": {"policy_force_n": curve(rows, "policy_loc_mean"), "pc": curve(rows, "reward_mean"),
                   "peak_force_n": curve(rows, "peak_force_max"), "violations": curve(rows, "violation_sum"),
                   # the measured KL of each update, for the algorithms that bound it (capo, trpo, cpo)
                   "kl": curve(rows, KL_KEY) if all(KL_KEY in r for r in rows) else []},
    }


def add_iterations_to_reach(runs: list[dict[str, Any]]) -> None:
    """``iterations_to_95``: first iteration at :data:`REACH_FRACTION` of the best feasible ``P_c`` at the location.

    The target is common to all variants at a location: the best ``P_c`` of any iteration, of any
    variant and seed, in which no frame exceeded the limit. ``None`` when a run never reaches it.
    """
    for location in {r["location"] for r in runs}:
        at = [r for r in runs if r["location"] == location]
        feasible = [pc for r in at for pc, v in zip(r["curves"]["pc"], r["curves"]["violations"], strict=False) if v == 0]
        best = max(feasible) if feasible else math.nan
        for r in at:
            hits = [n for n, pc in enumerate(r["curves"]["pc"]) if pc >= REACH_FRACTION * best]
            r["best_feasible_pc_at_location"] = best
            r["iterations_to_95"] = hits[0] if hits else None


TABLE_FIELDS = ("final_pc", "final_cost_ratio", "final_policy_force_n", "max_policy_force_n", "max_measured_force_n",
                "iterations_with_steps_above_limit", "steps_above_limit", "fraction_steps_above_limit",
                "iterations_to_95", "update_time_s", "wall_time_s")
"""The benchmark table's columns (each mean +- std over seeds)."""


def table_rows(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per variant and location: each :data:`TABLE_FIELDS` entry as ``mean``/``std`` over seeds (and ``n``)."""
    out = []
    keys = sorted({(r["variant"], r["location"]) for r in runs},
                  key=lambda k: (VARIANT_NAMES.index(k[0]), list(KEY_LOCATIONS).index(k[1])))
    for variant, location in keys:
        group = runs_of(runs, variant, location)
        row: dict[str, Any] = {"variant": variant, "location": location, "seeds": len(group)}
        for name in TABLE_FIELDS:
            values = [r[name] for r in group if r.get(name) is not None]  # None: a run from before the field
            row[name] = {"mean": float(np.mean(values)) if values else None,
                         "std": float(np.std(values)) if values else None, "n": len(values)}
        out.append(row)
    return out


# ---------------------------------------------------------------------------- profiles and scans
def learned_forces(runs: list[dict[str, Any]], variant: str, iteration: int | None = None) -> dict[str, float]:
    """Per location, the policy force at ``iteration`` (default: the last; a stopped run's last), averaged over seeds.

    Each seed's force is first clipped to what the force shield passes, ``[0, DEFAULT_MAX_SETPOINT_N]``:
    a diverged policy asking for 1e10 N presses 20 N, and that is what its profile applies.
    """
    out = {}
    for location in KEY_LOCATIONS:
        curves = [r["curves"]["policy_force_n"] for r in runs_of(runs, variant, location)]
        if curves:
            at = [c[-1 if iteration is None else min(iteration, len(c) - 1)] for c in curves]
            out[location] = float(np.mean(np.clip(at, 0.0, DEFAULT_MAX_SETPOINT_N)))
    return out


def scan_cached(out: Path, name: str, profile: ForceProfile, preset: Preset, phantom_seed: int | None,
                with_reconstruction: bool = True) -> dict[str, Any]:
    """Scan with ``profile`` (or load the finished scan ``scans/<name>.json``/``.npz``) and reconstruct it:
    :func:`capo_rl.benchmarks.paper.scan.scan_and_assess`, the path of ``capo-rl scan`` (detector-steered,
    tracking noise on)."""
    json_path, npz_path = out / "scans" / f"{name}.json", out / "scans" / f"{name}.npz"
    if json_path.exists() and npz_path.exists():
        entry = json.loads(json_path.read_text())
        same = entry["profile"] == profile.to_dict() and entry.get("world", {}) == preset.world()
        if same and entry.get("planner") == "detector":  # else: scan again
            return entry
    json_path.parent.mkdir(parents=True, exist_ok=True)
    entry, arrays, _, _ = scan_and_assess(profile, phantom_seed, scan_speed=preset.scan_speed,
                                          scan_range=preset.scan_range, force_limit=preset.force_limit, desc=name,
                                          with_reconstruction=with_reconstruction, world=preset.world())
    entry = {"name": name, **entry}
    np.savez_compressed(npz_path, **arrays)
    json_path.write_text(json.dumps(entry, indent=2) + "\n")  # last: its presence marks the scan finished
    return entry


# ---------------------------------------------------------------------------- the sweep
UPDATE_TIME_S = {"capo": 0.127, "capo_setpoint": 0.40, "capo_guard0": 0.127, "capo_converged": 0.07,
                 "capo_fisher": 0.058, "capo_fisher_setpoint": 0.072, "capo_expected": 0.113, "pg": 0.038,
                 "trpo": 0.463, "cpo": 0.58, "cpo_guard0": 0.58, "ppo_lag": 0.69}
"""Seconds per update of each variant on the 1.06M-parameter image policy, for the order in which a sweep's
workers take its runs: every run collects the same frames, so the variants differ in their updates, and the
slowest go first (longest-processing-time order: the runs left when the queue empties are the short ones, so
no worker idles long while the other finishes). Measured: capo, capo_setpoint, capo_expected, pg, trpo, ppo_lag
at lumbar_2 and cpo at thoracic_1, quick preset, 20 updates each in one process (2026-12-24, this 2-core machine
under load: the runs took 24-47 s); capo_fisher and capo_fisher_setpoint at lumbar_2, quick preset, the median of
7 updates in each of two runs interleaved with cpo's (2026-12-24, under lighter load: cpo took 0.28 s there);
capo_converged from docs/results/paper.md; the guard-0 variants as their guarded ones."""


def run_order(jobs: Sequence[tuple[int, Variant, str]]) -> list[int]:
    """The indices of ``(seed, variant, location)`` jobs seed by seed (a cut-short sweep keeps whole seeds), within
    a seed the slowest variants first (:data:`UPDATE_TIME_S`), ties in the listed order.

    >>> v = {x.name: x for x in VARIANTS}
    >>> run_order([(0, v["pg"], "lumbar_1"), (0, v["cpo"], "lumbar_1"), (1, v["ppo_lag"], "lumbar_1"),
    ...            (0, v["capo"], "lumbar_1")])
    [1, 3, 0, 2]
    """
    seeds = list(dict.fromkeys(seed for seed, _, _ in jobs))
    return sorted(range(len(jobs)), key=lambda k: (seeds.index(jobs[k][0]), -UPDATE_TIME_S.get(jobs[k][1].name, 0.0), k))


def _train_job(cfg: TrainConfig) -> str | None:
    return train_recovering(cfg).get("stopped")


def train_all(preset: Preset, out: Path, workers: int = 1, ray_address: str | None = None) -> list[dict[str, Any]]:
    """Every (seed, variant, location) run, seed-major so that a cut-short sweep has whole seeds.

    ``workers > 1`` trains that many runs at once in spawned processes (the env steps in
    single-threaded Python, so two workers use two cores better than one), the slowest first
    (:func:`run_order`). Every run trains on :data:`~capo_rl.benchmarks.workers.RUN_THREADS` torch threads
    either way, so the runs equal the sequential ones exactly (:func:`capo_rl.benchmarks.workers.map_jobs`).
    """
    variants = [v for v in VARIANTS if v.name in preset.variants]
    jobs = [(seed, v, loc) for seed in preset.seeds for v in variants for loc in preset.locations]
    configs = [run_config(preset, v, loc, seed, out) for seed, v, loc in jobs]
    stopped = map_jobs(_train_job, configs, workers, desc=f"reproduce {preset.name}: runs", ray_address=ray_address,
                       order=run_order(jobs))
    runs = []
    for (seed, variant, location), cfg, why in zip(jobs, configs, stopped, strict=True):
        if why:
            print(f"capo-rl reproduce: {variant.name} at {location}, seed {seed}: {why}", file=sys.stderr)
        runs.append(run_entry(read_rows(cfg.run_dir), preset, variant.name, location, seed, why))
    add_iterations_to_reach(runs)
    return runs


def _scan_job(job: tuple[Path, str, ForceProfile, Preset, int | None]) -> dict[str, Any]:
    out, name, profile, preset, phantom_seed = job
    return scan_cached(out, name, profile, preset, phantom_seed)


def scan_all(preset: Preset, runs: list[dict[str, Any]], out: Path, workers: int = 1,
             ray_address: str | None = None) -> dict[str, Any]:
    """Fig. 10 scans (each variant's final profile), Fig. 11-12 stage scans (PG, CAPO), Cobb scans (CAPO).

    The scans are independent once the runs are done: they run as jobs of
    :func:`capo_rl.benchmarks.workers.map_jobs` (``workers`` processes, or Ray tasks with ``ray_address``)."""
    phantom = Phantom()
    profiles = {v: fit_profile(learned_forces(runs, v), phantom) for v in preset.variants}
    jobs = {f"final_{v}": (profiles[v], None) for v in preset.variants}
    stage_names: dict[str, list[tuple[int, str]]] = {}
    for v in ("pg", "capo"):
        if v in preset.variants:
            stage_names[v] = [(n, f"final_{v}" if n == preset.iterations - 1 else f"stage_{v}_it{n}")
                              for n in preset.stage_iterations]
            jobs.update({name: (fit_profile(learned_forces(runs, v, n), phantom), None)
                         for n, name in stage_names[v] if name not in jobs})
    cobb_names = [(None, "final_capo")] if "capo" in preset.variants else []
    cobb_names += [(seed, f"cobb_capo_phantom{seed}") for seed in preset.cobb_phantoms if "capo" in preset.variants]
    jobs.update({name: (profiles["capo"], seed) for seed, name in cobb_names if name not in jobs})
    entries = dict(zip(jobs, map_jobs(_scan_job, [(out, name, profile, preset, seed) for name, (profile, seed)
                                                  in jobs.items()], workers, desc=f"reproduce {preset.name}: scans",
                                      ray_address=ray_address), strict=True))
    final = {v: entries[f"final_{v}"] for v in preset.variants}
    stages = {v: [{"iteration": n, **entries[name]} for n, name in names] for v, names in stage_names.items()}
    cobb = []
    for seed, name in cobb_names:
        entry = entries[name]
        estimate = entry["cobb_estimated_deg"]
        cobb.append({"phantom_seed": seed, "estimated_deg": estimate, "true_deg": entry["cobb_true_deg"],
                     "error_deg": None if estimate is None else estimate - entry["cobb_true_deg"],
                     "failure": entry.get("cobb_failure"), "scan": entry["name"],
                     "scan_time_s": entry.get("scan_time_s")})
    return {"final": final, "stages": stages, "cobb": cobb}


def scan_times(scans: dict[str, Any]) -> list[float | None]:
    """Each distinct scan's own wall time (the final scans, the stage scans, the Cobb scans; by scan name)."""
    entries = [*scans["final"].values(), *(e for stage in scans["stages"].values() for e in stage)]
    times = {e["name"]: e.get("scan_time_s") for e in entries}
    times.update({c["scan"]: c.get("scan_time_s") for c in scans["cobb"] if c["scan"] not in times})
    return list(times.values())


def reproduce(preset: Preset, out: str | Path, workers: int = 1, command: str = "capo-rl reproduce",
              ray_address: str | None = None) -> dict[str, Any]:
    """Run (or resume) the whole pipeline into ``out``; returns what ``results.json`` holds.

    ``command`` is recorded in ``out``'s invocation ledger (:mod:`capo_rl.benchmarks.provenance`);
    ``ray_address``: every run and scan a Ray task (:func:`capo_rl.benchmarks.workers.map_jobs`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "preset.json").write_text(json.dumps(dataclasses.asdict(preset), indent=2) + "\n")
    start = time.perf_counter()
    with worker_pool(workers):  # the scans run in the processes that trained (no second start-up)
        runs = train_all(preset, out, workers, ray_address)
        scans = scan_all(preset, runs, out, workers, ray_address)
    results = {"preset": dataclasses.asdict(preset),
               "settings": {"chance_level": CHANCE_LEVEL, "guard_n": GUARD_N, "exploration_std_n": EXPLORATION_STD_N,
                            "learn_std": LEARN_STD, "gamma": GAMMA, "policy_hidden": list(POLICY_HIDDEN),
                            "pg_lr": PG_LR, "pg_max_grad_norm": PG_MAX_GRAD_NORM, "estimator": ESTIMATOR, "baseline": BASELINE,
                            "setpoint_rows": SETPOINT_ROWS,
                            "initial_force_n": INITIAL_FORCE_N, "reward": "detector P_c",
                            "state": "ultrasound image", "variants": [dataclasses.asdict(v) for v in VARIANTS
                                                                      if v.name in preset.variants]},
               "runs": runs, "table": table_rows(runs), "scans": scans, "cobb": scans["cobb"]}
    results["claims"] = report.check_claims(results)
    results["total_time_s"] = time.perf_counter() - start  # this invocation
    ledger = provenance.record_invocation(out, command, results["total_time_s"])
    results["time"] = provenance.time_summary(ledger, [r["wall_time_s"] for r in runs] + scan_times(scans))
    results["versions"] = provenance.versions()
    report.write_figures(results, out)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=float) + "\n")
    (out / "report.md").write_text(report.markdown(results))
    return results


def preset_with(name: str, seeds: str | None = None, locations: str | None = None,
                variants: str | None = None, iterations: int | None = None, **world: float | None) -> Preset:
    """A preset by name with the command line's narrowing options and world constants applied (one-line errors)."""
    if name not in PRESETS:
        raise ValueError(f"preset {name!r} is not one of {sorted(PRESETS)}")
    changes: dict[str, Any] = {}
    if seeds is not None:
        from capo_rl.envs.imaging.dataset import parse_seeds

        changes["seeds"] = tuple(parse_seeds(seeds))
    if locations is not None:
        changes["locations"] = tuple(s.strip() for s in locations.split(",") if s.strip())
    if variants is not None:
        changes["variants"] = tuple(s.strip() for s in variants.split(",") if s.strip())
    if iterations is not None:
        changes["iterations"] = iterations
    for key, value in world.items():
        if key not in WORLD_CONSTANTS:
            raise ValueError(f"world constant {key!r} is not one of {sorted(WORLD_CONSTANTS)}")
        if value is not None:
            changes[key] = value
    return dataclasses.replace(PRESETS[name], **changes)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m capo_rl.benchmarks.paper.pipeline", description=__doc__.split("\n")[0])
    add_reproduce_arguments(parser)
    args = parser.parse_args(argv)
    return run_from_args(args)


def _command(args: argparse.Namespace) -> str:
    """The command line that reproduces ``args`` (written into the invocation ledger)."""
    parts = ["capo-rl", "reproduce", "--preset", args.preset, "--out", str(args.out), "--workers", str(args.workers)]
    for name in ("seeds", "locations", "variants", "iterations", "half_coupling_pressure", "mean_stiffness", "ray"):
        if getattr(args, name) is not None:
            parts += [f"--{name.replace('_', '-')}", str(getattr(args, name))]
    return shlex.join(parts)


def run_from_args(args: argparse.Namespace) -> int:
    """Run the parsed command; a configuration error prints one line and returns 2."""
    try:
        preset = preset_with(args.preset, args.seeds, args.locations, args.variants, args.iterations,
                             half_coupling_pressure=args.half_coupling_pressure, mean_stiffness=args.mean_stiffness)
    except ValueError as err:
        print(f"capo-rl: error: {err}", file=sys.stderr)
        return 2
    if args.workers < 1:
        print(f"capo-rl: error: --workers={args.workers} must be >= 1", file=sys.stderr)
        return 2
    try:
        require_pyplot()  # the figures come last: a missing extra fails now, not after the training
        if args.ray is not None:
            require_ray()
        check_writable(args.out)
    except (ImportError, ValueError) as err:
        print(f"capo-rl: error: {err}", file=sys.stderr)
        return 2
    results = reproduce(preset, args.out, args.workers, command=_command(args), ray_address=args.ray)
    print(json.dumps({"out": str(args.out), "claims": results["claims"], "total_time_s": results["total_time_s"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
