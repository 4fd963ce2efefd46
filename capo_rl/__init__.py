"""capo-rl: constraint-aware policy optimization (CAPO) and safe-RL baselines on TorchRL.

The paper's notation *minimizes* an image cost ``c = 1 - P_c`` subject to constraint
costs ``C_i <= d_i``; this package follows TorchRL and Safety-Gymnasium instead: the
tensordict key ``("next", "reward")`` carries the image quality ``P_c`` (to maximize)
and ``("next", "cost")`` the constraint cost (to keep below ``cost_limit``).
"""

__version__ = "0.1.0"
