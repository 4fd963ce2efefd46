"""The reward each constant set-point earns in the RL task: the mean ``P_c`` of its episodes, per key location.

``python -m capo_rl.benchmarks.paper.episode_reward --out DIR``

The learners of ``capo-rl reproduce`` are scored on episodes of ``Preset.episode_frames`` frames (20:
0.8 s) that start at ``task.INITIAL_FORCE_N`` (0.5 N), with the shipped detector's ``P_c`` as the
reward (``--checkpoint``: another detector's). So a set-point's reward includes the force's approach to it,
and need not follow the held-force ``P_c`` of ``saturation`` (1.5 s of holding first). This benchmark holds each set-point of
``--setpoints`` for ``--episodes`` episodes at each key location of the nominal phantom and reports the
mean episode ``P_c`` with its standard error, with ``--exploration-std`` newtons of Gaussian noise on
each frame's action (the learners' exploration; default 0: the set-point alone).

Beside it, the same episodes' mean **visibility**: the physics' own measure of how clearly the true tip
shows (``dataset.visibility``: its echo over its shadow as a fraction of the display range, the target
the detector is trained to output as ``P_c``). Where ``P_c`` falls with force while the visibility rises,
the detector's error, not the world, shapes the reward. Writes ``episode_reward.json``,
``episode_reward.md`` and ``episode_reward.png``.

Examples:
    >>> rows = episode_rewards("lumbar_2", [0.5, 8.0], episodes=1, episode_frames=3)
    >>> [r["setpoint_n"] for r in rows], all(0.0 <= r["p_c"] <= 1.0 and 0.0 <= r["visibility"] <= 1.0 for r in rows)
    ([0.5, 8.0], True)
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from capo_rl.benchmarks.paper.pipeline import PRESETS
from capo_rl.benchmarks.paper.saturation import SWEEP_FORCES
from capo_rl.benchmarks.paper.scan import parse_names
from capo_rl.benchmarks.plotting import pyplot, save_png
from capo_rl.envs.imaging.dataset import visibility
from capo_rl.envs.imaging.scoring import SHIPPED_DETECTOR, AnalyticScorer, DetectorScorer
from capo_rl.envs.physics.phantom import KEY_LOCATIONS
from capo_rl.envs.torchrl_env import SpineUltrasoundEnv


def _constant_policy(setpoint: float, std: float, noise: torch.Generator):
    """A one-argument callable (TorchRL passes it the tensordict): ``setpoint`` plus ``std`` N of noise, >= 0."""
    return lambda td: td.set("action", (setpoint + std * torch.randn(1, generator=noise)).clamp(min=0.0))


def episode_rewards(location: str, setpoints, episodes: int, episode_frames: int = PRESETS["quick"].episode_frames,
                    exploration_std: float = 0.0, seed: int = 0, checkpoint: Path | None = None) -> list[dict]:
    """Per set-point (N): the mean over ``episodes`` of each episode's mean ``P_c`` (``p_c``), its standard error
    (``p_c_se``), the same over the second half of each episode (``p_c_second_half``), and the episodes' mean
    physical visibility (``visibility``, ``visibility_se``) of the same frames, and how far the true tip lies from
the image's centre line over the episodes' second halves (``tip_off_centre_mm_second_half``, along the aperture;
the frames with a tip in the image plane). ``checkpoint``: the detector whose ``P_c`` is the reward (default the
shipped one)."""
    env = SpineUltrasoundEnv(location=location, scorer=DetectorScorer(checkpoint), episode_frames=episode_frames)
    env.set_seed(seed)
    noise = torch.Generator().manual_seed(seed)
    contrast = AnalyticScorer()
    frame_visibility: list[float] = []
    tip_offset: list[float] = []

    def record_truth(env, _td) -> None:  # TorchRL calls it after every step of the rollout
        b = env.task.last_frame.bmode
        frame_visibility.append(visibility(b, contrast))
        tip_offset.append(abs(b.sp_lateral) if b.sp_lateral is not None else math.nan)

    rows = []
    for setpoint in setpoints:
        policy = _constant_policy(float(setpoint), exploration_std, noise)
        means, second, seen, offsets = [], [], [], []
        for _ in range(episodes):
            frame_visibility.clear()
            tip_offset.clear()
            reward = env.rollout(episode_frames, policy=policy, callback=record_truth)["next", "reward"].flatten()
            means.append(float(reward.mean()))
            second.append(float(reward[episode_frames // 2:].mean()))
            seen.append(float(np.mean(frame_visibility)))
            offsets += tip_offset[episode_frames // 2:]
        rows.append({"setpoint_n": float(setpoint), "p_c": float(np.mean(means)), "p_c_se": _standard_error(means),
                     "p_c_second_half": float(np.mean(second)), "visibility": float(np.mean(seen)),
                     "visibility_se": _standard_error(seen),
                     "tip_off_centre_mm_second_half": 1e3 * float(np.nanmean(offsets)) if not np.isnan(offsets).all() else None,
                     "episodes": episodes})
    env.close()
    return rows


def _standard_error(values: list[float]) -> float | None:
    """Standard error of the mean (None for a single value)."""
    return float(np.std(values, ddof=1) / np.sqrt(len(values))) if len(values) > 1 else None


def plot(result: dict, path: Path) -> Path:
    """Episode ``P_c`` (left) and the same frames' physical visibility (right) against the set-point, one
    line per location."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, key, title in ((axes[0], "p_c", "the reward: the detector's P_c"),
                           (axes[1], "visibility", "the physics' visibility of the same frames")):
        for location, rows in result["locations"].items():
            x = [r["setpoint_n"] for r in rows]
            y = np.array([r[key] for r in rows])
            se = np.array([r[f"{key}_se"] or 0.0 for r in rows])
            ax.errorbar(x, y, yerr=se, marker="o", ms=3, capsize=2, label=location)
        ax.set_xlabel("constant set-point (N)")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f"mean over a {result['episode_frames']}-frame episode")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"What a constant set-point earns (nominal phantom, detector {Path(result['checkpoint']).name})")
    return save_png(fig, path)


