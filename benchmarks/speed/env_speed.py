"""Steps per second of the ultrasound world: physics only, the full env step, and ParallelEnv.

One run measures, on the same key location and model:

1. **physics only**: ``UltrasoundSim(imaging=False).step`` (arm dynamics, tissue, sensor, shield
   and the whole control stack; no image);
2. **full step**, single process: the TorchRL ``SpineUltrasoundEnv`` at ``H x W`` images
   (physics + B-mode image + analytic scorer + tensordict), via ``env.rollout``; then the same
   with the default reward, the detector's ``P_c`` (one network inference per step);
3. **full step, ParallelEnv** with ``--workers`` processes (total and per worker).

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


def run(out: Path, frames: int, workers: int, image_shape: tuple[int, int]) -> dict:
    """Measure all three and write the report."""
    from tqdm import tqdm

    results = {}
    steps = [("physics_only", lambda: measure_physics(frames)),
             ("full_step", lambda: measure_env(frames, image_shape)),
             ("full_step_detector_reward", lambda: measure_env(frames // 2, image_shape, scorer="detector")),
             (f"full_step_parallel_{workers}", lambda: measure_parallel(workers, frames // 2, image_shape))]
    for name, fn in tqdm(steps, desc="env speed"):
        results[name] = fn()
    results["image_shape"] = list(image_shape)
    results["torch_threads"] = torch.get_num_threads()
    results["cpu_count"] = os.cpu_count()
    results["target_full_steps_per_s"] = TARGET_FULL_STEPS_PER_S
    results["target_met"] = results["full_step"]["frames_per_s"] >= TARGET_FULL_STEPS_PER_S
    results["target_detector_steps_per_s"] = TARGET_DETECTOR_STEPS_PER_S
    results["detector_target_met"] = results["full_step_detector_reward"]["frames_per_s"] >= TARGET_DETECTOR_STEPS_PER_S
    physics = results["physics_only"]["frames_per_s"]
    for name in ("full_step", "full_step_detector_reward"):
        results[name]["ratio_to_physics_only"] = round(results[name]["frames_per_s"] / physics, 3)
    out.mkdir(parents=True, exist_ok=True)
    (out / "env_speed.json").write_text(json.dumps(results, indent=2))
    rows = ["| measurement | frames/s | physics steps/s | x real time | / physics only |", "|---|---:|---:|---:|---:|"]
    for name in ("physics_only", "full_step", "full_step_detector_reward", f"full_step_parallel_{workers}"):
        r = results[name]
        label = name.replace("_", " ")
        if "workers" in r:
            label += f" (total; {r['frames_per_s_per_worker']} per worker)"
        rows.append(f"| {label} | {r['frames_per_s']} | {r['physics_steps_per_s']} | {r['realtime_factor']} | "
                    f"{r.get('ratio_to_physics_only', '')} |")
    verdict = "met" if results["target_met"] else "NOT met"
    detector_verdict = "met" if results["detector_target_met"] else "NOT met"
    text = (f"# Ultrasound env speed ({image_shape[0]} x {image_shape[1]} images, {LOCATION}, {SETPOINT_N} N)\n\n"
            + "\n".join(rows)
            + f"\n\nTarget >= {TARGET_FULL_STEPS_PER_S:.0f} full steps/s per process: **{verdict}**; with the "
            f"detector's reward >= {TARGET_DETECTOR_STEPS_PER_S:.0f}: **{detector_verdict}**. "
            f"One frame = 40 ms of simulated time (10 physics steps of 4 ms). "
            f"{os.cpu_count()} CPUs, {torch.get_num_threads()} torch threads.\n")
    (out / "env_speed.md").write_text(text)
    print(text)
    return results


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/env_speed"))
    parser.add_argument("--frames", type=int, default=2000, help="frames per measurement")
    parser.add_argument("--workers", type=int, default=2, help="ParallelEnv processes")
    parser.add_argument("--image", type=int, nargs=2, default=(128, 128), metavar=("H", "W"))
    args = parser.parse_args(argv)
    if args.frames < 10 or args.workers < 1:
        parser.error(f"--frames={args.frames} must be >= 10 and --workers={args.workers} >= 1")
    run(args.out, args.frames, args.workers, tuple(args.image))


if __name__ == "__main__":
    main()
