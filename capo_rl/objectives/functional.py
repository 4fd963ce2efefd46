"""Shared policy-gradient machinery, as pure functions: flat parameters, returns, the score-function
gradient (paper eq. 4), the mean KL and Fisher-vector products (eq. 15).

Every loss in :mod:`capo_rl.objectives` builds on these; none of them holds state.

Batches are laid out ``[I, T]``: ``I`` trajectories of (at most) ``T`` steps, with a boolean
``mask`` marking the valid steps (TorchRL's ``split_trajectories`` layout).

Examples:
    >>> import torch
    >>> from capo_rl.objectives.functional import discounted_returns, reward_to_go
    >>> r = torch.tensor([[1.0, 1.0, 1.0]]); mask = torch.ones(1, 3, dtype=torch.bool)
    >>> discounted_returns(r, mask, gamma=0.5).tolist()
    [1.75]
    >>> reward_to_go(r, mask, gamma=0.5).tolist()
    [[1.75, 0.75, 0.25]]
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import distributions as dists

Params = Sequence[torch.Tensor]


def flat_params(params: Params) -> torch.Tensor:
    """Concatenate parameters into one detached vector.

    >>> flat_params([torch.ones(2, 2), torch.zeros(1)]).tolist()
    [1.0, 1.0, 1.0, 1.0, 0.0]
    """
    return torch.cat([p.detach().reshape(-1) for p in params])


@torch.no_grad()
def assign_flat_params(params: Params, vector: torch.Tensor) -> None:
    """Write a flat vector back into the parameters (in place), the inverse of :func:`flat_params`."""
    total = sum(p.numel() for p in params)
    if vector.numel() != total:
        raise ValueError(f"flat vector has {vector.numel()} entries, the parameters need {total}")
    offset = 0
    for p in params:
        p.copy_(vector[offset:offset + p.numel()].view_as(p))
        offset += p.numel()


def flat_grad(output: torch.Tensor, params: Params, create_graph: bool = False,
              retain_graph: bool | None = None) -> torch.Tensor:
    """Gradient of a scalar w.r.t. ``params`` as one flat vector (zeros for unused parameters)."""
    grads = torch.autograd.grad(output, list(params), create_graph=create_graph, retain_graph=retain_graph,
                                allow_unused=True)
    return torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1) for p, g in zip(params, grads, strict=True)])


def discounted_returns(reward: torch.Tensor, mask: torch.Tensor, gamma: float) -> torch.Tensor:
    """``Psi_i = sum_t gamma^t r_t`` per trajectory (paper eq. 3-4), shape ``[I]``."""
    discount = gamma ** torch.arange(reward.shape[-1], dtype=reward.dtype, device=reward.device)
    return (reward * mask * discount).sum(-1)


def reward_to_go(reward: torch.Tensor, mask: torch.Tensor, gamma: float) -> torch.Tensor:
    """``sum_{t' >= t} gamma^{t'} r_{t'}`` (discounted from the episode start), shape ``[I, T]``."""
    discount = gamma ** torch.arange(reward.shape[-1], dtype=reward.dtype, device=reward.device)
    weighted = reward * mask * discount
    return weighted.flip(-1).cumsum(-1).flip(-1)


def score_function_surrogate(log_prob: torch.Tensor, weights: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Scalar whose gradient is the score-function estimate (paper eq. 4).

    ``weights`` is ``[I]`` (one ``Psi_i`` per trajectory: the paper's estimator) or ``[I, T]``
    (reward-to-go or advantages); it is detached here.
    """
    w = weights.detach()
    if w.ndim == log_prob.ndim - 1:
        w = w.unsqueeze(-1)
    return (log_prob * mask * w).sum(-1).mean()


def _base(dist: dists.Distribution) -> dists.Distribution:
    """The untransformed distribution (KL is invariant under the bijection of a squashed policy)."""
    while isinstance(dist, dists.TransformedDistribution):
        dist = dist.base_dist
    return dist


def mean_kl(old: dists.Distribution, new: dists.Distribution, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean over valid states of ``KL(old || new)`` (paper eq. 13), analytic for (squashed) Gaussians."""
    kl = dists.kl_divergence(_base(old), _base(new))
    if mask is None:
        return kl.mean()
    return (kl * mask).sum() / mask.sum().clamp_min(1)


def fisher_vector_product(kl_fn: Callable[[], torch.Tensor], params: Params, vector: torch.Tensor,
                          damping: float = 0.0) -> torch.Tensor:
    """``F v + damping v`` with ``F`` the Hessian of the mean KL at the current parameters (eq. 15).

    ``kl_fn()`` must return ``mean_kl(old, new(theta))`` with ``old`` detached; at ``theta = theta_old``
    its Hessian is the Fisher information. One double backward, no ``d x d`` matrix.
    """
    kl = kl_fn()
    grad = flat_grad(kl, params, create_graph=True)
    return flat_grad(grad @ vector, params) + damping * vector
