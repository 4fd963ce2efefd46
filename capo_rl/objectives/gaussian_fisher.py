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

    ``V (F + eps I)^{-1} V^T`` of several vectors at once, without forming ``(F + eps I)^{-1} V^T``:

    >>> V = torch.randn(3, fisher.dim)
    >>> direct = torch.stack([fisher.solve(v) for v in V]).double() @ V.double().T
    >>> bool(torch.allclose(fisher.inverse_gram(V), direct, atol=1e-5))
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

GRAM_CHUNK = 8192
"""Columns per float32 block of :func:`gram64`. Measured (7 random vectors of the image policy's 1.06M entries, one
thread, 2026-12-24): one float32 product ``V V^T`` took 5.1 ms with a relative error of 3.8e-5 against float64,
blocks of 8192 summed in float64 5.5 ms and 3.8e-8 (131072: 1.9e-6), a float64 copy of ``V`` and its product 55 ms."""


def gram64(vectors: torch.Tensor) -> torch.Tensor:
    """``V V^T`` (``[k, k]``, float64) of the rows of ``vectors`` (``[k, d]``), from float32 products of
    :data:`GRAM_CHUNK` columns at a time summed in float64: near float64's accuracy without a float64 copy of ``V``.

    >>> v = torch.tensor([[1.0, 2.0, 2.0], [0.0, 3.0, 4.0]])
    >>> gram64(v).tolist()
    [[9.0, 14.0], [14.0, 25.0]]
    """
    out = torch.zeros(vectors.shape[0], vectors.shape[0], dtype=torch.float64, device=vectors.device)
    for start in range(0, vectors.shape[1], GRAM_CHUNK):
        block = vectors[:, start:start + GRAM_CHUNK]
        out += (block @ block.T).double()
    return out


