"""Gaussian policies as TorchRL probabilistic actors.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from capo_rl.objectives import GaussianPolicy
    >>> pi = GaussianPolicy(obs_dim=3, action_dim=1, hidden=(16, 16), init_mean=0.5, init_std=0.2)
    >>> td = pi(TensorDict({"observation": torch.zeros(4, 3)}, batch_size=[4]))
    >>> td["action"].shape, round(pi.mean_of(torch.zeros(1, 3)).item(), 6)  # constant initial policy
    (torch.Size([4, 1]), 0.5)
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict.nn import InteractionType, TensorDictModule
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor


class _MeanStd(nn.Module):
    """An MLP mean (ReLU hidden layers) and a state-independent log standard deviation."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: Sequence[int], init_mean: float, init_std: float,
                 learn_std: bool):
        super().__init__()
        layers: list[nn.Module] = []
        width = obs_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        head = nn.Linear(width, action_dim)
        nn.init.zeros_(head.weight)  # the initial policy is the constant init_mean (paper: 0.5 N)
        nn.init.constant_(head.bias, init_mean)
        self.mean = nn.Sequential(*layers, head)
        log_std = torch.full((action_dim,), math.log(init_std))
        self.log_std = nn.Parameter(log_std, requires_grad=learn_std)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc = self.mean(obs)
        return loc, self.log_std.exp().expand_as(loc)


class GaussianPolicy(ProbabilisticActor):
    """``a ~ N(mu(s), diag(sigma^2))`` with an MLP ``mu`` and a learnable (or fixed) ``log sigma``.

    Args:
        obs_dim: observation size (flattened).
        action_dim: action size.
        hidden: hidden-layer widths (the paper's five-layer ReLU MLP: four hidden layers).
        init_mean: constant initial mean (zero last-layer weights).
        init_std: initial standard deviation.
        learn_std: whether ``log sigma`` is trained.
        obs_key: observation key.
    """

    def __init__(self, obs_dim: int, action_dim: int, hidden: Sequence[int] = (64, 64, 64, 64),
                 init_mean: float = 0.0, init_std: float = 1.0, learn_std: bool = True,
                 obs_key: str = "observation"):
        if obs_dim < 1 or action_dim < 1:
            raise ValueError(f"obs_dim={obs_dim} and action_dim={action_dim} must be >= 1")
        if not init_std > 0:
            raise ValueError(f"init_std={init_std!r} must be > 0")
        net = TensorDictModule(_MeanStd(obs_dim, action_dim, hidden, init_mean, init_std, learn_std),
                               in_keys=[obs_key], out_keys=["loc", "scale"])
        super().__init__(net, in_keys=["loc", "scale"], out_keys=["action"], distribution_class=IndependentNormal,
                         return_log_prob=True, default_interaction_type=InteractionType.RANDOM)

    @torch.no_grad()
    def mean_of(self, obs: torch.Tensor) -> torch.Tensor:
        """The policy mean ``mu(s)`` for a batch of observations."""
        return self.module[0].module.mean(obs)
