"""TorchRL environments with a per-step constraint cost at ``("next", "cost")``.

:func:`make_env` accepts

* a Gymnasium id, ``module:Env-v0`` ids included (Gymnasium imports ``module`` itself, which
  registers ``Env-v0``). The per-step cost is read from ``info["cost"]`` (the Safety-Gymnasium
  convention) by :class:`CostInfoWrapper` and TorchRL's info-dict reader, and lands at
  ``("next", "cost")`` with shape ``[1]``;
* a TorchRL env factory ``module:function`` returning an :class:`~torchrl.envs.EnvBase` that already
  writes ``("next", "cost")``.

Shipped env (registered on ``import capo_rl.algos``): ``capo_rl/PendulumCost-v0``, see
:class:`PendulumCostEnv`.

Examples:
    >>> from capo_rl.algos.env_factory import make_env
    >>> env, horizon = make_env("capo_rl/PendulumCost-v0", max_episode_steps=4, seed=0)
    >>> td = env.rollout(4)
    >>> horizon, tuple(td["next", "cost"].shape), bool(td["next", "truncated"][-1]), bool(td["next", "terminated"].any())
    (4, (4, 1), True, False)
"""

from __future__ import annotations

import functools
import importlib
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from torchrl.data import Composite, Unbounded
from torchrl.envs import DoubleToFloat, EnvBase, GymWrapper, ParallelEnv, SerialEnv, StepCounter, Transform, TransformedEnv
from torchrl.envs.gym_like import default_info_dict_reader

COST_KEY = "cost"
"""The info key (Safety-Gymnasium convention) and the tensordict key under ``"next"``."""
CAPO_RL_NAMESPACE = "capo_rl/"
"""Gymnasium namespace of this package's ids (``capo_rl.envs`` registers most of them on import)."""
PENDULUM_SPEED_LIMIT = 4.0
"""rad/s: ``capo_rl/PendulumCost-v0`` costs 1 per step with ``|theta_dot|`` above this (Pendulum's cap is 8)."""
DEFAULT_OBSERVATION_KEY = "observation"
"""TorchRL's key for an env's one observation (``GymWrapper`` of a ``Box`` observation space, most TorchRL envs)."""


class PendulumCostEnv(PendulumEnv):
    """``Pendulum-v1`` with a safety cost: ``cost = 1`` when ``|theta_dot| > PENDULUM_SPEED_LIMIT``, else 0.

    Why an angular-speed indicator and not the torque ``|a|``: Pendulum's reward already penalizes
    torque (``0.001 a^2``), so a torque cost would be a rescaled reward term; a speed cap is a state
    constraint that genuinely conflicts with the task (swinging up needs speed, the paper's
    "safe but worse" trade-off), and a 0/1 per-step indicator is the Safety-Gymnasium convention,
    so the episode cost counts unsafe steps. Reward, dynamics, observations and the 200-step
    time limit are Pendulum-v1's.
    """

    def __init__(self, speed_limit: float = PENDULUM_SPEED_LIMIT, **kwargs: Any):
        super().__init__(**kwargs)
        self.speed_limit = speed_limit

    def step(self, u):
        obs, reward, terminated, truncated, info = super().step(u)
        info = {**info, COST_KEY: float(abs(self.state[1]) > self.speed_limit)}
        return obs, reward, terminated, truncated, info


class CostInfoWrapper(gym.Wrapper):
    """Checks and normalizes each ``info[key]`` of ``cost_keys`` to a float32 array of shape ``(1,)`` (zero at reset).

    TorchRL's :class:`~torchrl.envs.gym_like.default_info_dict_reader` needs arrays (a bare Python
    float fails), and the reset info must carry the keys too so the spec is consistent.
    """

    def __init__(self, env: gym.Env, cost_keys: tuple[str, ...] = (COST_KEY,)):
        super().__init__(env)
        self.cost_keys = tuple(cost_keys)

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        return obs, {**info, **{key: np.zeros(1, dtype=np.float32) for key in self.cost_keys}}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        missing = [key for key in self.cost_keys if key not in info]
        if missing:
            raise KeyError(f"env {self.spec.id if self.spec else self.env!r} returned no info[{missing[0]!r}]: "
                           "a constrained env must report each per-step cost there (Safety-Gymnasium convention)")
        costs = {key: np.asarray(info[key], dtype=np.float32).reshape(1) for key in self.cost_keys}
        return obs, reward, terminated, truncated, {**info, **costs}


