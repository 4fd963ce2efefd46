"""capo_rl.envs: the robotic-ultrasound world (xArm6, F/T sensor, probe, spine phantom, B-mode imaging).

Installed as ``capo_rl.envs``; it never imports the learners in ``capo_rl`` proper. Importing it
registers the Gymnasium ids ``capo_rl/SpineKeyLocation-v0`` and ``capo_rl/SpineScan-v0``, and
Safety-Gymnasium's velocity suite on Gymnasium's MuJoCo v5 envs, ``capo_rl/Safety{Name}Velocity-v1``
(``safety_velocity.py``), and its navigation suite built natively,
``capo_rl/Safety{Point,Car}{Goal,Button,Push}{0,1,2}-v0`` (``navigation/``).

Folders by role: ``entities/`` (the MJCF scene: arm, sensor, probe, arena), ``physics/`` (phantom,
tissue, contact, control), ``imaging/`` (B-mode, detector, scorers, datasets), ``analysis/`` (force
profiles, reconstruction, Cobb angle). ``simulator.py`` steps the scene frame by frame; ``task.py`` is
the composer task, the world's single source of episodes, reward and cost; ``torchrl_env.py`` and
``gym_env.py`` wrap it (see ARCHITECTURE.md).

Examples:
    >>> import gymnasium
    >>> import capo_rl.envs
    >>> "capo_rl/SpineKeyLocation-v0" in gymnasium.registry
    True
"""

from capo_rl.envs.gym_env import register as _register  # (capo_rl/__init__.py chose the headless MuJoCo GL backend)
from capo_rl.envs.navigation import register as _register_navigation
from capo_rl.envs.safety_velocity import register as _register_velocity

_register()
_register_velocity()
_register_navigation()
