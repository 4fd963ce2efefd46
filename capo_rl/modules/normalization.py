"""Running observation normalization inside the networks (the policy and its critics share one normalizer).

Why in the networks and not in the env: a saved policy then carries its normalization (deploying it needs
nothing else), the statistics are saved with the loss's ``state_dict``, and the env pays no per-step
transform (measured: a TorchRL normalization transform cut HalfCheetah collection from about 1000 to
about 320 steps/s on this 2-core machine).

Examples:
    >>> import torch
    >>> norm = RunningNorm((2,))
    >>> norm.update(torch.tensor([[1.0, 10.0], [3.0, 30.0]]))
    >>> norm.mean.tolist(), norm(torch.tensor([[3.0, 30.0]])).tolist()
    ([2.0, 20.0], [[1.0, 1.0]])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

NORM_EPS = 1e-8
"""Added to the standard deviation before dividing (OmniSafe's ``Normalizer``: 1e-8)."""
NORM_CLIP = 10.0
"""Normalized observations are clipped to ``+-NORM_CLIP`` (guards the networks against rare outliers;
OmniSafe clips at 1e6, i.e. effectively not)."""


class RunningNorm(nn.Module):
    """``(x - mean) / (std + eps)``, clipped, with the exact mean and standard deviation of every update so far.

    :meth:`update` merges a batch into count, mean and the sum of squared deviations (Chan et al.'s
    parallel formula, float64); ``forward`` never changes them, so the log-probabilities the losses
    recompute equal the ones the policy sampled with. Before two observations the normalizer is the identity.
    """

    def __init__(self, shape: Sequence[int], eps: float = NORM_EPS, clip: float = NORM_CLIP):
        super().__init__()
        self.shape = tuple(int(n) for n in shape)
        self.eps, self.clip = eps, clip
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(self.shape, dtype=torch.float64))
        self.register_buffer("m2", torch.zeros(self.shape, dtype=torch.float64))

    @property
    def std(self) -> torch.Tensor:
        """The running (population) standard deviation; ones before two observations."""
        if self.count < 2:
            return torch.ones_like(self.mean)
        return (self.m2 / self.count).sqrt()

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Merge the observations ``x`` (any leading dimensions, trailing :attr:`shape`) into the statistics."""
        if tuple(x.shape[x.ndim - len(self.shape):]) != self.shape:
            raise ValueError(f"observations of shape {tuple(x.shape)} do not end in the normalizer's {self.shape}")
        x = x.detach().reshape(-1, *self.shape).double()
        n = x.shape[0]
        if n == 0:
            return
        batch_mean = x.mean(0)
        delta = batch_mean - self.mean
        total = self.count + n
        self.mean += delta * n / total
        self.m2 += ((x - batch_mean) ** 2).sum(0) + delta ** 2 * self.count * n / total
        self.count.fill_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.count < 2:
            return x
        mean, std = self.mean.to(x.dtype), self.std.to(x.dtype)
        return ((x - mean) / (std + self.eps)).clamp(-self.clip, self.clip)