def import_callable(env_id: str):
    """The callable named by ``module:function``, or ``None`` when ``env_id`` is a Gymnasium id (or names no callable)."""
    module_name, sep, attr = env_id.partition(":")
    if not sep:
        return None
    try:
        module = importlib.import_module(module_name)  # also registers a module:Env-v0 Gymnasium id
    except ImportError as err:
        raise ValueError(f"env {env_id!r}: module {module_name!r} cannot be imported ({err})") from None
    fn = getattr(module, attr, None)
    return fn if callable(fn) else None


def registered_horizon(env_id: str) -> int | None:
    """The episode length a Gymnasium id is registered with (its ``max_episode_steps``), without making the env;
    ``None`` for a factory (``module:function``), an unknown id or an id registered without one.

    >>> registered_horizon("capo_rl/SafetyHopperVelocity-v1"), registered_horizon("capo_rl.envs:nothing")
    (1000, None)
    """
    if ":" in env_id:
        return None
    if env_id.startswith(CAPO_RL_NAMESPACE) and env_id not in gym.registry:
        import capo_rl.envs  # noqa: F401  (registers the ultrasound ids and the Safety suites)
    try:
        return gym.spec(env_id).max_episode_steps
    except gym.error.Error:
        return None


def prepare_gym_env(env_id: str, max_episode_steps: int | None = None, env_kwargs: Mapping[str, Any] | None = None,
                    cost_keys: tuple[str, ...] = (COST_KEY,), clip_actions: bool = False,
                    check_costs: bool = True) -> tuple[gym.Env, int]:
    """The Gymnasium env ``env_id`` as the trainer steps it, and its episode length: float32 observations,
    ``info[key]`` checked for each cost key (:class:`CostInfoWrapper`), actions clipped to the ``Box`` with
    ``clip_actions`` (Gymnasium's ``ClipAction``, cheaper per step than :class:`ClipAction` in TorchRL).

    :func:`make_gym_env` wraps it for TorchRL; :class:`~capo_rl.algos.vector_collector.VectorCollector` steps
    several directly. ``check_costs``: step a separate instance once to check that ``info`` holds each cost key
    (ids outside this package only; :func:`check_reports_costs`).

    >>> env, T = prepare_gym_env("capo_rl/PendulumCost-v0")
    >>> _ = env.reset(seed=0)
    >>> T, env.observation_space.dtype, env.step(np.zeros(1, dtype=np.float32))[4]["cost"]
    (200, dtype('float32'), array([0.], dtype=float32))
    """
    import capo_rl.algos  # noqa: F401  (registers capo_rl/PendulumCost-v0)

    if env_id.startswith(CAPO_RL_NAMESPACE) and env_id not in gym.registry:
        import capo_rl.envs  # noqa: F401  (registers the ultrasound ids and the Safety velocity suite)
    kwargs = dict(env_kwargs or {})
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    try:
        genv = gym.make(env_id, **kwargs)
    except TypeError as err:
        raise ValueError(f"env_kwargs={dict(env_kwargs or {})!r} not accepted by {env_id!r}: {err}") from None
    except gym.error.Error as err:  # NameNotFound, VersionNotFound, ...: the id is not registered
        raise ValueError(f"env {env_id!r} is not a registered Gymnasium id ({err}); give an id such as "
                         "'capo_rl/SafetyHopperVelocity-v1', 'module:Env-v0' or a TorchRL factory 'module:function'") from None
    if check_costs and not env_id.startswith(CAPO_RL_NAMESPACE):  # ours report their costs; another is checked first
        check_reports_costs(env_id, kwargs, cost_keys)
    horizon = genv.spec.max_episode_steps if genv.spec is not None else None
    if horizon is None:
        genv.close()
        raise ValueError(f"env {env_id!r} has no registered time limit: pass max_episode_steps=")
    if clip_actions and isinstance(genv.action_space, gym.spaces.Box):
        bounds = genv.action_space
        genv = gym.wrappers.ClipAction(genv)
        genv.action_space = bounds  # keep the Box in the spec (gymnasium's wrapper widens it to +-inf)
    return CostInfoWrapper(float32_observations(genv), cost_keys), horizon