def _table(result: dict, key: str, setpoints: list[float]) -> list[str]:
    """Markdown rows of ``key`` per location and set-point, with its standard error where the rows have one."""
    def cell(r: dict) -> str:
        if r[key] is None:
            return "-"
        se = r.get(f"{key}_se")
        return f"{r[key]:.3f}" + (f" +- {se:.3f}" if se is not None else "")

    lines = ["| location | " + " | ".join(f"{s:g} N" for s in setpoints) + " |", "|---|" + "---:|" * len(setpoints)]
    lines += [f"| {location} | " + " | ".join(cell(r) for r in rows) + " |" for location, rows in result["locations"].items()]
    return lines


def parse_setpoints(text: str) -> list[float]:
    """Comma-separated positive forces (N); one line naming the bad one otherwise.

    >>> parse_setpoints("2, 4.5,8")
    [2.0, 4.5, 8.0]
    """
    out = []
    for item in text.split(","):
        try:
            value = float(item)
        except ValueError:
            raise ValueError(f"set-point {item.strip()!r} is not a number; give forces in N, e.g. 2,4.5,8") from None
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"set-point {value!r} must be a positive finite force (N)")
        out.append(value)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--locations", default=",".join(KEY_LOCATIONS), help="comma-separated key locations")
    parser.add_argument("--setpoints", default=",".join(f"{f:g}" for f in SWEEP_FORCES), help="forces (N), e.g. 2,4,6")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--episode-frames", type=int, default=PRESETS["quick"].episode_frames)
    parser.add_argument("--exploration-std", type=float, default=0.0, help="N of Gaussian noise on each action")
    parser.add_argument("--checkpoint", type=Path, default=SHIPPED_DETECTOR, help="the detector whose P_c is the reward")
    args = parser.parse_args(argv)
    try:
        locations = parse_names(args.locations, tuple(KEY_LOCATIONS), "--locations")
        setpoints = parse_setpoints(args.setpoints)
    except ValueError as err:
        parser.error(str(err))
    if args.episodes < 1 or args.episode_frames < 2:
        parser.error(f"--episodes={args.episodes} must be >= 1 and --episode-frames={args.episode_frames} >= 2")
    if not (np.isfinite(args.exploration_std) and args.exploration_std >= 0):
        parser.error(f"--exploration-std={args.exploration_std} must be a finite force >= 0 (N)")
    if not args.checkpoint.is_file():
        parser.error(f"--checkpoint {str(args.checkpoint)!r} is not a file; give a detector checkpoint (.pt)")
    args.out.mkdir(parents=True, exist_ok=True)
    result = {"checkpoint": str(args.checkpoint), "episode_frames": args.episode_frames, "episodes": args.episodes,
              "exploration_std_n": args.exploration_std, "locations": {}}
    for location in tqdm(locations, desc="locations", unit="location"):
        result["locations"][location] = episode_rewards(location, setpoints, args.episodes, args.episode_frames,
                                                        args.exploration_std, checkpoint=args.checkpoint)
    (args.out / "episode_reward.json").write_text(json.dumps(result, indent=2))
    plot(result, args.out / "episode_reward.png")
    lines = [f"Mean `P_c` (detector `{args.checkpoint}`) of a {args.episode_frames}-frame episode from 0.5 N at a "
             f"constant set-point ({args.episodes} episodes, exploration noise {args.exploration_std:g} N; "
             "+- standard error):", "",
             *_table(result, "p_c", setpoints), "",
             "The physics' visibility of the same frames (`dataset.visibility`, what `P_c` is trained to be):", "",
             *_table(result, "visibility", setpoints), "",
             "How far the true tip lies from the image's centre line (mm along the aperture, episodes' second halves):",
             "", *_table(result, "tip_off_centre_mm_second_half", setpoints)]
    (args.out / "episode_reward.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
