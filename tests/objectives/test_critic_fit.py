"""The stacked critic fit against its oracles: autograd's gradient, ``torch.optim.Adam``'s step, the generic loop."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from capo_rl.modules import RunningNorm, ValueNetwork
from capo_rl.objectives.critic_fit import StackedCriticFit


def _critics(widths=(1, 1), activation="tanh", normalizer=None, hidden=(16, 8)):
    torch.manual_seed(4)
    return [ValueNetwork(5, out_dim=w, hidden=hidden, activation=activation, normalizer=normalizer).module
            for w in widths]


def _loop_fit(nets, optimizer, x, targets, epochs, minibatch):
    """The generic loop of ``fit_values``: autograd through each network, ``torch.optim.Adam``'s step."""
    n = x.shape[0]
    for _ in range(epochs):
        for chunk in torch.randperm(n).split(minibatch):
            loss = sum(((net(x[chunk]) - t[chunk]) ** 2).mean(0).sum() for net, t in zip(nets, targets, strict=True))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()


def _flat(nets):
    return torch.cat([p.detach().reshape(-1) for net in nets for p in net.parameters()])


@pytest.mark.parametrize("widths, activation, normalized", [((1, 1), "tanh", False), ((1, 3), "relu", True)])
def test_the_gradient_is_autograds(widths, activation, normalized):
    norm = None
    if normalized:
        norm = RunningNorm((5,))
        norm.update(torch.randn(40, 5) * 2 + 1)
    nets = _critics(widths, activation, norm)
    optimizer = torch.optim.Adam([p for net in nets for p in net.parameters()], lr=1e-3)
    fit = StackedCriticFit.of(nets, optimizer)
    assert fit is not None and fit.out_widths == list(widths)
    assert fit._load() == 0.0
    x = torch.randn(32, 5)
    targets = [torch.randn(32, w) for w in widths]
    x_stacked = torch.stack([prefix(x) for prefix in fit.prefixes])
    y = torch.zeros(len(widths), 32, max(widths))
    for c, t in enumerate(targets):
        y[c, :, :t.shape[-1]] = t
    with torch.no_grad():
        fit._gradient(x_stacked, y, fit.column_mask * (2.0 / 32))
    loss = sum(((net(x) - t) ** 2).mean(0).sum() for net, t in zip(nets, targets, strict=True))
    loss.backward()
    for (p, view) in fit._slots(fit._grad):
        torch.testing.assert_close(view, p.grad, rtol=1e-5, atol=1e-7)
    padded = fit.weight_grads[-1][0, widths[0]:]  # the narrower critic's padding: no gradient
    assert padded.numel() == 0 or bool((padded == 0).all())


def test_a_fit_is_the_loops_and_leaves_adams_own_state():
    """Two fits in a row (the second from the state the first left) against the loop with torch.optim.Adam."""
    x = torch.randn(300, 5)
    targets = [torch.randn(300, 1), torch.randn(300, 2)]
    runs = []
    for stacked in (False, True):
        nets = _critics((1, 2))
        optimizer = torch.optim.Adam([p for net in nets for p in net.parameters()], lr=3e-3)
        torch.manual_seed(9)
        for _ in range(2):
            if stacked:
                assert StackedCriticFit.of(nets, optimizer).fit([x, x], targets, epochs=3, minibatch=64)
            else:
                _loop_fit(nets, optimizer, x, targets, epochs=3, minibatch=64)
        runs.append((_flat(nets), optimizer.state_dict()["state"]))
    (loop_params, loop_state), (fit_params, fit_state) = runs
    torch.testing.assert_close(fit_params, loop_params, rtol=1e-5, atol=1e-6)
    assert loop_state.keys() == fit_state.keys()
    for key, state in loop_state.items():
        assert float(fit_state[key]["step"]) == float(state["step"]) == 2 * 3 * 5  # 5 minibatches an epoch
        assert fit_state[key]["step"].dtype == state["step"].dtype
        torch.testing.assert_close(fit_state[key]["exp_avg"], state["exp_avg"], rtol=1e-4, atol=1e-8)
        torch.testing.assert_close(fit_state[key]["exp_avg_sq"], state["exp_avg_sq"], rtol=1e-4, atol=1e-10)


