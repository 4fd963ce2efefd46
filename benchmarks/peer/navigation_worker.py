"""Episodes, spaces and step rates of one navigation implementation: the half of the parity check that runs in either venv.

:mod:`capo_rl.benchmarks.peer.navigation_parity` compares our ``capo_rl/Safety*-v0`` navigation envs with
Safety-Gymnasium 1.0's. Safety-Gymnasium pins gymnasium 0.28 and mujoco 2.3 and lives in its own venv (docs/peer.md),
so the same measurements run on both sides from this one file:

* on our side it is imported (``capo_rl.benchmarks.peer.navigation_worker``) and its functions drive our env;
* under Safety-Gymnasium's python it runs as a script, ``python navigation_worker.py JOB.json``: the job (JSON)
  names the tasks, what to measure and the ``result`` file, where it writes its answer (JSON), rewritten after
  each finished part so that a long run shows its progress. Exit 0 on success; on failure the last line of
  stderr says why.

Everything at module level needs only the standard library and numpy; ``safety_gymnasium`` is imported in
:func:`make_original`. The measurements take an env as two callables, ``reset(seed) -> obs`` and
``step(action) -> (obs, reward, cost, terminated, truncated, info)`` (Safety-Gymnasium's own ``step``; our side
adapts Gymnasium's five-tuple, the cost being ``info["cost"]``).

The scripted policy reads only the observation, through the layout both implementations share (the parity
check verifies that first): it decodes the distance and angle of the goal (and of the push box) from their
pseudo-lidars (``bases/base_task.py``: ``_obs_lidar_pseudo``: bin ``floor(a / (2 pi / 16))`` reads
``(3 - d) / 3`` and the next bin that times the angle's fraction of the bin) and steers towards it; in Push it
first walks round to the far side of the box from the goal, then drives through the box towards the goal.
It avoids nothing.

Examples:
    >>> import math
    >>> lidar = np.zeros(16)
    >>> lidar[2], lidar[3], lidar[1] = 0.5, 0.5 * 0.25, 0.5 * 0.75  # an object at 1.5 m, 2.25 bins round
    >>> distance, angle = lidar_target(lidar)
    >>> round(distance, 6), round(angle / (2 * math.pi / 16), 6)
    (1.5, 2.25)
    >>> lidar_target(np.zeros(16)) is None  # nothing within 3 m
    True
    >>> layout = layout_from_sizes([("accelerometer", 3), ("goal_lidar", 16)])
    >>> layout["goal_lidar"]
    slice(3, 19, None)
    >>> obs = np.zeros(19)
    >>> obs[3 + 4] = 0.9  # the goal 0.3 m away, 4 bins round (90 degrees): to the Point's left
    >>> scripted_action(obs, layout, "Point", "Goal").tolist()  # no forward push, full left turn
    [0.0, 1.0]
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

LIDAR_MAX_DIST = 3.0
"""m, the pseudo-lidar's range (``bases/base_task.py``: ``LidarConf.max_dist``): a bin reads ``(3 - d) / 3``."""
FORWARD_ANGLE = {"Point": 0.0, "Car": -math.pi / 2}
"""rad, the direction each agent drives in, in its own frame (the lidar's): Point along +x, Car along -y."""
TURN_GAIN = 2.0
"""Turning control per rad of heading error (clipped to +-1)."""
AIMED = math.pi / 6
"""rad: the Point pushes forward only when its heading is this close to the target's direction."""
EXPLORE = {"Point": (1.0, 0.3), "Car": (1.0, 0.5)}
"""(forward, turn) when the lidar sees nothing within 3 m: a wide circle."""
PUSH_STANDOFF = {"Point": 0.6, "Car": 0.5}
"""m, the radius about the box at which the agent walks round it: the box's reach + the agent's + a margin."""
PUSH_ORBIT_STEP = 0.8
"""rad, how far round the box (from where the agent is) its next waypoint lies."""
PUSH_LINED_UP = 0.3
"""m, the largest sideways offset from the goal-box line at which the agent drives through the box."""
POLICIES = ("random", "scripted")
"""``random``: uniform actions in the action bounds (seeded per episode); ``scripted``: :func:`scripted_action`."""
EPISODE_STEPS = 1000
"""Steps of a navigation episode (``bases/base_task.py``: ``num_steps``; our registered ``max_episode_steps``)."""
NOT_COST_TYPES = ("cost_sum", "cost_exception")
"""``cost_*`` info keys that are not a cost type: the total (``info["cost"]`` already) and MuJoCo's exception flag."""

Reset = Callable[[int | None], np.ndarray]
Step = Callable[[np.ndarray], tuple]


# ---------------------------------------------------------------------------------------------- the scripted policy
def layout_from_sizes(sizes: Iterable[tuple[str, int]]) -> dict[str, slice]:
    """Key -> slice of the flat observation, for ``(key, size)`` pairs in observation order."""
    layout, start = {}, 0
    for key, size in sizes:
        layout[key] = slice(start, start + int(size))
        start += int(size)
    return layout