def wrap_for_torchrl(genv: gym.Env, cost_keys: tuple[str, ...] = (COST_KEY,)) -> EnvBase:
    """A :func:`prepare_gym_env` env as a TorchRL ``GymWrapper`` writing ``("next", key)`` for each cost key."""
    env = GymWrapper(genv, device="cpu")
    env.set_info_dict_reader(default_info_dict_reader(list(cost_keys),
                                                      spec=[Unbounded(shape=(1,), dtype=torch.float32)] * len(cost_keys)))
    return env


def make_gym_env(env_id: str, max_episode_steps: int | None = None, env_kwargs: Mapping[str, Any] | None = None,
                 cost_keys: tuple[str, ...] = (COST_KEY,), clip_actions: bool = False) -> tuple[EnvBase, int]:
    """A Gymnasium env wrapped for TorchRL with ``("next", key)`` per cost key; returns it and its episode length
    (:func:`prepare_gym_env`, then :func:`wrap_for_torchrl`)."""
    genv, horizon = prepare_gym_env(env_id, max_episode_steps, env_kwargs, cost_keys, clip_actions)
    return wrap_for_torchrl(genv, cost_keys), horizon


def check_reports_costs(env_id: str, kwargs: Mapping[str, Any], cost_keys: tuple[str, ...]) -> None:
    """One step of a separate instance of ``env_id`` (reset, then the middle of a ``Box`` action space): a one-line
    ``ValueError`` when its ``info`` lacks a cost key, so that a run fails before its directory exists."""
    probe = gym.make(env_id, **kwargs)
    try:
        space = probe.action_space
        if not isinstance(space, gym.spaces.Box):
            return  # make_env refuses a discrete action space with its own message
        probe.reset(seed=0)
        middle = np.clip(np.zeros(space.shape), space.low, space.high).astype(space.dtype)
        info = probe.step(middle)[4]
    finally:
        probe.close()
    missing = [key for key in cost_keys if key not in info]
    if missing:
        raise ValueError(f"env {env_id!r} returned no info[{missing[0]!r}]: a constrained env must report each "
                         f"per-step cost there (Safety-Gymnasium convention); cost_keys={list(cost_keys)}")


def float32_observations(env: gym.Env) -> gym.Env:
    """A Gymnasium env whose float64 ``Box`` observations arrive as float32, cast in Gymnasium (cheaper per step than
    a TorchRL transform); any other observation space is left to :func:`float32_everywhere`.

    >>> float32_observations(gym.make("HalfCheetah-v5")).observation_space.dtype
    dtype('float32')
    """
    space = env.observation_space
    if isinstance(space, gym.spaces.Box) and space.dtype == np.float64:
        return gym.wrappers.DtypeObservation(env, np.float32)
    return env


def float32_everywhere(env: EnvBase) -> EnvBase:
    """``env`` with its float64 observations and rewards cast to float32 (torchrl's ``DoubleToFloat``).

    Gymnasium's MuJoCo envs (and most others) return float64 observations; the policies are float32,
    and a float64 batch fails in the first layer (``mat1 and mat2 must have the same dtype``). An env
    without float64 entries is returned as it is.

    >>> env, _ = make_env("capo_rl/PendulumCost-v0", max_episode_steps=2)  # float32 already: unchanged
    >>> float32_everywhere(env) is env
    True
    """
    specs = [*env.full_observation_spec.items(True, True), *env.full_reward_spec.items(True, True)]
    keys = [key for key, spec in specs if spec.dtype == torch.float64]
    return TransformedEnv(env, DoubleToFloat(in_keys=keys)) if keys else env


