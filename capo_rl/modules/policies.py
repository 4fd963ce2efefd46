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
from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictModule
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal

from capo_rl.modules.normalization import RunningNorm

ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh}
"""Hidden-layer activations by name (the paper's policy: ReLU; OmniSafe's on-policy default: tanh)."""


def mlp(obs_shape: tuple[int, ...], out_dim: int, hidden: Sequence[int], activation: str = "relu",
        normalizer: RunningNorm | None = None) -> nn.Sequential:
    """An MLP from an observation of ``obs_shape`` (an image is flattened) to ``out_dim`` outputs, after
    ``normalizer`` when given (shared modules: the policy and its critics normalize alike).

    >>> net = mlp((1, 4, 4), 2, hidden=(8,), activation="tanh")
    >>> net(torch.zeros(5, 1, 4, 4)).shape, type(net[2]).__name__
    (torch.Size([5, 2]), 'Tanh')
    """
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation={activation!r} is not one of {tuple(ACTIVATIONS)}")
    # an image (e.g. the 1 x H x W B-mode frame) is flattened: the paper's policy is an MLP on it
    layers: list[nn.Module] = [] if normalizer is None else [normalizer]
    layers += [nn.Flatten(start_dim=-len(obs_shape))] if len(obs_shape) > 1 else []
    width = math.prod(obs_shape)
    for h in hidden:
        layers += [nn.Linear(width, h), ACTIVATIONS[activation]()]
        width = h
    return nn.Sequential(*layers, nn.Linear(width, out_dim))


def obs_shape_of(obs_dim: int | Sequence[int]) -> tuple[int, ...]:
    """``obs_dim`` (a size or a shape) as a shape; a one-line error for an empty or non-positive one."""
    shape = (int(obs_dim),) if isinstance(obs_dim, int) else tuple(int(n) for n in obs_dim)
    if not shape or min(shape) < 1:
        raise ValueError(f"obs_dim={obs_dim} must be >= 1 (or a shape of sizes >= 1)")
    return shape


MEAN_INITS = ("constant", "random", "small")
"""How the mean's output layer starts: ``constant`` (zero weights, bias ``init_mean``: the paper's initial
policy, one force everywhere), ``random`` (PyTorch's default ``nn.Linear`` initialization, the same as
OmniSafe's ``kaiming_uniform`` (``a = sqrt(5)``) with its default bias, plus ``init_mean``) or ``small``
(those random weights times :data:`SMALL_HEAD_SCALE`, bias ``init_mean``)."""
SMALL_HEAD_SCALE = 0.01
"""``mean_init="small"``: the output layer's random weights scaled by 1/100, Andrychowicz et al. 2021 ("What
matters in on-policy RL?", ICLR, Sec. 3.2: "initialize the last policy layer with 100x smaller weights"). The
initial mean is then nearly constant, yet every layer gets a gradient from the first update. Measured on the
velocity tasks, CPO, standard preset, 300k steps, seed 0 (final return): HalfCheetah 649 (constant), 1006
(random), 1107 (small); Hopper 677 / 96 / 974 (docs/results/velocity.md)."""


