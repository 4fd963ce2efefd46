"""capo-rl: constraint-aware policy optimization (CAPO) and safe-RL baselines on TorchRL.

The paper's notation *minimizes* an image cost ``c = 1 - P_c`` subject to constraint
costs ``C_i <= d_i``; this package follows TorchRL and Safety-Gymnasium instead: the
tensordict key ``("next", "reward")`` carries the image quality ``P_c`` (to maximize)
and ``("next", "cost")`` the constraint cost (to keep below ``cost_limit``).
"""

import os as _os

# MuJoCo picks its OpenGL backend on first import (torchrl imports it too): headless EGL unless the
# user chose (MUJOCO_GL=osmesa or glfw); see scripts/install_render_deps.sh.
_os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
