"""Gaussian policies as TorchRL probabilistic actors.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from capo_rl.modules import GaussianPolicy
    >>> pi = GaussianPolicy(obs_dim=3, action_dim=1, hidden=(16, 16), init_mean=0.5, init_std=0.2)
    >>> td = pi(TensorDict({"observation": torch.zeros(4, 3)}, batch_size=[4]))
    >>> td["action"].shape, round(pi.mean_of(torch.zeros(1, 3)).item(), 6)  # constant initial policy
    (torch.Size([4, 1]), 0.5)

    Squashed into action bounds (e.g. a force set-point in [0, 20] N):

    >>> sq = GaussianPolicy(obs_dim=3, action_dim=1, hidden=(), init_std=3.0, action_bounds=(0.0, 20.0))
    >>> a = sq(TensorDict({"observation": torch.zeros(1000, 3)}, batch_size=[1000]))["action"]
    >>> bool(((a >= 0) & (a <= 20)).all())
    True

    On images (a batch of 1 x 8 x 8 frames), flattened into the MLP:

    >>> img = GaussianPolicy(obs_dim=(1, 8, 8), action_dim=1, hidden=(32,), init_mean=0.5)
    >>> img(TensorDict({"observation": torch.rand(5, 2, 1, 8, 8)}, batch_size=[5, 2]))["action"].shape
    torch.Size([5, 2, 1])
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict.nn import InteractionType, TensorDictModule
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal


class _MeanStd(nn.Module):
    """An MLP mean (ReLU hidden layers) and a state-independent log standard deviation."""

    def __init__(self, obs_shape: tuple[int, ...], action_dim: int, hidden: Sequence[int], init_mean: float,
                 init_std: float, learn_std: bool):
        super().__init__()
        # an image (e.g. the 1 x H x W B-mode frame) is flattened: the paper's policy is an MLP on it
        layers: list[nn.Module] = [nn.Flatten(start_dim=-len(obs_shape))] if len(obs_shape) > 1 else []
        width = math.prod(obs_shape)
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
        obs_dim: observation size, or its shape (e.g. ``(1, 128, 128)`` for an image, flattened
            into the MLP as in the paper's five-layer ReLU MLP on the ultrasound image).
        action_dim: action size.
        hidden: hidden-layer widths (the paper's five-layer ReLU MLP: four hidden layers).
        init_mean: constant initial mean (zero last-layer weights).
        init_std: initial standard deviation.
        learn_std: whether ``log sigma`` is trained.
        obs_key: observation key.
        action_bounds: ``(low, high)`` to squash actions into them with a tanh (TorchRL's
            ``TanhNormal``); ``mu`` and ``sigma`` then live before the squashing. ``None``: unsquashed.
    """

    def __init__(self, obs_dim: int | Sequence[int], action_dim: int, hidden: Sequence[int] = (64, 64, 64, 64),
                 init_mean: float = 0.0, init_std: float = 1.0, learn_std: bool = True,
                 obs_key: str = "observation", action_bounds: tuple[float, float] | None = None):
        obs_shape = (int(obs_dim),) if isinstance(obs_dim, int) else tuple(int(n) for n in obs_dim)
        if not obs_shape or min(obs_shape) < 1 or action_dim < 1:
            raise ValueError(f"obs_dim={obs_dim} and action_dim={action_dim} must be >= 1 (obs_dim may be a shape)")
        if not init_std > 0:
            raise ValueError(f"init_std={init_std!r} must be > 0")
        net = TensorDictModule(_MeanStd(obs_shape, action_dim, hidden, init_mean, init_std, learn_std),
                               in_keys=[obs_key], out_keys=["loc", "scale"])
        if action_bounds is None:
            dist_class, dist_kwargs = IndependentNormal, {}
        else:
            low, high = (float(v) for v in action_bounds)
            if not low < high:
                raise ValueError(f"action_bounds={action_bounds!r} must be (low, high) with low < high")
            dist_class, dist_kwargs = TanhNormal, {"low": low, "high": high}
        super().__init__(net, in_keys=["loc", "scale"], out_keys=["action"], distribution_class=dist_class,
                         distribution_kwargs=dist_kwargs, return_log_prob=True,
                         default_interaction_type=InteractionType.RANDOM)

    @torch.no_grad()
    def mean_of(self, obs: torch.Tensor) -> torch.Tensor:
        """The policy mean ``mu(s)`` for a batch of observations."""
        return self.module[0].module.mean(obs)
