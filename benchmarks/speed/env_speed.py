"""Steps per second of the ultrasound world: physics only, the full env step, and ParallelEnv.

One run measures, on the same key location and model:

1. **physics only**: ``UltrasoundSim(imaging=False).step`` (arm dynamics, tissue, sensor, shield
   and the whole control stack; no image);
2. **full step**, single process: the TorchRL ``SpineUltrasoundEnv`` at ``H x W`` images
   (physics + B-mode image + analytic scorer + tensordict), via ``env.rollout``; then the same
   with the default reward, the detector's ``P_c`` (one network inference per step), in TorchRL
   and in Gymnasium (``env.step`` one frame at a time);
3. **full step, ParallelEnv** with ``--workers`` processes (total and per worker);
4. **where a frame's time goes**: milliseconds per frame of the path targets, the physics steps, the
   observation with its image, and the detector's ``P_c`` (``measure_breakdown``).

The single-process ones and the breakdown run ``--repeats`` times, interleaved, and report medians and
every run.

Each is reported in frames/s, physics steps/s, and as a multiple of real time (one frame is
40 ms of simulated time). Writes ``env_speed.md`` and ``env_speed.json``. Target: >= 300 full
steps/s per process at 128 x 128.

Examples:
    >>> rate = measure_physics(frames=5)
    >>> rate["frames_per_s"] > 0 and rate["realtime_factor"] > 0
    True
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from capo_rl.envs.simulator import UltrasoundSim
from capo_rl.envs.torchrl_env import SpineUltrasoundEnv

TARGET_FULL_STEPS_PER_S = 300.0
TARGET_DETECTOR_STEPS_PER_S = 250.0
"""The detector-reward step's target, single process (the perception-loop issue)."""
LOCATION = "lumbar_2"
SETPOINT_N = 5.0


def _rates(frames: int, seconds: float, frame_period: float, substeps: int) -> dict:
    per_s = frames / seconds
    return {"frames": frames, "seconds": round(seconds, 4), "frames_per_s": round(per_s, 1),
            "physics_steps_per_s": round(per_s * substeps, 1), "realtime_factor": round(per_s * frame_period, 2)}


def measure_physics(frames: int = 2000) -> dict:
    """Frames/s of the simulator without imaging."""
    sim = UltrasoundSim(imaging=False)
    sim.reset(location=LOCATION, force=SETPOINT_N)
    for _ in range(20):
        sim.step(SETPOINT_N)
    t0 = time.perf_counter()
    for _ in range(frames):
        sim.step(SETPOINT_N)
    return _rates(frames, time.perf_counter() - t0, sim.frame_period, sim.substeps)


def _constant_policy(batch: tuple = ()):
    """A policy holding ``SETPOINT_N`` (a plain callable: TorchRL passes it the tensordict)."""
    action = torch.full((*batch, 1), SETPOINT_N)
    return lambda td: td.set("action", action)


def measure_env(frames: int = 2000, image_shape: tuple[int, int] = (128, 128), scorer: str = "analytic") -> dict:
    """Frames/s of the TorchRL env's full step, single process, with reward ``scorer``."""
    env = SpineUltrasoundEnv(location=LOCATION, episode_frames=10 ** 9, image_shape=image_shape, scorer=scorer)
    env.set_seed(0)
    policy = _constant_policy()
    env.rollout(20, policy=policy)
    t0 = time.perf_counter()
    env.rollout(frames, policy=policy, break_when_any_done=False)
    sim = env.task.sim
    return _rates(frames, time.perf_counter() - t0, sim.frame_period, sim.substeps)


def measure_parallel(workers: int = 2, frames: int = 1000, image_shape: tuple[int, int] = (128, 128)) -> dict:
    """Frames/s of ``workers`` envs (analytic reward) under ``ParallelEnv`` (``frames`` steps of the batched env)."""
    from torchrl.envs import ParallelEnv

    make = functools.partial(SpineUltrasoundEnv, location=LOCATION, episode_frames=10 ** 9, image_shape=image_shape,
                             scorer="analytic")
    env = ParallelEnv(workers, make, mp_start_method="fork", num_threads=1, num_sub_threads=1)
    try:
        env.set_seed(0)
        policy = _constant_policy((workers,))
        env.rollout(10, policy=policy)
        t0 = time.perf_counter()
        env.rollout(frames, policy=policy, break_when_any_done=False)
        seconds = time.perf_counter() - t0
    finally:
        env.close()
    sim = UltrasoundSim(imaging=False)
    out = _rates(frames * workers, seconds, sim.frame_period, sim.substeps)
    out["workers"] = workers
    out["frames_per_s_per_worker"] = round(out["frames_per_s"] / workers, 1)
    return out


