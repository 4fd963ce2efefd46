"""The exact Fisher of a Gaussian policy's mean KL and its exact inverse, without forming either.

For a policy ``N(mu_theta(s), diag(sigma^2))`` with a state-independent ``log sigma``, the Hessian of the mean KL
``(1/n) sum_i KL(pi_old(.|s_i) || pi_theta(.|s_i))`` at ``theta_old`` (the Fisher information, paper eq. 15) is
block diagonal (Schulman et al. 2015, App. C; the KL of two Gaussians, e.g. Bishop 2006, eq. 2.155):

* on the mean network's parameters, ``F_mu = (1/n) sum_i J_i^T diag(1/sigma^2) J_i = U^T U`` with
  ``J_i = d mu(s_i) / d theta`` and ``U`` the ``n k`` rows ``J_ij / (sigma_j sqrt(n))``;
* on ``log sigma``, ``2 I`` (the KL's second derivative in ``log sigma_j`` at the old policy is 2 in every state);
* zero between them (the mean does not depend on ``log sigma``).

With damping ``eps``, Woodbury's identity gives the inverse exactly from the ``n k x n k`` Gram matrix ``G = U U^T``:
``(eps I + U^T U)^{-1} v = (v - U^T (eps I + G)^{-1} U v) / eps``. When every parameter of the mean network
belongs to an ``nn.Linear`` applied once per sample (an MLP; the other modules parameter-free: activations, a
flatten, an observation normalizer), a row of ``U`` is, layer by layer, the outer product of the layer's
backpropagated signal ``delta_l`` and its input ``a_l``, so that ``G = sum_l (Delta_l Delta_l^T) o (A_l A_l^T + 1)``
(Goodfellow 2015, "Efficient per-example gradient computations") and ``U v``, ``U^T u`` are a few matrix
products: no ``n x d`` Jacobian and no conjugate-gradient iterations. :class:`ExactGaussianFisher` does this;
:meth:`ExactGaussianFisher.of` returns ``None`` for a policy it does not cover (then conjugate gradient on
Fisher-vector products applies).

Examples:
    >>> _ = torch.manual_seed(0)
    >>> net = nn.Sequential(nn.Linear(3, 5), nn.Tanh(), nn.Linear(5, 2))
    >>> log_std = nn.Parameter(torch.zeros(2))
    >>> fisher = ExactGaussianFisher(net, log_std, torch.randn(7, 3), [*net.parameters(), log_std], damping=0.1)
    >>> v = torch.randn(fisher.dim)
    >>> bool(torch.allclose(fisher.matvec(fisher.solve(v)), v, atol=1e-4))
    True
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

MAX_GRAM_ROWS = 4096
"""The largest ``n k`` (valid states times action dimensions) solved exactly: the Gram matrix is ``(n k)^2``
numbers (4096: 128 MB in float64) and its Cholesky factorization ``(n k)^3 / 3`` operations. Larger batches
(the velocity tasks' 10000 states x 6 actions) are left to conjugate gradient, which costs less there."""


class ExactGaussianFisher:
    """``F + damping I`` of a Gaussian policy's mean KL at the current parameters, and its inverse, exactly.

    Args:
        mean_net: the network ``obs -> mu`` (parameters only in ``nn.Linear`` layers, each used once per sample).
        log_std: the state-independent ``log sigma`` (its current value is the old policy's).
        obs: the valid states, ``[n, *obs_shape]``.
        params: the flat-vector layout: the parameters in order (each a ``Linear``'s weight or bias in
            ``mean_net``, or ``log_std``); ``log_std`` may be absent (a fixed standard deviation).
        damping: ``eps``, added to every eigenvalue (TRPO's damping).
    """

    def __init__(self, mean_net: nn.Module, log_std: torch.Tensor, obs: torch.Tensor, params: Sequence[torch.Tensor],
                 damping: float):
        if not damping > 0:
            raise ValueError(f"damping={damping!r} must be > 0 for the exact inverse")
        self.damping = float(damping)
        self.params = list(params)
        self.sizes = [p.numel() for p in self.params]
        self.dim = sum(self.sizes)
        owner = {}
        for layer in (m for m in mean_net.modules() if isinstance(m, nn.Linear)):
            owner[id(layer.weight)] = (layer, "weight")
            if layer.bias is not None:
                owner[id(layer.bias)] = (layer, "bias")
        self.slots = []  # per parameter: (layer, "weight" | "bias") or None for log_std
        for p in self.params:
            if p is log_std:
                self.slots.append(None)
            elif id(p) in owner:
                self.slots.append(owner[id(p)])
            else:
                raise ValueError(f"parameter of shape {tuple(p.shape)} is neither a Linear layer's of the mean nor log_std")
        self.layers = [m for m in mean_net.modules() if isinstance(m, nn.Linear)]
        inputs: dict[nn.Linear, torch.Tensor] = {}
        outputs: dict[nn.Linear, torch.Tensor] = {}

        def record(layer, args, out):
            inputs[layer] = args[0].detach()
            out.retain_grad()
            outputs[layer] = out

        hooks = [layer.register_forward_hook(record) for layer in self.layers]
        try:
            with torch.enable_grad():
                mu = mean_net(obs)
                n, k = mu.shape
                sigma = log_std.detach().exp().to(mu)
                rows: dict[nn.Linear, list[torch.Tensor]] = {layer: [] for layer in self.layers}
                for j in range(k):  # delta_l for the output mu_j, one backward pass each
                    for out in outputs.values():
                        out.grad = None
                    mu[:, j].sum().backward(retain_graph=j < k - 1, inputs=list(outputs.values()))
                    scale = 1.0 / (float(sigma[j]) * n ** 0.5)
                    for layer, out in outputs.items():
                        rows[layer].append(out.grad.detach().reshape(n, -1) * scale)
        finally:
            for hook in hooks:
                hook.remove()
        self.n, self.k = n, k
        # row r = j * n + i (action dimension j, state i); A_l repeats the n inputs for every j
        self.deltas = {layer: torch.cat(rows[layer]) for layer in self.layers}  # [n k, out_l]
        self.acts = {layer: inputs[layer].reshape(n, -1).repeat(k, 1) for layer in self.layers}  # [n k, in_l]
        gram = torch.zeros(n * k, n * k, dtype=torch.float64)
        for layer in self.layers:
            d, a = self.deltas[layer].double(), self.acts[layer].double()
            gram += (d @ d.T) * (a @ a.T + (1.0 if layer.bias is not None else 0.0))
        gram.diagonal().add_(self.damping)
        self._cholesky = torch.linalg.cholesky(gram)

    @classmethod
    def of(cls, actor: nn.Module, obs: torch.Tensor, params: Sequence[torch.Tensor],
           damping: float) -> ExactGaussianFisher | None:
        """The exact operator for a :class:`~capo_rl.modules.GaussianPolicy`-shaped actor (a network with ``mean``
        and ``log_std``, parameters only in ``Linear`` layers, an unsquashed Gaussian), or ``None``."""
        try:
            net = actor.module[0].module
            sampler = actor.module[-1]
        except (AttributeError, IndexError, TypeError):
            return None
        mean, log_std = getattr(net, "mean", None), getattr(net, "log_std", None)
        squashed = bool(getattr(sampler, "distribution_kwargs", None))
        if not isinstance(mean, nn.Module) or not isinstance(log_std, torch.Tensor) or squashed:
            return None
        linear_params = {id(p) for m in mean.modules() if isinstance(m, nn.Linear) for p in m.parameters(recurse=False)}
        if any(id(p) not in linear_params for p in mean.parameters()) or damping <= 0:
            return None
        if obs.shape[0] * log_std.numel() > MAX_GRAM_ROWS or obs.shape[0] == 0:
            return None
        return cls(mean, log_std, obs, params, damping)

    # ------------------------------------------------------------------ the mean block's U v and U^T u
    def _split(self, v: torch.Tensor) -> list[torch.Tensor]:
        return [part.reshape(p.shape) for part, p in zip(v.split(self.sizes), self.params, strict=True)]

    def _u(self, pieces: list[torch.Tensor]) -> torch.Tensor:
        """``U v`` over the mean's parameters: one number per row (state, action dimension)."""
        out = torch.zeros(self.n * self.k, dtype=pieces[0].dtype)
        for piece, slot in zip(pieces, self.slots, strict=True):
            if slot is None:
                continue
            layer, kind = slot
            d, a = self.deltas[layer].to(piece), self.acts[layer].to(piece)
            out += ((a @ piece.T) * d).sum(-1) if kind == "weight" else d @ piece
        return out

    def _ut(self, u: torch.Tensor) -> list[torch.Tensor | None]:
        """``U^T u`` as per-parameter pieces (``None`` at ``log_std``)."""
        pieces: list[torch.Tensor | None] = []
        for slot in self.slots:
            if slot is None:
                pieces.append(None)
                continue
            layer, kind = slot
            d, a = self.deltas[layer].to(u), self.acts[layer].to(u)
            weighted = d * u.unsqueeze(-1)
            pieces.append(weighted.T @ a if kind == "weight" else weighted.sum(0))
        return pieces

    # ------------------------------------------------------------------ the operator
    def matvec(self, v: torch.Tensor) -> torch.Tensor:
        """``(F + damping I) v``."""
        pieces = self._split(v)
        back = self._ut(self._u(pieces))
        out = [2.0 * piece if b is None else b for piece, b in zip(pieces, back, strict=True)]
        return torch.cat([o.reshape(-1) for o in out]) + self.damping * v

    def solve(self, v: torch.Tensor) -> torch.Tensor:
        """``(F + damping I)^{-1} v`` (Woodbury on the mean's block, ``1 / (2 + damping)`` on ``log sigma``)."""
        pieces = self._split(v)
        u = self._u(pieces).double()
        w = torch.cholesky_solve(u.unsqueeze(-1), self._cholesky).squeeze(-1).to(v)
        back = self._ut(w)
        out = [piece / (2.0 + self.damping) if b is None else (piece - b) / self.damping
               for piece, b in zip(pieces, back, strict=True)]
        return torch.cat([o.reshape(-1) for o in out])