def make_env(env_id: str, max_episode_steps: int | None = None, seed: int | None = None,
             env_kwargs: Mapping[str, Any] | None = None, cost_keys: tuple[str, ...] = (COST_KEY,),
             clip_actions: bool = False) -> tuple[EnvBase, int]:
    """A seeded TorchRL env writing ``("next", key)`` for each of ``cost_keys`` and its episode length ``T``.

    Args:
        env_id: a Gymnasium id (``module:Env-v0`` too) or a TorchRL factory ``module:function``.
        max_episode_steps: time limit ``T``; ``None`` = the Gymnasium registration's. A factory env
            needs it (a :class:`~torchrl.envs.StepCounter` enforces it as truncation).
        seed: passed to ``env.set_seed``.
        env_kwargs: keyword arguments of the factory (or of ``gym.make``).
        cost_keys: the per-step costs (``info[key]`` of a Gymnasium env, ``("next", key)`` of a TorchRL one).
        clip_actions: the env gets each action clipped to its action space's bounds; the tensordict keeps the
            sampled one (Gymnasium's ``ClipAction`` for a Gymnasium env, :class:`ClipAction` for a TorchRL one).

    float64 observations and rewards arrive as float32 (:func:`float32_everywhere`).

    Raises:
        ValueError: no episode length is known, the action space is discrete, or the env writes no
            ``("next", key)`` for a cost key.
    """
    fn = import_callable(env_id)
    if fn is None:
        env, horizon = make_gym_env(env_id, max_episode_steps, env_kwargs, cost_keys, clip_actions)
    else:
        try:
            env = fn(**dict(env_kwargs or {}))
        except TypeError as err:  # an unknown keyword: name it instead of a traceback
            raise ValueError(f"env_kwargs={dict(env_kwargs or {})!r} not accepted by {env_id!r}: {err}") from None
        if not isinstance(env, EnvBase):
            raise ValueError(f"{env_id!r} returned {type(env).__name__}, not a torchrl EnvBase")
        if max_episode_steps is None:
            raise ValueError(f"TorchRL factory {env_id!r}: pass max_episode_steps= (the episode length T)")
        env, horizon = TransformedEnv(env, StepCounter(max_steps=max_episode_steps)), max_episode_steps
        space = getattr(env.full_action_spec[env.action_key], "space", None)
        if clip_actions and space is not None and hasattr(space, "low"):  # a Bounded spec; an unbounded one needs none
            env.append_transform(ClipAction(space.low, space.high, action_key=env.action_key))
    env = checked_env(env, env_id, cost_keys)
    if seed is not None:
        env.set_seed(seed)
    return env, horizon


def checked_env(env: EnvBase, env_id: str, cost_keys: tuple[str, ...] = (COST_KEY,)) -> EnvBase:
    """``env`` as the trainer reads it: refused (one line) with a discrete action space or without a cost key in
    its specs; float64 observations and rewards cast to float32 (:func:`float32_everywhere`)."""
    if env.full_action_spec[env.action_key].domain != "continuous":
        raise ValueError(f"env {env_id!r} has a {type(env.action_spec).__name__} (discrete) action space: the "
                         "losses here train Gaussian policies, which need a continuous (Box) one")
    env = float32_everywhere(env)
    spec_keys = set(env.full_observation_spec.keys(True)) | set(env.full_reward_spec.keys(True))
    missing = [key for key in cost_keys if key not in spec_keys]
    if missing:
        raise ValueError(f"env {env_id!r} has no {missing[0]!r} entry in its specs: it cannot write ('next', {missing[0]!r})")
    return env


def make_vector_envs(env_id: str, num_envs: int, max_episode_steps: int | None = None,
                     env_kwargs: Mapping[str, Any] | None = None, cost_keys: tuple[str, ...] = (COST_KEY,),
                     clip_actions: bool = False) -> tuple[list[gym.Env], EnvBase, int]:
    """``num_envs`` :func:`prepare_gym_env` envs for :class:`~capo_rl.algos.vector_collector.VectorCollector`,
    a TorchRL view of the first for the specs (it is never stepped), and the episode length.

    >>> envs, spec_env, T = make_vector_envs("capo_rl/PendulumCost-v0", 3)
    >>> len(envs), tuple(spec_env.observation_spec["observation"].shape), T
    (3, (3,), 200)
    """
    first, horizon = prepare_gym_env(env_id, max_episode_steps, env_kwargs, cost_keys, clip_actions)
    envs = [first] + [prepare_gym_env(env_id, max_episode_steps, env_kwargs, cost_keys, clip_actions,
                                      check_costs=False)[0] for _ in range(num_envs - 1)]
    return envs, checked_env(wrap_for_torchrl(first, cost_keys), env_id, cost_keys), horizon