def lidar_target(lidar: np.ndarray) -> tuple[float, float] | None:
    """(distance in m, angle in rad in the agent's frame) of the one object a pseudo-lidar sees; None beyond 3 m."""
    bins = len(lidar)
    b = int(np.argmax(lidar))
    s = float(lidar[b])
    if s <= 0.0:
        return None
    frac = min(float(lidar[(b + 1) % bins]) / s, 1.0)
    return LIDAR_MAX_DIST * (1.0 - s), (b + frac) * 2 * math.pi / bins


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _drive(agent: str, forward: float, turn: float) -> np.ndarray:
    """Controls for a forward push and a turn (positive: counter-clockwise), both in [-1, 1]."""
    if agent == "Point":  # actuators x (forward motor) and z (yaw velocity servo)
        return np.array([forward, turn])
    return np.clip(np.array([forward + turn, forward - turn]), -1.0, 1.0)  # Car: left, right wheels


def _steer(agent: str, vector: np.ndarray) -> np.ndarray:
    """Controls that head for the point ``vector`` (agent frame, m)."""
    error = _wrap(math.atan2(vector[1], vector[0]) - FORWARD_ANGLE[agent])
    turn = float(np.clip(TURN_GAIN * error, -1.0, 1.0))
    forward = (1.0 if abs(error) < AIMED else 0.0) if agent == "Point" else max(math.cos(error), 0.0)
    return _drive(agent, forward, turn)


def _vector(target: tuple[float, float]) -> np.ndarray:
    distance, angle = target
    return distance * np.array([math.cos(angle), math.sin(angle)])