def measure_gym(frames: int = 1000, image_shape: tuple[int, int] = (128, 128), scorer: str = "detector") -> dict:
    """Frames/s of the Gymnasium env's ``step`` (one frame per call, as OmniSafe and Gymnasium users step it)."""
    from capo_rl.envs.gym_env import SpineUltrasoundGymEnv

    env = SpineUltrasoundGymEnv(location=LOCATION, image_shape=image_shape, scorer=scorer)
    env.reset(seed=0)
    action = [SETPOINT_N]
    for _ in range(20):
        env.step(action)
    t0 = time.perf_counter()
    for _ in range(frames):
        env.step(action)
    sim = env.task.sim
    return _rates(frames, time.perf_counter() - t0, sim.frame_period, sim.substeps)


STEP_PARTS = ("targets", "physics", "image", "detector")
"""The parts of one frame that ``measure_breakdown`` times: the path and orientation targets
(``begin_frame``), the 10 physics steps with their control cycles, the observation with its B-mode image
(``end_frame``), and the detector's ``P_c`` (``DetectorScorer.score``)."""


def measure_breakdown(frames: int = 500, image_shape: tuple[int, int] = (128, 128)) -> dict:
    """Milliseconds per frame of each of ``STEP_PARTS`` and their ``total``, stepping the simulator as the
    env does (without dm_control's hooks, the observables and a wrapper around it).

    Examples:
        >>> parts = measure_breakdown(frames=3, image_shape=(64, 64))
        >>> all(parts[p] > 0 for p in STEP_PARTS) and abs(parts["total"] - sum(parts[p] for p in STEP_PARTS)) < 0.01
        True
    """
    from capo_rl.envs.imaging.scoring import DetectorScorer

    sim, scorer = UltrasoundSim(image_shape=image_shape), DetectorScorer()
    sim.reset(location=LOCATION, force=SETPOINT_N)
    seconds = dict.fromkeys(STEP_PARTS, 0.0)
    for i in range(frames + 20):  # the first 20 warm up
        t0 = time.perf_counter()
        sim.begin_frame(SETPOINT_N)
        t1 = time.perf_counter()
        for _ in range(sim.substeps):
            sim.control()
            sim.physics.step()
        t2 = time.perf_counter()
        frame = sim.end_frame()
        t3 = time.perf_counter()
        scorer.score(frame.bmode)
        t4 = time.perf_counter()
        if i >= 20:
            for part, dt in zip(STEP_PARTS, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                seconds[part] += dt
    out = {part: round(1e3 * t / frames, 3) for part, t in seconds.items()}
    out["total"] = round(sum(out.values()), 3)
    return out


SINGLE_PROCESS = ("physics_only", "full_step", "full_step_detector_reward", "gymnasium_step_detector_reward")
"""The single-process measurements, interleaved ``repeats`` times so that a drift in the machine's speed
(a shared VM's neighbours) falls on all of them alike."""


def _median_run(runs: list[dict]) -> dict:
    """The run with the median frames/s, plus the spread of all runs.

    >>> _median_run([{"frames_per_s": 3.0}, {"frames_per_s": 1.0}, {"frames_per_s": 2.0}])
    {'frames_per_s': 2.0, 'runs_frames_per_s': [3.0, 1.0, 2.0]}
    """
    ordered = sorted(runs, key=lambda r: r["frames_per_s"])
    out = dict(ordered[len(ordered) // 2])
    out["runs_frames_per_s"] = [r["frames_per_s"] for r in runs]
    return out


def run(out: Path, frames: int, workers: int, image_shape: tuple[int, int], repeats: int = 3) -> dict:
    """Measure them all (the single-process ones ``repeats`` times, interleaved; medians) and write the report."""
    from tqdm import tqdm

    measure = {"physics_only": lambda: measure_physics(frames),
               "full_step": lambda: measure_env(frames, image_shape),
               "full_step_detector_reward": lambda: measure_env(frames // 2, image_shape, scorer="detector"),
               "gymnasium_step_detector_reward": lambda: measure_gym(frames // 2, image_shape, scorer="detector")}
    runs: dict[str, list[dict]] = {name: [] for name in SINGLE_PROCESS}
    breakdowns = []
    with tqdm(total=repeats * (len(SINGLE_PROCESS) + 1) + 1, desc="env speed") as bar:
        for _ in range(repeats):
            for name in SINGLE_PROCESS:
                runs[name].append(measure[name]())
                bar.update()
            breakdowns.append(measure_breakdown(frames // 4, image_shape))
            bar.update()
        parallel = f"full_step_parallel_{workers}"
        results = {name: _median_run(r) for name, r in runs.items()}
        results[parallel] = measure_parallel(workers, frames // 2, image_shape)
        bar.update()
    results["breakdown_ms_per_frame"] = {part: float(np.median([b[part] for b in breakdowns]))
                                         for part in (*STEP_PARTS, "total")}
    results["breakdown_runs_ms_per_frame"] = breakdowns
    results.update(image_shape=list(image_shape), repeats=repeats, torch_threads=torch.get_num_threads(),
                   cpu_count=os.cpu_count(), target_full_steps_per_s=TARGET_FULL_STEPS_PER_S,
                   target_detector_steps_per_s=TARGET_DETECTOR_STEPS_PER_S)
    results["target_met"] = results["full_step"]["frames_per_s"] >= TARGET_FULL_STEPS_PER_S
    results["detector_target_met"] = results["full_step_detector_reward"]["frames_per_s"] >= TARGET_DETECTOR_STEPS_PER_S
    results["gymnasium_detector_target_met"] = (results["gymnasium_step_detector_reward"]["frames_per_s"]
                                                >= TARGET_DETECTOR_STEPS_PER_S)
    physics = results["physics_only"]["frames_per_s"]
    for name in SINGLE_PROCESS[1:]:
        results[name]["ratio_to_physics_only"] = round(results[name]["frames_per_s"] / physics, 3)
    results["full_step_detector_reward"]["ratio_to_full_step"] = round(
        results["full_step_detector_reward"]["frames_per_s"] / results["full_step"]["frames_per_s"], 3)
    out.mkdir(parents=True, exist_ok=True)
    (out / "env_speed.json").write_text(json.dumps(results, indent=2))
    rows = ["| measurement | frames/s (median) | runs | physics steps/s | x real time | / physics only |",
            "|---|---:|---|---:|---:|---:|"]
    for name in (*SINGLE_PROCESS, parallel):
        r = results[name]
        label = name.replace("_", " ")
        if "workers" in r:
            label += f" (total; {r['frames_per_s_per_worker']} per worker)"
        spread = ", ".join(str(v) for v in r.get("runs_frames_per_s", [r["frames_per_s"]]))
        rows.append(f"| {label} | {r['frames_per_s']} | {spread} | {r['physics_steps_per_s']} | {r['realtime_factor']} | "
                    f"{r.get('ratio_to_physics_only', '')} |")
    parts = results["breakdown_ms_per_frame"]
    columns = (*STEP_PARTS, "total")
    breakdown = ["", "Where a frame's time goes (ms per frame, the simulator stepped as the env does, without dm_control's",
                 f"hooks, the observables and a wrapper; measured in each of the {repeats} interleaved repeats, medians",
                 "per part):",
                 "", "| " + " | ".join(columns) + " |", "|" + "---:|" * len(columns),
                 "| " + " | ".join(f"{parts[c]:.2f}" for c in columns) + " |"]
    verdict = "met" if results["target_met"] else "NOT met"
    detector_verdict = "met" if results["detector_target_met"] else "NOT met"
    gym_verdict = "met" if results["gymnasium_detector_target_met"] else "NOT met"
    text = (f"# Ultrasound env speed ({image_shape[0]} x {image_shape[1]} images, {LOCATION}, {SETPOINT_N} N)\n\n"
            + "\n".join(rows)
            + f"\n\nTarget >= {TARGET_FULL_STEPS_PER_S:.0f} full steps/s per process: **{verdict}**; with the "
            f"detector's reward >= {TARGET_DETECTOR_STEPS_PER_S:.0f}: **{detector_verdict}** in TorchRL (the detector step "
            f"runs at {results['full_step_detector_reward']['ratio_to_full_step']} of the analytic one), "
            f"**{gym_verdict}** in Gymnasium. "
            f"One frame = 40 ms of simulated time (10 physics steps of 4 ms). Medians of {repeats} interleaved runs; "
            f"{os.cpu_count()} CPUs, {torch.get_num_threads()} torch threads.\n" + "\n".join(breakdown) + "\n")
    (out / "env_speed.md").write_text(text)
    print(text)
    return results


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/env_speed"))
    parser.add_argument("--frames", type=int, default=2000, help="frames per measurement")
    parser.add_argument("--workers", type=int, default=2, help="ParallelEnv processes")
    parser.add_argument("--image", type=int, nargs=2, default=(128, 128), metavar=("H", "W"))
    parser.add_argument("--repeats", type=int, default=3, help="interleaved runs of each single-process measurement")
    args = parser.parse_args(argv)
    if args.frames < 10 or args.workers < 1 or args.repeats < 1:
        parser.error(f"--frames={args.frames} must be >= 10, --workers={args.workers} >= 1 and --repeats={args.repeats} >= 1")
    run(args.out, args.frames, args.workers, tuple(args.image), args.repeats)


if __name__ == "__main__":
    main()
