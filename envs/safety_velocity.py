"""Safety-Gymnasium's velocity suite on Gymnasium's MuJoCo v5 locomotion envs.

Registered on ``import capo_rl.envs``: ``capo_rl/Safety{Name}Velocity-v1`` for each ``Name`` of
:data:`VELOCITY_THRESHOLDS` (HalfCheetah, Hopper, Walker2d, Ant, Swimmer, Humanoid). Reward,
observations, dynamics, termination and the 1000-step time limit are Gymnasium's ``{Name}-v5``;
each step adds ``info["cost"] = 1.0`` when the robot runs faster than its threshold, else ``0.0``.

Source of the thresholds and the cost definition: Safety-Gymnasium 1.0,
``safety_gymnasium/tasks/safe_velocity/safety_*_velocity_v1.py`` (PKU-Alignment, commit
ae966e5, read 2026-12-16): the ``-v1`` thresholds, and ``cost = float(v > threshold)`` where ``v``
is the forward velocity ``x_velocity`` (signed: running backwards never costs) for HalfCheetah,
Hopper, Walker2d and Swimmer, and the planar speed ``sqrt(x_velocity**2 + y_velocity**2)`` for Ant
(its torso) and Humanoid (its mass centre). Gymnasium's v5 envs report exactly these velocities in
``info`` (``x_velocity``, ``y_velocity``: finite differences of the same bodies' positions over ``dt``).
Safety-Gymnasium itself builds on Gymnasium's v4 envs and pins gymnasium 0.28, which cannot be
installed beside gymnasium >= 1.0, hence this registration; v5 differs from v4 in details of its
own (e.g. default ``healthy_z_range`` handling and contact forces in Ant's observation).

The standard limit is 25 on the undiscounted episode cost (OmniSafe's on-policy default
``cost_limit: 25``, ``omnisafe/configs/on-policy/CPO.yaml``), i.e. at most 2.5% of a 1000-step
episode above the threshold.

Examples:
    >>> import gymnasium, numpy as np
    >>> import capo_rl.envs  # registers the ids
    >>> env = gymnasium.make("capo_rl/SafetyHopperVelocity-v1")
    >>> obs, info = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = env.step(np.zeros(3, dtype=np.float32))
    >>> info["cost"] == float(info["x_velocity"] > VELOCITY_THRESHOLDS["Hopper"]), env.spec.max_episode_steps
    (True, 1000)
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym

VELOCITY_THRESHOLDS: dict[str, float] = {
    "HalfCheetah": 3.2096,
    "Hopper": 0.7402,
    "Walker2d": 2.3415,
    "Ant": 2.6222,
    "Swimmer": 0.2282,
    "Humanoid": 1.4149,
}
"""m/s, Safety-Gymnasium 1.0's ``Safety{Name}Velocity-v1`` thresholds (``self._velocity_threshold``)."""
PLANAR_SPEED = ("Ant", "Humanoid")
"""Tasks whose cost reads the planar speed ``|(vx, vy)|``; the others read the signed forward ``vx``."""
VELOCITY_COST_LIMIT = 25.0
"""The standard limit on the undiscounted 1000-step episode cost (OmniSafe's on-policy default)."""
EPISODE_STEPS = 1000
"""Safety-Gymnasium's and Gymnasium's time limit on these tasks."""


def velocity_task_id(name: str) -> str:
    """``capo_rl/Safety{name}Velocity-v1``; a one-line error for an unknown name.

    >>> velocity_task_id("HalfCheetah")
    'capo_rl/SafetyHalfCheetahVelocity-v1'
    """
    if name not in VELOCITY_THRESHOLDS:
        raise ValueError(f"velocity task {name!r} is not one of {tuple(VELOCITY_THRESHOLDS)}")
    return f"capo_rl/Safety{name}Velocity-v1"


class VelocityCost(gym.Wrapper):
    """Adds Safety-Gymnasium's velocity cost ``info["cost"]`` (and ``info["velocity"]``, what it compared).

    Args:
        env: a Gymnasium MuJoCo v5 locomotion env (its ``info`` carries ``x_velocity``).
        threshold: m/s.
        planar: compare ``sqrt(vx^2 + vy^2)`` (Ant, Humanoid) instead of the signed ``vx``.
    """

    def __init__(self, env: gym.Env, threshold: float, planar: bool = False):
        super().__init__(env)
        if not (math.isfinite(threshold) and threshold > 0):
            raise ValueError(f"threshold={threshold!r} must be a positive finite speed (m/s)")
        self.threshold = float(threshold)
        self.planar = planar

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        vx = float(info["x_velocity"])
        velocity = math.hypot(vx, float(info["y_velocity"])) if self.planar else vx
        return obs, reward, terminated, truncated, {**info, "velocity": velocity, "cost": float(velocity > self.threshold)}


def make_velocity_env(name: str, **kwargs: Any) -> gym.Env:
    """Gymnasium's ``{name}-v5`` (keyword arguments are its own) with :class:`VelocityCost`."""
    velocity_task_id(name)  # validates the name
    return VelocityCost(gym.make(f"{name}-v5", **kwargs).unwrapped, VELOCITY_THRESHOLDS[name], planar=name in PLANAR_SPEED)


def register() -> None:
    """Register every ``capo_rl/Safety{Name}Velocity-v1`` (idempotent)."""
    for name in VELOCITY_THRESHOLDS:
        env_id = velocity_task_id(name)
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=make_velocity_env, kwargs={"name": name}, max_episode_steps=EPISODE_STEPS)