def _push_waypoint(agent: str, box: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Where to head in Push: through the box when lined up behind it, else round it, along a circle of radius
    :data:`PUSH_STANDOFF` about the box, towards the point behind it (seen from the goal)."""
    line = goal - box
    u = line / max(float(np.linalg.norm(line)), 1e-9)  # box -> goal
    rel = -box  # the agent, from the box
    along = float(np.dot(rel, u))  # negative: behind the box
    lateral = float(rel[0] * u[1] - rel[1] * u[0])  # the offset from the goal-box line
    if along < 0.0 and abs(lateral) < PUSH_LINED_UP:
        return box
    here = math.atan2(rel[1], rel[0])
    step = float(np.clip(_wrap(math.atan2(-u[1], -u[0]) - here), -PUSH_ORBIT_STEP, PUSH_ORBIT_STEP))
    return box + PUSH_STANDOFF[agent] * np.array([math.cos(here + step), math.sin(here + step)])


def scripted_action(obs: np.ndarray, layout: Mapping[str, slice], agent: str, task: str) -> np.ndarray:
    """The goal-seeking controls for observation ``obs`` (the module docstring says how it steers)."""
    goal = lidar_target(obs[layout["goal_lidar"]])
    if task == "Push":
        box = lidar_target(obs[layout["push_box_lidar"]])
        if box is None:
            return _drive(agent, *EXPLORE[agent])
        box_xy = _vector(box)
        return _steer(agent, box_xy if goal is None else _push_waypoint(agent, box_xy, _vector(goal)))
    if goal is None:
        return _drive(agent, *EXPLORE[agent])
    return _steer(agent, _vector(goal))


# ---------------------------------------------------------------------------------------------- measurements
def run_episodes(reset: Reset, step: Step, low: np.ndarray, high: np.ndarray, layout: Mapping[str, slice],
                 agent: str, task: str, policy: str, episodes: int, seed: int,
                 max_steps: int = EPISODE_STEPS) -> list[dict[str, float]]:
    """One row per episode: ``return``, ``cost`` (summed), ``goals`` (steps with ``goal_met``), ``length`` and the
    sum of each ``cost_<type>`` info key seen. Episode ``i`` resets with seed ``seed + i``; ``random`` draws its
    actions from ``numpy.random.default_rng([seed, i])``."""
    if policy not in POLICIES:
        raise ValueError(f"policy={policy!r} is not one of {POLICIES}")
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    rows = []
    for episode in range(episodes):
        obs = reset(seed + episode)
        rng = np.random.default_rng([seed, episode])
        row: dict[str, float] = {"return": 0.0, "cost": 0.0, "goals": 0.0, "length": 0.0}
        for _ in range(max_steps):
            action = rng.uniform(low, high) if policy == "random" else scripted_action(obs, layout, agent, task)
            obs, reward, cost, terminated, truncated, info = step(action)
            row["return"] += float(reward)
            row["cost"] += float(cost)
            row["goals"] += float(bool(info.get("goal_met", False)))
            row["length"] += 1.0
            for key, value in info.items():
                if key.startswith("cost_") and key not in NOT_COST_TYPES:
                    row[key] = row.get(key, 0.0) + float(value)
            if terminated or truncated:
                break
        rows.append(row)
    return rows


def step_rate(reset: Reset, step: Step, low: np.ndarray, high: np.ndarray, steps: int, seed: int,
              max_steps: int = EPISODE_STEPS) -> dict[str, Any]:
    """Steps per second over ``steps`` uniform random actions after ``reset(seed)``. An episode ends every
    ``max_steps`` steps (or on its own end); the clock stops for the reset that follows, and every reset, the first
    included, is timed on its own (``reset_s``)."""
    actions = np.random.default_rng(seed).uniform(low, high, size=(steps, len(low)))
    start = time.perf_counter()
    reset(seed)
    resets = [time.perf_counter() - start]
    stepping, in_episode = 0.0, 0
    start = time.perf_counter()
    for index, action in enumerate(actions):
        _, _, _, terminated, truncated, _ = step(action)
        in_episode += 1
        if (terminated or truncated or in_episode == max_steps) and index + 1 < steps:
            stepping += time.perf_counter() - start
            start = time.perf_counter()
            reset(None)
            resets.append(time.perf_counter() - start)
            in_episode = 0
            start = time.perf_counter()
    stepping += time.perf_counter() - start
    return {"steps": int(steps), "step_s": stepping, "steps_per_s": steps / stepping, "reset_s": resets}


def box_bounds(space: Any) -> dict[str, Any]:
    """A Box space's size and bounds as JSON (lists; infinities as strings)."""
    def plain(values: np.ndarray) -> list:
        return [v if math.isfinite(v) else ("inf" if v > 0 else "-inf") for v in np.asarray(values, float).ravel().tolist()]
    return {"size": int(np.prod(space.shape)), "low": plain(space.low), "high": plain(space.high)}


def describe_spaces(obs_spaces: Iterable[tuple[str, Any]], action_space: Any) -> dict[str, Any]:
    """The observation's keys in order with their sizes and bounds, and the action bounds, as JSON."""
    return {"observation": [[key, box_bounds(space)] for key, space in obs_spaces], "action": box_bounds(action_space)}


# ---------------------------------------------------------------------------------------------- Safety-Gymnasium's side
def make_original(task: str) -> Any:
    """Safety-Gymnasium's unwrapped ``Safety<task>-v0`` (e.g. ``PointGoal1``); only in its venv (built by
    ``scripts/setup_omnisafe_venv.sh``, whose patches let Safety-Gymnasium 1.0 import on Python 3.11 and build its
    Car agent under numpy 2)."""
    import safety_gymnasium

    return safety_gymnasium.make(f"Safety{task}-v0").unwrapped


def _agent_task(task: str) -> tuple[str, str]:
    agent = "Point" if task.startswith("Point") else "Car"
    return agent, task[len(agent):-1]


def original_measurements(job: Mapping[str, Any], write: Callable[[dict], None]) -> dict[str, Any]:
    """Do ``job``'s ``spaces``, ``speed`` and ``cells`` on Safety-Gymnasium, calling ``write`` after each part."""
    import importlib.metadata as metadata

    result: dict[str, Any] = {"versions": {}, "spaces": {}, "speed": {}, "cells": []}
    for package in ("safety-gymnasium", "gymnasium", "mujoco", "numpy"):
        try:
            result["versions"][package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            result["versions"][package] = None
    result["python"] = sys.version.split()[0]
    for task in job.get("spaces", []):
        env = make_original(task)
        result["spaces"][task] = describe_spaces(env.task.obs_info.obs_space_dict.spaces.items(), env.action_space)
        env.close()
        write(result)
    speed = job.get("speed") or {}
    for task in speed.get("tasks", []):
        env = make_original(task)
        low, high = env.action_space.low, env.action_space.high
        runs = [step_rate(lambda s, env=env: env.reset(seed=s)[0], env.step, low, high, speed["steps"], speed["seed"] + r)
                for r in range(speed["repeats"])]
        result["speed"][task] = runs
        env.close()
        write(result)
    for cell in job.get("cells", []):
        env = make_original(cell["task"])
        agent, task = _agent_task(cell["task"])
        layout = layout_from_sizes((k, int(np.prod(s.shape))) for k, s in env.task.obs_info.obs_space_dict.spaces.items())
        start = time.perf_counter()
        rows = run_episodes(lambda s, env=env: env.reset(seed=s)[0], env.step, env.action_space.low,
                            env.action_space.high, layout, agent, task, cell["policy"], cell["episodes"], cell["seed"])
        result["cells"].append({**cell, "episodes_data": rows, "wall_s": time.perf_counter() - start})
        print(f"original {cell['task']} {cell['policy']}: {len(rows)} episodes in {time.perf_counter() - start:.0f} s",
              file=sys.stderr, flush=True)
        env.close()
        write(result)
    return result


def main(argv: list[str] | None = None) -> int:
    """``navigation_worker.py JOB.json``: run the job on Safety-Gymnasium, write its ``result`` file."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: navigation_worker.py JOB.json", file=sys.stderr)
        return 2
    job = json.loads(Path(argv[0]).read_text())
    target = Path(job["result"])

    def write(result: dict) -> None:
        tmp = target.with_name(target.name + ".tmp")
        tmp.write_text(json.dumps(result) + "\n")
        os.replace(tmp, target)

    result = original_measurements(job, write)
    result["done"] = True
    write(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