def test_the_loop_continues_from_the_state_a_stacked_fit_left():
    """A stacked fit then a loop fit (e.g. after a critic changes shape) equals two loop fits."""
    x = torch.randn(200, 5)
    targets = [torch.randn(200, 1), torch.randn(200, 1)]
    runs = []
    for first_stacked in (False, True):
        nets = _critics()
        optimizer = torch.optim.Adam([p for net in nets for p in net.parameters()], lr=3e-3)
        torch.manual_seed(2)
        if first_stacked:
            assert StackedCriticFit.of(nets, optimizer).fit([x, x], targets, epochs=2, minibatch=50)
        else:
            _loop_fit(nets, optimizer, x, targets, epochs=2, minibatch=50)
        _loop_fit(nets, optimizer, x, targets, epochs=2, minibatch=50)
        runs.append(_flat(nets))
    torch.testing.assert_close(runs[1], runs[0], rtol=1e-5, atol=1e-6)


def test_what_does_not_qualify_keeps_the_generic_loop():
    nets = _critics()
    params = [p for net in nets for p in net.parameters()]
    assert StackedCriticFit.of(nets, torch.optim.SGD(params, lr=0.1)) is None
    assert StackedCriticFit.of(nets, torch.optim.Adam(params, weight_decay=1e-4)) is None
    assert StackedCriticFit.of(nets, torch.optim.Adam(params, amsgrad=True)) is None
    assert StackedCriticFit.of(nets, torch.optim.Adam(params[:-1])) is None  # not exactly the critics' parameters
    assert StackedCriticFit.of(nets, None) is None
    other_width = _critics(hidden=(16, 4))[:1] + nets[1:]
    assert StackedCriticFit.of(other_width, torch.optim.Adam([p for n in other_width for p in n.parameters()])) is None
    mixed = [nets[0], _critics(activation="relu")[1]]
    assert StackedCriticFit.of(mixed, torch.optim.Adam([p for n in mixed for p in n.parameters()])) is None
    learned_prefix = [nn.Sequential(nn.LayerNorm(5), nn.Linear(5, 1)), nn.Sequential(nn.LayerNorm(5), nn.Linear(5, 1))]
    assert StackedCriticFit.of(learned_prefix, torch.optim.Adam([p for n in learned_prefix for p in n.parameters()])) is None


def test_a_state_on_some_parameters_only_is_refused_and_nothing_changes():
    nets = _critics()
    params = [p for net in nets for p in net.parameters()]
    optimizer = torch.optim.Adam(params)
    optimizer.state[params[0]] = {"step": torch.tensor(3.0), "exp_avg": torch.zeros_like(params[0]),
                                  "exp_avg_sq": torch.zeros_like(params[0])}
    before = _flat(nets)
    x = torch.randn(20, 5)
    assert not StackedCriticFit.of(nets, optimizer).fit([x, x], [torch.zeros(20, 1)] * 2, epochs=1, minibatch=8)
    assert torch.equal(_flat(nets), before) and len(optimizer.state) == 1


def test_targets_of_the_wrong_width_are_a_one_line_error():
    nets = _critics((1, 2))
    fit = StackedCriticFit.of(nets, torch.optim.Adam([p for net in nets for p in net.parameters()]))
    x = torch.randn(4, 5)
    with pytest.raises(ValueError, match=r"targets of widths \[1, 1\] for critics of output widths \[1, 2\]"):
        fit.fit([x, x], [torch.zeros(4, 1), torch.zeros(4, 1)], epochs=1, minibatch=2)
