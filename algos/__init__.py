"""capo_rl.algos: TorchRL-style trainer scripts and their configs (installed as ``capo_rl.algos``).

Importing it registers the cost-wrapped Gymnasium env ``capo_rl/PendulumCost-v0``
(:class:`capo_rl.algos.env_factory.PendulumCostEnv`); the entry point is a string, so this import
stays light (no torchrl until the env is made).
"""

import gymnasium

PENDULUM_COST_ID = "capo_rl/PendulumCost-v0"
"""Pendulum-v1 with cost 1 per step above an angular-speed limit (see ``PendulumCostEnv``)."""
PENDULUM_MAX_EPISODE_STEPS = 200
"""Pendulum-v1's own time limit."""

if PENDULUM_COST_ID not in gymnasium.registry:
    gymnasium.register(PENDULUM_COST_ID, entry_point="capo_rl.algos.env_factory:PendulumCostEnv",
                       max_episode_steps=PENDULUM_MAX_EPISODE_STEPS)
