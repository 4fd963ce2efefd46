"""Policy and value networks as TensorDict modules.

Examples:
    >>> import torch
    >>> from capo_rl.modules import GaussianPolicy
    >>> round(GaussianPolicy(obs_dim=3, action_dim=1, hidden=(8,), init_mean=0.5).mean_of(torch.zeros(1, 3)).item(), 6)
    0.5
"""

from capo_rl.modules.normalization import RunningNorm
from capo_rl.modules.policies import ACTIVATIONS, MEAN_INITS, GaussianPolicy, ValueNetwork, mlp

__all__ = ["ACTIVATIONS", "MEAN_INITS", "GaussianPolicy", "RunningNorm", "ValueNetwork", "mlp"]