def gaussian_parts(actor: nn.Module) -> tuple[nn.Module, torch.Tensor] | None:
    """The mean network and the state-independent ``log_std`` of a :class:`~capo_rl.modules.GaussianPolicy`-shaped
    actor (an unsquashed Gaussian whose network has ``mean`` and ``log_std``), or ``None`` for any other actor."""
    try:
        net = actor.module[0].module
        sampler = actor.module[-1]
    except (AttributeError, IndexError, TypeError):
        return None
    mean, log_std = getattr(net, "mean", None), getattr(net, "log_std", None)
    squashed = bool(getattr(sampler, "distribution_kwargs", None))
    if not isinstance(mean, nn.Module) or not isinstance(log_std, torch.Tensor) or squashed:
        return None
    return mean, log_std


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
        self.sigma = sigma.detach().clone()
        # row r = j * n + i (action dimension j, state i); A_l repeats the n inputs for every j
        self.deltas = {layer: torch.cat(rows[layer]) for layer in self.layers}  # [n k, out_l]
        self.acts = {layer: inputs[layer].reshape(n, -1).repeat(k, 1) for layer in self.layers}  # [n k, in_l]
        gram = torch.zeros(n * k, n * k, dtype=torch.float64)
        for layer in self.layers:
            d = self.deltas[layer].double()
            # the inputs' Gram from float32 blocks summed in float64 (gram64), not a float64 copy and product: with
            # the image layer's 16384 inputs this construction took 17 ms an update, now 11 ms (cProfile, the quick
            # preset's capo_fisher_setpoint at lumbar_2, 12 updates, one thread, 2026-12-25)
            inner = gram64(inputs[layer].reshape(n, -1)).repeat(k, k)
            gram += (d @ d.T) * (inner + (1.0 if layer.bias is not None else 0.0))
        gram.diagonal().add_(self.damping)
        self._cholesky = torch.linalg.cholesky(gram)

    @classmethod
    def of(cls, actor: nn.Module, obs: torch.Tensor, params: Sequence[torch.Tensor],
           damping: float) -> ExactGaussianFisher | None:
        """The exact operator for a :class:`~capo_rl.modules.GaussianPolicy`-shaped actor (a network with ``mean``
        and ``log_std``, parameters only in ``Linear`` layers, an unsquashed Gaussian), or ``None``."""
        parts = gaussian_parts(actor)
        if parts is None:
            return None
        mean, log_std = parts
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

    def solve(self, v: torch.Tensor, u: torch.Tensor | None = None) -> torch.Tensor:
        """``(F + damping I)^{-1} v`` (Woodbury on the mean's block, ``1 / (2 + damping)`` on ``log sigma``).

        ``u``: ``U v`` when the caller has it (e.g. ``u_rows(V) @ w`` for ``v = V^T w``), which saves its product."""
        pieces = self._split(v)
        u = self._u(pieces).double() if u is None else u.double()
        w = torch.cholesky_solve(u.unsqueeze(-1), self._cholesky).squeeze(-1).to(v)
        back = self._ut(w)
        out = [piece / (2.0 + self.damping) if b is None else (piece - b) / self.damping
               for piece, b in zip(pieces, back, strict=True)]
        return torch.cat([o.reshape(-1) for o in out])

    # ------------------------------------------------------------------ many vectors at once
    def u_rows(self, vectors: torch.Tensor) -> torch.Tensor:
        """``U V^T`` (``[n k, r]``, float64) for the rows of ``vectors`` (``[r, dim]``): the mean block's ``U v`` of each."""
        return torch.stack([self._u(self._split(v)) for v in vectors], dim=1).double()

    def inverse_gram(self, vectors: torch.Tensor, uv: torch.Tensor | None = None) -> torch.Tensor:
        """``V (F + damping I)^{-1} V^T`` (``[r, r]``, float64) for the rows of ``vectors``, from ``U V^T`` alone.

        Woodbury on the mean's block: ``(V_mu V_mu^T - (U V^T)^T (damping I + G)^{-1} U V^T) / damping``; on ``log
        sigma``: ``V_sigma V_sigma^T / (2 + damping)``. It costs one ``U v`` per row (:meth:`u_rows`, or ``uv`` when
        given) and :func:`gram64`, where ``F^-1 v`` for each row and their inner products cost twice the products
        and ``r`` vectors of ``dim`` entries more."""
        uv = self.u_rows(vectors) if uv is None else uv
        full = gram64(vectors)
        sigma = self._sigma_gram(vectors)
        mean = full - sigma - uv.T @ torch.cholesky_solve(uv, self._cholesky)
        return mean / self.damping + sigma / (2.0 + self.damping)

    def solved_gram(self, vectors: torch.Tensor, uv: torch.Tensor | None = None) -> torch.Tensor:
        """``V H^-1 F H^-1 V^T`` (``[r, r]``, float64) with ``H = F + damping I``: the undamped KL's quadratic form
        between the solved directions ``H^-1 v`` of the rows of ``vectors``, from ``U V^T`` alone.

        On the mean's block ``U H^-1 v = (damping I + G)^{-1} U v`` (Woodbury; ``G = U U^T``), so its part is the Gram
        of those small solves; ``log sigma`` adds ``2 V_sigma V_sigma^T / (2 + damping)^2``. ``uv``: ``U V^T`` when the
        caller has it (:meth:`u_rows`)."""
        uv = self.u_rows(vectors) if uv is None else uv.double()
        w = torch.cholesky_solve(uv, self._cholesky)
        return w.T @ w + 2.0 * self._sigma_gram(vectors) / (2.0 + self.damping) ** 2

    def _sigma_gram(self, vectors: torch.Tensor) -> torch.Tensor:
        """``V_sigma V_sigma^T`` (float64): the rows' inner products over ``log_std``'s columns alone (zero without it)."""
        out = torch.zeros(vectors.shape[0], vectors.shape[0], dtype=torch.float64)
        offset = 0
        for size, slot in zip(self.sizes, self.slots, strict=True):
            if slot is None:  # log_std's columns: a few numbers, in float64
                block = vectors[:, offset:offset + size].double()
                out += block @ block.T
            offset += size
        return out

    def quantile_rows(self, states: torch.Tensor, component: int, z: float,
                      out: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The gradients of ``mu_j(s_i) + z sigma_j`` (``j = component``) at the states ``i`` (indices into ``obs``) and
        their images under ``U``, from the factors already held: no pass through the network.

        The mean's part of a row is a row of the Jacobian ``J = sigma_j sqrt(n) U``: per layer the outer product of
        ``delta_l`` and ``a_l`` at that state; its ``log sigma_j`` entry is ``z sigma_j``. Its image ``U J_r^T`` is
        ``sigma_j sqrt(n)`` times the Gram column ``G[:, r] = L L_r^T - damping e_r`` (``L`` its Cholesky factor).
        These are the rows of :class:`~capo_rl.objectives.action_bound.ActionQuantileBound` on an unsquashed
        Gaussian, which autograd gave at 37 ms per update on the ultrasound image policy (5 rows, 2026-12-24, one
        thread). ``out``: a ``[len(states), dim]`` tensor to write the rows into (e.g. rows of a larger matrix).

        Returns:
            ``rows`` (``[len(states), dim]``, the parameters' dtype) and ``U rows^T`` (``[n k, len(states)]``, float64).
        """
        r = component * self.n + states
        scale = float(self.sigma[component]) * self.n ** 0.5
        dtype = self.params[0].dtype
        rows = torch.empty(r.numel(), self.dim, dtype=dtype) if out is None else out
        offset = 0
        for size, slot in zip(self.sizes, self.slots, strict=True):
            block = rows[:, offset:offset + size]
            if slot is None:  # d sigma_j / d log sigma_j = sigma_j
                block.zero_()
                block[:, component] = z * float(self.sigma[component])
            else:
                layer, kind = slot
                d = (self.deltas[layer][r] * scale).to(dtype)
                if kind == "bias":
                    block.copy_(d)
                else:  # each row's block is contiguous: the outer product goes straight into it
                    a = self.acts[layer][r].to(dtype)
                    for i in range(r.numel()):
                        torch.outer(d[i], a[i], out=rows[i, offset:offset + size].view(d.shape[1], a.shape[1]))
            offset += size
        gram = self._cholesky @ self._cholesky[r].T
        gram[r, torch.arange(r.numel())] -= self.damping
        return rows, gram * scale


class GaussianFisherProduct:
    """``v -> F v`` of a Gaussian policy's mean KL at the parameters it was built at, from one pass
    through the mean network: the product conjugate gradient needs on batches too large for the exact inverse.

    The Fisher's blocks are :class:`ExactGaussianFisher`'s (``J^T diag(1/sigma^2) J / n`` on the mean network,
    ``2 I`` on ``log sigma``). ``J v`` comes from the network's graph, built once: ``J^T u`` is a backward pass
    through it at a free ``u``, and that pass is linear in ``u``, so its own backward pass at ``v`` is ``J v``
    (the double-vjp identity); ``J^T (w J v)`` is a second backward pass through the first graph. A product so
    costs two backward passes, where the double backward of the KL (``fisher_vector_product``) rebuilds the
    network's forward and backward graph on every call: measured on the velocity tasks' 64x64 policy at 16000
    states (one thread, 2026-12-25), 27 ms against 79 ms per product. Any mean network qualifies (autograd makes
    the passes), not only an MLP. The network's parameters are copied at construction, so that the product
    stays the Fisher at ``theta_old`` while a caller moves the policy; the graph is made on the first product.

    Args:
        mean_net: the network ``obs -> mu``.
        log_std: the state-independent ``log sigma``.
        obs: the valid states, ``[n, *obs_shape]`` (each weighs ``1 / n``, as in the masked mean KL).
        params: the flat-vector layout: parameters of ``mean_net`` (each must reach ``mu``), or ``log_std``.

    Examples:
        >>> _ = torch.manual_seed(0)
        >>> net = nn.Sequential(nn.Linear(3, 5), nn.Tanh(), nn.Linear(5, 2))
        >>> log_std = nn.Parameter(torch.zeros(2))
        >>> params, obs = [log_std, *net.parameters()], torch.randn(7, 3)
        >>> product = GaussianFisherProduct(net, log_std, obs, params)
        >>> exact = ExactGaussianFisher(net, log_std, obs, params, damping=0.1)
        >>> v = torch.randn(product.dim)
        >>> bool(torch.allclose(product(v), exact.matvec(v) - 0.1 * v, atol=1e-5))
        True
    """

    def __init__(self, mean_net: nn.Module, log_std: torch.Tensor, obs: torch.Tensor, params: Sequence[torch.Tensor]):
        self.sizes = [p.numel() for p in params]
        self.shapes = [p.shape for p in params]
        self.dim = sum(self.sizes)
        names = {id(p): name for name, p in mean_net.named_parameters()}
        self.slots: list[str | None] = []  # per parameter: its name in mean_net, or None for log_std
        for p in params:
            if p is log_std:
                self.slots.append(None)
            elif id(p) in names:
                self.slots.append(names[id(p)])
            else:
                raise ValueError(f"parameter of shape {tuple(p.shape)} is neither the mean network's nor log_std")
        self._frozen = {name: p.detach().clone().requires_grad_(True) for name, p in mean_net.named_parameters()}
        self._inputs = [self._frozen[name] for name in self.slots if name is not None]
        self._net, self._obs, self._sigma = mean_net, obs, log_std.detach().exp().clone()
        self._graph: tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, ...], torch.Tensor] | None = None

    def _built(self) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, ...], torch.Tensor]:
        """``mu``, the free ``u``, ``J^T u`` (with its graph) and the weights ``1 / (n sigma^2)``, made on first use
        from the copied parameters."""
        if self._graph is None:
            with torch.enable_grad():
                mu = torch.func.functional_call(self._net, self._frozen, (self._obs,))
                u = torch.zeros_like(mu, requires_grad=True)
                jt_u = torch.autograd.grad(mu, self._inputs, u, create_graph=True)
            weights = (self._sigma.to(mu) ** -2 / max(mu.shape[0], 1)).expand_as(mu)
            self._graph = mu, u, jt_u, weights
        return self._graph

    @classmethod
    def of(cls, actor: nn.Module, obs: torch.Tensor, params: Sequence[torch.Tensor]) -> GaussianFisherProduct | None:
        """The product for a :class:`~capo_rl.modules.GaussianPolicy`-shaped actor (:func:`gaussian_parts`) whose
        ``params`` all belong to it, or ``None`` (then the KL's double backward applies)."""
        parts = gaussian_parts(actor)
        if parts is None or obs.shape[0] == 0:
            return None
        mean, log_std = parts
        owned = {id(p) for p in mean.parameters()} | {id(log_std)}
        if any(id(p) not in owned for p in params):
            return None
        return cls(mean, log_std, obs, params)

    def _pieces(self, v: torch.Tensor) -> list[torch.Tensor]:
        """The flat vector ``v`` cut into the parameters' shapes, in ``params``' order."""
        return [part.reshape(shape) for part, shape in zip(v.split(self.sizes), self.shapes, strict=True)]

    def quadratic_form(self, v: torch.Tensor) -> float:
        """``v^T F v`` by one forward-mode pass (``J v`` as the tangent of ``mu``), without the product's graph: what
        a step length needs (CAPO's ``g^T F g``), at about a third of a product's cost on the image policy.

        >>> _ = torch.manual_seed(0)
        >>> net = nn.Sequential(nn.Linear(3, 5), nn.Tanh(), nn.Linear(5, 2))
        >>> log_std = nn.Parameter(torch.zeros(2))
        >>> product = GaussianFisherProduct(net, log_std, torch.randn(7, 3), [log_std, *net.parameters()])
        >>> v = torch.randn(product.dim)
        >>> abs(product.quadratic_form(v) - float(v @ product(v))) < 1e-5
        True
        """
        pieces = self._pieces(v)
        total = sum(2.0 * float(piece.double().square().sum()) for piece, slot in zip(pieces, self.slots, strict=True)
                    if slot is None)
        tangents = {slot: piece for piece, slot in zip(pieces, self.slots, strict=True) if slot is not None}
        if tangents:
            frozen = {name: p.detach() for name, p in self._frozen.items()}
            primals = {name: frozen[name] for name in tangents}
            rest = {name: p for name, p in frozen.items() if name not in tangents}

            def mean(chosen):
                return torch.func.functional_call(self._net, {**rest, **chosen}, (self._obs,))

            with torch.no_grad():
                mu, jv = torch.func.jvp(mean, (primals,), (tangents,))
            weights = self._sigma.to(mu) ** -2 / max(mu.shape[0], 1)
            total += float((jv.double().square() * weights.double()).sum())
        return total

    def __call__(self, v: torch.Tensor) -> torch.Tensor:
        """``F v``."""
        pieces = self._pieces(v)
        mean_pieces = [piece for piece, slot in zip(pieces, self.slots, strict=True) if slot is not None]
        out = [2.0 * piece for piece in pieces]  # log sigma's block; the mean's entries are replaced below
        if mean_pieces:
            mu, u, jt_u, weights = self._built()
            jv = torch.autograd.grad(jt_u, u, mean_pieces, retain_graph=True)[0]
            back = iter(torch.autograd.grad(mu, self._inputs, jv * weights, retain_graph=True))
            out = [next(back) if slot is not None else piece for piece, slot in zip(out, self.slots, strict=True)]
        return torch.cat([o.reshape(-1) for o in out])
