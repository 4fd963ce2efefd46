"""capo_rl.envs: the robotic-ultrasound world (xArm6, F/T sensor, probe, spine phantom, B-mode imaging).

Installed as ``capo_rl.envs``; it never imports the learners in ``capo_rl`` proper. Importing it
registers the Gymnasium ids ``capo_rl/SpineKeyLocation-v0`` and ``capo_rl/SpineScan-v0``.

Layers, bottom up: ``phantom`` (geometry), ``tissue`` and ``contact`` (mechanics, coupling),
``bmode`` (image formation), ``xarm6``/``ft_sensor``/``probe``/``world`` (the MuJoCo scene),
``control`` (shield, force, orientation, path), ``sim`` (the stepped simulator), ``task``
(episodes), then the interfaces ``torchrl_env``, ``gym_env`` and ``composer_env``.
"""

from capo_rl.envs.gym_env import register as _register  # (capo_rl/__init__.py chose the headless MuJoCo GL backend)

_register()
