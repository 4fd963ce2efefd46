"""The critics' minibatch fit, all critics in one pass: stacked weights, the MLP's own backward pass, one Adam step.

:meth:`~capo_rl.objectives.base.PolicyGradientLoss.fit_values` fits the reward critic and the cost critic with
``value_epochs`` epochs of Adam on minibatches of ``value_minibatch`` steps (OmniSafe's 10 epochs of 128: 790
minibatch steps per 10000-step batch). At 128 rows a 64x64 network's arithmetic is a few microseconds; what a step
costs is the number of operations: two networks through autograd and a per-tensor Adam took 1.03 ms a step
(forward 0.32, backward 0.35, Adam 0.35 ms; one thread, 2026-12-25). :class:`StackedCriticFit` runs the ``K``
critics as one network of stacked weights (``[K, out, in]``, one ``baddbmm`` per layer for all of them), writes
the gradients of the MLP's closed-form backward pass into one flat buffer and takes Adam's step on that buffer
with ``torch.optim.Adam``'s own operations and state, which it reads from and writes back to the optimizer:
checkpoints, resumes and a later fall back to the generic loop see the same optimizer.

A critic qualifies when it is an ``nn.Sequential`` of parameter-free modules (an observation normalizer, a
flatten), then ``Linear`` layers with ``Tanh`` or ``ReLU`` between them (:func:`~capo_rl.modules.policies.mlp`,
what :class:`~capo_rl.modules.ValueNetwork` builds), and the critics share their hidden widths and activations;
their output widths may differ (a cost critic with one column per constraint: the narrower ones are padded with
weights that receive no gradient). The optimizer must be a plain ``torch.optim.Adam`` over exactly the critics'
parameters (no weight decay, AMSGrad or maximization). Anything else keeps the generic loop.

The numbers are the generic loop's up to float rounding (a ``bmm`` sums in another order than autograd's ``mm``):
the tests check one fit against the loop, the Adam state against ``torch.optim.Adam``'s, and the gradient against
autograd.

Examples:
    >>> import torch
    >>> from capo_rl.modules import ValueNetwork
    >>> _ = torch.manual_seed(0)
    >>> critics = [ValueNetwork(3).module, ValueNetwork(3, out_dim=2).module]
    >>> optimizer = torch.optim.Adam([p for c in critics for p in c.parameters()], lr=1e-3)
    >>> fit = StackedCriticFit.of(critics, optimizer)
    >>> x, targets = torch.randn(256, 3), [torch.ones(256, 1), torch.zeros(256, 2)]
    >>> def error():
    ...     with torch.no_grad():
    ...         return float((critics[0](x) - 1).pow(2).mean())
    >>> before = error()
    >>> fit.fit([x, x], targets, epochs=20, minibatch=64)
    True
    >>> error() < 0.1 * before
    True
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

ACTIVATIONS = (nn.Tanh, nn.ReLU)
"""The hidden activations whose derivative the backward pass knows (those of :func:`~capo_rl.modules.policies.mlp`)."""


def _mlp_parts(net: nn.Module) -> tuple[nn.Sequential, list[nn.Linear], list[type]] | None:
    """The parameter-free prefix, the ``Linear`` layers and the activation classes of an MLP critic, or ``None``."""
    if not isinstance(net, nn.Sequential):
        return None
    modules = list(net)
    first = next((i for i, m in enumerate(modules) if isinstance(m, nn.Linear)), None)
    if first is None or any(True for m in modules[:first] for _ in m.parameters()):
        return None
    body = modules[first:]
    linears, activations = body[0::2], body[1::2]
    if (not all(isinstance(m, nn.Linear) and m.bias is not None for m in linears)
            or not all(isinstance(m, ACTIVATIONS) for m in activations) or len(linears) != len(activations) + 1):
        return None
    return nn.Sequential(*modules[:first]), linears, [type(m) for m in activations]


class StackedCriticFit:
    """Fits ``K`` MLP critics together (see the module docstring); :meth:`of` says whether they qualify.

    Args:
        nets: the critics' networks, each ``obs -> [n, out_k]``.
        optimizer: the ``torch.optim.Adam`` over exactly their parameters (its state is read and written back).
    """

    def __init__(self, nets: Sequence[nn.Module], optimizer: torch.optim.Adam):
        parts = [_mlp_parts(net) for net in nets]
        if any(p is None for p in parts):
            raise ValueError("every critic must be an nn.Sequential MLP: parameter-free modules, then Linear layers "
                             f"with {[a.__name__ for a in ACTIVATIONS]} between them")
        self.prefixes = [p[0] for p in parts]
        self.layers = [p[1] for p in parts]  # [critic][layer]
        self.activations = parts[0][2]
        shapes = {tuple((lin.in_features, lin.out_features) for lin in layers[:-1]) + (layers[-1].in_features,)
                  for layers in self.layers}
        if len(shapes) != 1 or any(p[2] != self.activations for p in parts):
            raise ValueError("the critics must share their input width, hidden widths and activations")
        self.out_widths = [layers[-1].out_features for layers in self.layers]
        self.optimizer = optimizer
        k, widest = len(nets), max(self.out_widths)
        self._shapes = [(k, lin.out_features, lin.in_features) for lin in self.layers[0][:-1]]
        self._shapes.append((k, widest, self.layers[0][-1].in_features))
        size = sum(c * o * i + c * o for c, o, i in self._shapes)
        self._theta, self._grad, self._avg, self._avg_sq = (torch.zeros(size) for _ in range(4))
        self.weights, self.biases = self._layers_of(self._theta)
        self.weight_grads, self.bias_grads = self._layers_of(self._grad)
        self.column_mask = torch.zeros(k, 1, widest)  # 1 on every critic's own output columns
        for c, width in enumerate(self.out_widths):
            self.column_mask[c, :, :width] = 1.0

    def _layers_of(self, buffer: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The stacked weights ``[K, out, in]`` and biases ``[K, out]`` of every layer, as views into ``buffer``."""
        weights, biases, offset = [], [], 0
        for k, o, i in self._shapes:
            weights.append(buffer[offset:offset + k * o * i].view(k, o, i))
            biases.append(buffer[offset + k * o * i:offset + k * o * i + k * o].view(k, o))
            offset += k * o * i + k * o
        return weights, biases

    def _slots(self, buffer: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Every critic parameter with its view into ``buffer`` (its rows of the stacked, padded layer)."""
        weights, biases = self._layers_of(buffer)
        slots = []
        for c, layers in enumerate(self.layers):
            for lin, w, b in zip(layers, weights, biases, strict=True):
                slots += [(lin.weight, w[c, :lin.out_features]), (lin.bias, b[c, :lin.out_features])]
        return slots

    @classmethod
    def of(cls, nets: Sequence[nn.Module], optimizer: torch.optim.Optimizer | None) -> StackedCriticFit | None:
        """The stacked fit of ``nets`` with ``optimizer``, or ``None`` where either does not qualify."""
        if type(optimizer) is not torch.optim.Adam or len(optimizer.param_groups) != 1 or not nets:
            return None
        group = optimizer.param_groups[0]
        if (group["weight_decay"] != 0 or group["amsgrad"] or group["maximize"] or group["differentiable"]
                or group["capturable"] or isinstance(group["lr"], torch.Tensor)):
            return None
        params = [p for net in nets for p in net.parameters()]
        if {id(p) for p in group["params"]} != {id(p) for p in params} or len(group["params"]) != len(params):
            return None
        if any(p.dtype != torch.float32 or p.device.type != "cpu" or not p.requires_grad for p in params):
            return None
        try:
            return cls(nets, optimizer)
        except ValueError:
            return None

    # ------------------------------------------------------------------ the optimizer's state in and out
    def _load(self) -> float | None:
        """Copy the parameters and Adam's moments into the flat buffers; Adam's step count, or ``None`` where only
        some parameters have a state or their counts differ (then this fit does not apply)."""
        states = [self.optimizer.state.get(p, {}) for p, _ in self._slots(self._theta)]
        steps = {float(state["step"]) for state in states if state}
        if len(steps) > 1 or (steps and not all(states)):
            return None
        for (p, view), avg, avg_sq, state in zip(self._slots(self._theta), self._slots(self._avg),
                                                 self._slots(self._avg_sq), states, strict=True):
            view.copy_(p.detach())
            avg[1].copy_(state["exp_avg"]) if state else avg[1].zero_()
            avg_sq[1].copy_(state["exp_avg_sq"]) if state else avg_sq[1].zero_()
        return steps.pop() if steps else 0.0

    def _store(self, step: float) -> None:
        """Write the parameters and Adam's state back (the state as ``torch.optim.Adam`` keeps it)."""
        for (p, view), (_, avg), (_, avg_sq) in zip(self._slots(self._theta), self._slots(self._avg),
                                                    self._slots(self._avg_sq), strict=True):
            with torch.no_grad():  # in place, as the optimizer's own step (a graph holding the old values sees it)
                p.copy_(view)
            self.optimizer.state[p] = {"step": torch.tensor(step, dtype=torch.get_default_dtype()),
                                       "exp_avg": avg.clone(), "exp_avg_sq": avg_sq.clone()}

    # ------------------------------------------------------------------ the fit
    def fit(self, inputs: Sequence[torch.Tensor], targets: Sequence[torch.Tensor], epochs: int, minibatch: int) -> bool:
        """``epochs`` epochs over shuffled minibatches of ``minibatch`` rows (``torch.randperm`` once per epoch, as the
        generic loop draws them), the loss the sum over the critics' columns of each column's mean squared error.

        Args:
            inputs: each critic's input rows, ``[n, ...]``.
            targets: each critic's targets, ``[n, out_k]``.

        Returns ``False`` (and changes nothing) where the optimizer's state does not allow the stacked step."""
        widths = [t.shape[-1] for t in targets]
        if widths != self.out_widths or len(inputs) != len(targets):
            raise ValueError(f"targets of widths {widths} for critics of output widths {self.out_widths}")
        step = self._load()
        if step is None:
            return False
        with torch.no_grad():
            x_all = torch.stack([prefix(x) for prefix, x in zip(self.prefixes, inputs, strict=True)])
            x_all = x_all.reshape(x_all.shape[0], x_all.shape[1], -1)
            y_all = torch.zeros(len(targets), x_all.shape[1], self.column_mask.shape[-1])
            for c, t in enumerate(targets):
                y_all[c, :, :t.shape[-1]] = t
            group = self.optimizer.param_groups[0]
            lr, (beta1, beta2), eps = group["lr"], group["betas"], group["eps"]
            n = x_all.shape[1]
            for _ in range(epochs):
                for chunk in torch.randperm(n).split(minibatch):
                    self._gradient(x_all[:, chunk], y_all[:, chunk], self.column_mask * (2.0 / chunk.numel()))
                    step += 1.0  # torch.optim.Adam's single-tensor step, operation for operation
                    self._avg.lerp_(self._grad, 1 - beta1)
                    self._avg_sq.mul_(beta2).addcmul_(self._grad, self._grad, value=1 - beta2)
                    step_size = lr / (1 - beta1 ** step)
                    denom = (self._avg_sq.sqrt() / (1 - beta2 ** step) ** 0.5).add_(eps)
                    self._theta.addcdiv_(self._avg, denom, value=-step_size)
        self._store(step)
        return True

    def _gradient(self, x: torch.Tensor, y: torch.Tensor, scale: torch.Tensor) -> None:
        """The loss's gradient at the minibatch ``x`` (``[K, B, in]``) into the flat gradient buffer."""
        acts = [x]
        for w, b, act in zip(self.weights[:-1], self.biases[:-1], self.activations, strict=True):
            z = torch.baddbmm(b.unsqueeze(1), acts[-1], w.transpose(1, 2))
            acts.append(z.tanh_() if act is nn.Tanh else z.relu_())
        out = torch.baddbmm(self.biases[-1].unsqueeze(1), acts[-1], self.weights[-1].transpose(1, 2))
        delta = (out - y) * scale  # d loss / d output; zero on the padded columns
        for layer in range(len(self.weights) - 1, -1, -1):
            torch.bmm(delta.transpose(1, 2), acts[layer], out=self.weight_grads[layer])
            torch.sum(delta, dim=1, out=self.bias_grads[layer])
            if layer:
                a = acts[layer]
                back = torch.bmm(delta, self.weights[layer])
                delta = back * (1 - a * a) if self.activations[layer - 1] is nn.Tanh else back * (a > 0)