class _MeanStd(nn.Module):
    """An MLP mean and a state-independent log standard deviation."""

    def __init__(self, obs_shape: tuple[int, ...], action_dim: int, hidden: Sequence[int], init_mean: float,
                 init_std: float, learn_std: bool, activation: str = "relu", normalizer: RunningNorm | None = None,
                 mean_init: str = "constant"):
        super().__init__()
        self.mean = mlp(obs_shape, action_dim, hidden, activation, normalizer)
        head = self.mean[-1]
        if mean_init == "constant":
            nn.init.zeros_(head.weight)  # the initial policy is the constant init_mean (paper: 0.5 N)
            nn.init.constant_(head.bias, init_mean)
        elif mean_init == "small":
            with torch.no_grad():
                head.weight.mul_(SMALL_HEAD_SCALE)
            nn.init.constant_(head.bias, init_mean)
        else:  # keep nn.Linear's own random initialization; shift the output by init_mean
            with torch.no_grad():
                head.bias.add_(init_mean)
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
        init_mean: the initial mean (``mean_init="constant"``: everywhere; ``"random"``: its offset).
        init_std: initial standard deviation.
        learn_std: whether ``log sigma`` is trained.
        obs_key: observation key.
        action_bounds: ``(low, high)`` to squash actions into them with a tanh (TorchRL's
            ``TanhNormal``); ``mu`` and ``sigma`` then live before the squashing. ``None``: unsquashed.
        activation: the hidden layers' nonlinearity, one of :data:`ACTIVATIONS`.
        normalizer: a :class:`~capo_rl.modules.normalization.RunningNorm` applied to the observation first
            (its statistics are buffers of this module: saved and loaded with it).
        mean_init: the output layer's start, one of :data:`MEAN_INITS`: ``"constant"`` (zero weights, the
            paper's initial policy), ``"random"`` (``nn.Linear``'s default, OmniSafe's, whose initial
            mean already depends on the observation) or ``"small"`` (those weights / 100, the standard preset's).
    """

    def __init__(self, obs_dim: int | Sequence[int], action_dim: int, hidden: Sequence[int] = (64, 64, 64, 64),
                 init_mean: float = 0.0, init_std: float = 1.0, learn_std: bool = True,
                 obs_key: str = "observation", action_bounds: tuple[float, float] | None = None,
                 activation: str = "relu", normalizer: RunningNorm | None = None, mean_init: str = "constant"):
        obs_shape = obs_shape_of(obs_dim)
        if mean_init not in MEAN_INITS:
            raise ValueError(f"mean_init={mean_init!r} is not one of {MEAN_INITS}")
        if action_dim < 1:
            raise ValueError(f"action_dim={action_dim} must be >= 1")
        if not init_std > 0:
            raise ValueError(f"init_std={init_std!r} must be > 0")
        net = TensorDictModule(_MeanStd(obs_shape, action_dim, hidden, init_mean, init_std, learn_std, activation,
                                        normalizer, mean_init),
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
    def sample_on_tensors(self, obs: torch.Tensor) -> dict[str, torch.Tensor] | None:
        """What a sampling ``forward`` writes (``loc``, ``scale``, ``action``, ``action_log_prob``), from the
        observation tensor directly, without the TensorDict round trip (about 3x cheaper a call for a 64x64
        network on one observation, measured: the collector's per-step cost at one env). The same
        distribution and the same draws as ``forward``, so the same numbers bit for bit; ``None`` for a
        squashed (``TanhNormal``) policy, which only ``forward`` samples.

        >>> policy = GaussianPolicy(3, 2, hidden=(8,))
        >>> from tensordict import TensorDict
        >>> obs = torch.randn(4, 3)
        >>> _ = torch.manual_seed(0); td = policy(TensorDict({"observation": obs}, batch_size=[4]))
        >>> _ = torch.manual_seed(0); out = policy.sample_on_tensors(obs)
        >>> all(bool((out[k] == td[k]).all()) for k in ("loc", "scale", "action", "action_log_prob"))
        True
        """
        sampler = self.module[-1]  # the ProbabilisticTensorDictModule after the network
        if sampler.distribution_class is not IndependentNormal or sampler.distribution_kwargs:
            return None
        loc, scale = self.module[0].module(obs)
        dist = IndependentNormal(loc, scale)
        action = dist.rsample() if dist.has_rsample else dist.sample()
        return {"loc": loc, "scale": scale, "action": action, "action_log_prob": dist.log_prob(action)}

    @torch.no_grad()
    def mean_of(self, obs: torch.Tensor) -> torch.Tensor:
        """The policy mean ``mu(s)`` for a batch of observations."""
        return self.module[0].module.mean(obs)


class PolicyOutputs:
    """Calls a TensorDict policy on plain observation tensors and returns its outputs (every leaf it writes).

    A one-input policy with ``sample_on_tensors`` (:class:`GaussianPolicy`) is called on the tensor directly: the
    same numbers without the TensorDict round trip, which a collector would pay on every step; any other policy,
    or a squashed one, through a TensorDict of ``batch_size``. Looked up once, when built.

    >>> policy = GaussianPolicy(3, 2, hidden=(8,))
    >>> obs = torch.randn(4, 3)
    >>> _ = torch.manual_seed(0); fast = PolicyOutputs(policy)({"observation": obs}, [4])
    >>> _ = torch.manual_seed(0); td = policy(TensorDict({"observation": obs}, batch_size=[4]))
    >>> sorted(fast) == sorted(k for k in td.keys() if k != "observation"), bool((fast["action"] == td["action"]).all())
    (True, True)
    """

    def __init__(self, policy: TensorDictModule):
        self.policy = policy
        keys = list(getattr(policy, "in_keys", ()))
        fast = getattr(policy, "sample_on_tensors", None)
        self._fast = (fast, keys[0]) if fast is not None and len(keys) == 1 else None

    def __call__(self, observations: Mapping[str, torch.Tensor], batch_size: Sequence[int] = ()) -> dict[str, torch.Tensor]:
        """The policy's outputs at ``observations`` (key -> tensor, leading dims ``batch_size``)."""
        if self._fast is not None and self._fast[1] in observations:
            out = self._fast[0](observations[self._fast[1]])
            if out is not None:
                return out
        td = self.policy(TensorDict(dict(observations), batch_size=list(batch_size)))
        return {k: v for k, v in td.items(include_nested=True, leaves_only=True) if k not in observations}


class ValueNetwork(TensorDictModule):
    """A critic: an MLP from the observation to ``out_dim`` values at ``out_key``.

    The reward critic writes ``"state_value"`` (one column), the cost critic ``"state_cost_value"`` (one
    column per constraint): the keys the losses' value estimators read.

    >>> critic = ValueNetwork(obs_dim=3, out_dim=2, hidden=(8,), out_key="state_cost_value")
    >>> from tensordict import TensorDict
    >>> critic(TensorDict({"observation": torch.zeros(4, 3)}, batch_size=[4]))["state_cost_value"].shape
    torch.Size([4, 2])
    """

    def __init__(self, obs_dim: int | Sequence[int], out_dim: int = 1, hidden: Sequence[int] = (64, 64),
                 activation: str = "tanh", obs_key: str = "observation", out_key: str = "state_value",
                 normalizer: RunningNorm | None = None):
        if out_dim < 1:
            raise ValueError(f"out_dim={out_dim} must be >= 1")
        super().__init__(mlp(obs_shape_of(obs_dim), out_dim, hidden, activation, normalizer), in_keys=[obs_key],
                         out_keys=[out_key])
