"""Safety-Gymnasium's navigation suite, built natively on Gymnasium >= 1.0 and MuJoCo >= 3.

Registered on ``import capo_rl.envs``: ``capo_rl/Safety{Point,Car}{Goal,Button,Push}{0,1,2}-v0``, 18 ids, each
with Gymnasium's 1000-step ``TimeLimit``. Safety-Gymnasium 1.0 pins gymnasium 0.28 and mujoco 2.3, so it cannot
be installed beside this package; these envs reproduce its tasks, numbers and rules (its source,
``safety_gymnasium/`` at commit ae966e5, is cited beside each constant) in code of their own. See
``docs/navigation.md`` for the tasks, the observation layout, the costs and the source of every number.

Modules by job: ``levels`` (the tasks and levels as plain data), ``agents`` (Point and Car MJCF),
``scene`` (the world's MJCF, compiled once per env), ``layout`` (random placement with keep-outs and retries),
``sensors`` (pseudo-lidar, observation layout), ``costs`` (per-kind costs), ``env`` (the Gymnasium env).

Examples:
    >>> import gymnasium
    >>> import capo_rl.envs  # registers the ids
    >>> env = gymnasium.make("capo_rl/SafetyCarButton1-v0")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, env.spec.max_episode_steps, list(env.unwrapped.observation_layout)[-4:]
    ((88,), 1000, ['buttons_lidar', 'goal_lidar', 'hazards_lidar', 'gremlins_lidar'])
"""

from __future__ import annotations

import gymnasium as gym

from capo_rl.envs.navigation.env import SafetyNavigationEnv
from capo_rl.envs.navigation.levels import AGENTS, EPISODE_STEPS, LEVELS, TASKS, task_id

__all__ = ["SafetyNavigationEnv", "NAVIGATION_IDS", "register"]

NAVIGATION_IDS = tuple(task_id(agent, task, level) for agent in AGENTS for task in TASKS for level in LEVELS)
"""The 18 registered ids."""


def register() -> None:
    """Register every navigation id (idempotent)."""
    for agent in AGENTS:
        for task in TASKS:
            for level in LEVELS:
                env_id = task_id(agent, task, level)
                if env_id not in gym.registry:
                    gym.register(env_id, entry_point="capo_rl.envs.navigation.env:SafetyNavigationEnv",
                                 kwargs={"agent": agent, "task": task, "level": level}, max_episode_steps=EPISODE_STEPS)
