"""How much of a batch's cost-gradient estimate is signal, measured by splitting the batch in two halves.

CPO and CAPO predict the next policy's cost with the linear model ``J_C + p^T D`` and choose ``D`` from the same
``p`` (along ``F^-1 p``). With ``p`` estimated from a few episodes, ``p_hat = p + noise``, the predicted change
along its own direction is inflated by the noise: ``E[p_hat^T F^-1 p_hat] = p^T F^-1 p + tr(F^-1 Cov(p_hat))``,
while the step changes the cost by ``p^T F^-1 p_hat``, whose mean is the first term alone. Two halves of the
batch's trajectories give independent estimates ``a`` and ``b`` of ``p``, so their cross term ``b^T F^-1 a`` is an
unbiased estimate of that signal; its share of ``p_hat^T F^-1 p_hat`` is the *signal fraction*

    kappa = b^T F^-1 a / (p_hat^T F^-1 p_hat)

(1: noise-free; about 0: the estimate is noise). Scaling ``p_hat`` by ``kappa`` makes the linear model's predicted
change along the step unbiased (the shrinkage of a noisy regression slope by its reliability, Spearman 1904; the
split-half reliability, Spearman 1910 and Brown 1910). The trainer pools the two terms over the last updates
(:mod:`capo_rl.algos.cost_signal`) and the losses scale their constraint rows by the pooled fraction
(``cost_signal_window``).

Examples:
    >>> import torch
    >>> v = torch.tensor([1.0, 2.0, 0.5])
    >>> signal_fraction(v, v, v, lambda x: x)  # identical halves: all signal
    1.0
    >>> round(signal_fraction(torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0]), torch.tensor([0.5, 0.5]),
    ...                       lambda x: x), 6)  # orthogonal halves: no shared direction
    0.0
    >>> cross, total = split_half_terms(torch.tensor([[0.5, 0.5]]), torch.tensor([[1.0, 0.0]]),
    ...                                 torch.tensor([[0.0, 1.0]]), lambda x: 2 * x)  # F = I / 2
    >>> cross.tolist(), total.tolist()
    ([0.0], [1.0])
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase

from capo_rl.objectives.base import PolicyGradientLoss, detached_gaussian
from capo_rl.optim import conjugate_gradient

MIN_TRAJECTORIES = 2
"""A batch needs at least two trajectories to be split in halves."""
CROSS_KEY = "cost_signal_cross"
"""The losses' diagnostic (one value per constraint): the halves' cross term ``b^T F^-1 a``."""
TOTAL_KEY = "cost_signal_total"
"""The losses' diagnostic (one value per constraint): the whole batch's ``p_hat^T F^-1 p_hat``."""

Inverse = Callable[[torch.Tensor], torch.Tensor]
"""``v -> F^-1 v`` (a solve with the damped Fisher)."""


def signal_fraction(half_a: torch.Tensor, half_b: torch.Tensor, whole: torch.Tensor, inverse: Inverse) -> float:
    """``half_b^T F^-1 half_a / (whole^T F^-1 whole)``: the share of the whole batch's ``whole^T F^-1 whole`` that
    the two independent halves agree on (NaN when ``whole`` is zero)."""
    denominator = float(whole @ inverse(whole))
    return float(half_b @ inverse(half_a)) / denominator if denominator > 0 else float("nan")


def split_half_terms(whole: torch.Tensor, half_a: torch.Tensor, half_b: torch.Tensor,
                     inverse: Inverse) -> tuple[torch.Tensor, torch.Tensor]:
    """Per row ``i`` (one constraint each): the cross term ``half_b_i^T F^-1 half_a_i`` and the total
    ``whole_i^T F^-1 whole_i``, two float64 vectors (their ratio is :func:`signal_fraction`)."""
    if not whole.shape == half_a.shape == half_b.shape or whole.dim() != 2:
        raise ValueError(f"whole, half_a and half_b must be [m, n] of one shape, got {tuple(whole.shape)}, "
                         f"{tuple(half_a.shape)} and {tuple(half_b.shape)}")
    cross = torch.stack([(b.double() @ inverse(a).double()) for a, b in zip(half_a, half_b, strict=True)])
    total = torch.stack([(w.double() @ inverse(w).double()) for w in whole])
    return cross, total


def fisher_inverse(loss: PolicyGradientLoss, td: TensorDictBase, dist: torch.distributions.Distribution,
                   mask: torch.Tensor, damping: float, cg_iters: int) -> Inverse:
    """``v -> (F + damping I)^-1 v`` at the batch's policy ``dist``, by ``cg_iters`` conjugate-gradient steps on
    Fisher-vector products (the solve TRPO, CPO and CAPO's Fisher metric make)."""
    fisher = loss.fisher_product(td, mask, detached_gaussian(dist))

    def fvp(x: torch.Tensor) -> torch.Tensor:
        return fisher(x) + damping * x

    return lambda v: conjugate_gradient(fvp, v, max_iter=cg_iters).x


def cost_signal_terms(loss: PolicyGradientLoss, td: TensorDictBase, P: torch.Tensor, inverse: Inverse,
                      cost_value: torch.Tensor | Sequence[float] | None = None) -> dict[str, torch.Tensor]:
    """The split-half terms of the batch's cost rows ``P`` (``td`` laid out ``[I, T]``, before the critics are
    fitted: the halves' gradients use the critics ``P`` was estimated with): :data:`CROSS_KEY` and
    :data:`TOTAL_KEY`, one value per row; NaN where the batch has fewer than :data:`MIN_TRAJECTORIES` rows."""
    rows = td.batch_size[0]
    if rows < MIN_TRAJECTORIES:
        nan = torch.full((P.shape[0],), float("nan"), dtype=torch.float64)
        return {CROSS_KEY: nan, TOTAL_KEY: nan.clone()}
    half_a, half_b = (loss._gradients(part, cost_value)[1] for part in (td[: rows // 2], td[rows // 2:]))
    cross, total = split_half_terms(P, half_a, half_b, inverse)
    return {CROSS_KEY: cross, TOTAL_KEY: total}