class ClipAction(Transform):
    """Clips the action on its way into the env to ``[low, high]`` (per dimension); the tensordict keeps the
    sampled action, whose log-probability the losses score.

    >>> env, _ = make_env("capo_rl/PendulumCost-v0", max_episode_steps=2, seed=0)
    >>> spec = env.action_spec.space
    >>> clipped = TransformedEnv(env, ClipAction(spec.low, spec.high))  # Pendulum's torque is in [-2, 2]
    >>> td = clipped.reset(); td["action"] = torch.tensor([5.0])
    >>> clipped.transform.inv(td.clone())["action"].item(), clipped.step(td)["action"].item()  # env gets 2, batch keeps 5
    (2.0, 5.0)
    """

    def __init__(self, low: torch.Tensor | float, high: torch.Tensor | float, action_key: str = "action"):
        super().__init__(in_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key])
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        if not bool((low <= high).all()):
            raise ValueError(f"ClipAction bounds low={low.tolist()} must not exceed high={high.tolist()}")
        self.register_buffer("low", low)
        self.register_buffer("high", high)

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(action, self.high.to(action)), self.low.to(action))


def default_observation_key(spec: Composite, env_id: str = "the env", cost_keys: tuple[str, ...] = (COST_KEY,)) -> str:
    """The observation a policy reads when ``observation_key`` is not given (``None``): among ``spec``'s
    floating-point entries other than ``cost_keys``, :data:`DEFAULT_OBSERVATION_KEY` if there is one, else the
    only image (an entry of two or more dimensions, e.g. the ultrasound envs' ``image``), else the only entry.

    ``spec`` is an env's ``observation_spec`` (its shape is the env's batch size). Raises ValueError (one line,
    naming the candidates) when none of the three rules decides.

    >>> from torchrl.data import Composite, Unbounded
    >>> default_observation_key(Composite(observation=Unbounded(shape=(3,)), cost=Unbounded(shape=(1,))))
    'observation'
    >>> ultrasound = Composite(image=Unbounded(shape=(1, 8, 8)), force=Unbounded(shape=(3,)), cost=Unbounded(shape=(1,)))
    >>> default_observation_key(ultrasound)
    'image'
    >>> default_observation_key(Composite(force=Unbounded(shape=(3,)), pose=Unbounded(shape=(7,))), "Arm-v0")
    Traceback (most recent call last):
    ...
    ValueError: observation_key=None: 'Arm-v0' has no 'observation' entry, ...: set observation_key= to one of ['force', 'pose']
    """
    leaves = {key: leaf for key, leaf in spec.items(include_nested=True, leaves_only=True)
              if key not in cost_keys and leaf.dtype.is_floating_point}
    if DEFAULT_OBSERVATION_KEY in leaves:
        return DEFAULT_OBSERVATION_KEY
    images = [key for key, leaf in leaves.items() if len(leaf.shape) - len(spec.shape) >= 2]
    if len(images) == 1:
        return images[0]
    if len(leaves) == 1:
        return next(iter(leaves))
    raise ValueError(f"observation_key=None: {env_id!r} has no {DEFAULT_OBSERVATION_KEY!r} entry, no single image "
                     f"and no single observation to default to: set observation_key= to one of "
                     f"{sorted(str(key) for key in leaves)}")


def make_training_env(env_id: str, num_envs: int = 1, parallel: bool = False, max_episode_steps: int | None = None,
                      seed: int | None = None, env_kwargs: Mapping[str, Any] | None = None,
                      cost_keys: tuple[str, ...] = (COST_KEY,), clip_actions: bool = True) -> tuple[EnvBase, int]:
    """:func:`make_env`, ``num_envs`` side by side (torchrl ``SerialEnv``, or ``ParallelEnv`` with ``parallel``).

    >>> env, T = make_training_env("capo_rl/PendulumCost-v0", num_envs=2, max_episode_steps=5, seed=0)
    >>> td = env.rollout(5)
    >>> tuple(td.batch_size), T, type(env).__name__
    ((2, 5), 5, 'SerialEnv')
    """
    make_one = functools.partial(_make_one_env, env_id, max_episode_steps, env_kwargs, cost_keys, clip_actions)
    env, horizon = make_env(env_id, max_episode_steps, env_kwargs=env_kwargs, cost_keys=cost_keys,
                            clip_actions=clip_actions)
    if num_envs > 1:
        env.close()
        env = (ParallelEnv if parallel else SerialEnv)(num_envs, make_one)
    if seed is not None:
        env.set_seed(seed)
    return env, horizon


def _make_one_env(env_id: str, max_episode_steps: int | None, env_kwargs: Mapping[str, Any] | None,
                  cost_keys: tuple[str, ...], clip_actions: bool) -> EnvBase:
    return make_env(env_id, max_episode_steps, env_kwargs=env_kwargs, cost_keys=cost_keys, clip_actions=clip_actions)[0]
