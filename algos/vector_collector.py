"""Vectorized collection in one process: ``N`` Gymnasium envs stepped together, one policy call per batch step.

torchrl's ``Collector`` over a ``GymWrapper`` builds and moves a TensorDict on every env step; on HalfCheetah that
costs about 1 ms a step against the simulator's 40 us (``python -m capo_rl.benchmarks.speed.rollout_speed``
measures both, docs/results/speed.md has the numbers). :class:`VectorCollector` steps ``N`` prepared Gymnasium
envs in a plain loop, calls the policy once per batch step on a ``[N]`` TensorDict, writes into preallocated
buffers, and hands out each batch as the ``[N, T]`` TensorDict torchrl's collector would: the same keys
(``observation``, the policy's outputs, ``("next", ...)`` with ``reward``, each cost key, ``done``,
``terminated``, ``truncated``, ``("collector", "traj_ids")``), the same conventions (at an episode's end
``("next", "observation")`` is the last observation and the next row's ``observation`` the reset one; an
episode's id is a running counter, as torchrl's ``traj_ids``).

Env ``i`` is reset with seed ``seed + i`` (Gymnasium's vector-env convention). :meth:`VectorCollector.state_dict`
snapshots every env (the simulator state, the env's random generator, its time-limit counter, the current
observation) as tensors and strings, so that a run resumed from a checkpoint continues exactly where the
uninterrupted run would have; an env whose simulator state it cannot read (neither MuJoCo nor a classic-control
``state`` array) gives ``None`` and the trainer falls back to fresh seeds.

Examples:
    >>> import gymnasium as gym, torch
    >>> from tensordict.nn import TensorDictModule
    >>> policy = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 1), in_keys=["observation"],
    ...                           out_keys=["action"])
    >>> envs = [gym.make("Pendulum-v1", max_episode_steps=3) for _ in range(2)]
    >>> collector = VectorCollector(envs, policy, frames_per_batch=8, cost_keys=(), seed=0)
    >>> batch = next(iter(collector))
    >>> tuple(batch.batch_size), batch["collector", "traj_ids"].tolist()  # each env ends an episode at step 3
    ((2, 4), [[0, 0, 0, 2], [1, 1, 1, 3]])
    >>> batch["next", "truncated"][..., 0].tolist()[0]
    [False, False, True, False]
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from capo_rl.modules.policies import PolicyOutputs

OBSERVATION_KEY = "observation"
"""The key of a ``Box`` observation (torchrl's ``GymWrapper`` names it so); a ``Dict`` space keeps its own keys."""


# ---------------------------------------------------------------------------- env snapshots
def _time_limit(env: gym.Env) -> gym.wrappers.TimeLimit | None:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.wrappers.TimeLimit):
            return env
        env = env.env
    return None


def env_state(env: gym.Env) -> dict[str, Any] | None:
    """The state that decides ``env``'s future given the actions: the simulator's, its random generator's (a JSON
    string) and its time-limit counter; ``None`` when the simulator state cannot be read.

    MuJoCo envs (an ``unwrapped.model`` and ``unwrapped.data``): MuJoCo's integration state (``mj_getState``,
    ``mjSTATE_INTEGRATION``: time, positions, velocities, actuator states, warm start, controls, applied forces).
    Classic-control envs: their ``unwrapped.state`` array.

    >>> env = gym.make("Pendulum-v1"); _ = env.reset(seed=3)
    >>> saved = env_state(env); first = env.step(np.ones(1, dtype=np.float32))[0]
    >>> set_env_state(env, saved); bool((env.step(np.ones(1, dtype=np.float32))[0] == first).all())
    True
    """
    base = env.unwrapped
    model, data = getattr(base, "model", None), getattr(base, "data", None)
    if model is not None and data is not None and type(model).__module__.startswith("mujoco"):
        import mujoco

        sim = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION))
        mujoco.mj_getState(model, data, sim, mujoco.mjtState.mjSTATE_INTEGRATION)
        kind = "mujoco"
    elif isinstance(getattr(base, "state", None), np.ndarray):
        sim, kind = np.array(base.state, dtype=np.float64), "array"
    else:
        return None
    limit = _time_limit(env)
    return {"kind": kind, "sim": torch.from_numpy(sim), "np_random": json.dumps(base.np_random.bit_generator.state),
            "elapsed_steps": -1 if limit is None else int(limit._elapsed_steps)}


def set_env_state(env: gym.Env, state: dict[str, Any]) -> None:
    """Put back what :func:`env_state` read."""
    base = env.unwrapped
    sim = state["sim"].numpy().astype(np.float64)
    if state["kind"] == "mujoco":
        import mujoco

        mujoco.mj_setState(base.model, base.data, sim, mujoco.mjtState.mjSTATE_INTEGRATION)
    else:
        base.state = sim.astype(base.state.dtype)
    base.np_random.bit_generator.state = json.loads(state["np_random"])
    limit = _time_limit(env)
    if limit is not None and state["elapsed_steps"] >= 0:
        limit._elapsed_steps = state["elapsed_steps"]


# ---------------------------------------------------------------------------- the collector
class VectorCollector:
    """``N`` Gymnasium envs stepped together; yields ``[N, T]`` batches.

    Args:
        envs: the ``N`` envs (float32 observations, ``info[key]`` for each cost key;
            :func:`~capo_rl.algos.env_factory.make_vector_envs` makes them so).
        policy: a TensorDict module reading the observation key(s) and writing at least ``"action"``; called
            once per batch step on a ``[N]`` TensorDict, without gradient, sampling (``ExplorationType.RANDOM``).
        frames_per_batch: env steps per batch, a multiple of ``N`` (``T = frames_per_batch / N`` each).
        cost_keys: the per-step costs, read from ``info`` into ``("next", key)`` of shape ``[1]``.
        seed: env ``i`` is reset with ``seed + i`` before the first batch (:meth:`set_seed` changes it); ``None``:
            without a seed (each env's generator goes on as it was).
        postproc: applied to each batch before it is handed out (e.g. a batched image reward).
    """

    def __init__(self, envs: Sequence[gym.Env], policy: TensorDictModuleBase, frames_per_batch: int,
                 cost_keys: Sequence[str] = ("cost",), seed: int | None = None,
                 postproc: Callable[[TensorDictBase], TensorDictBase] | None = None):
        num_envs = len(envs)
        if num_envs < 1 or frames_per_batch < num_envs or frames_per_batch % num_envs:
            raise ValueError(f"frames_per_batch={frames_per_batch} must be a positive multiple of num_envs={num_envs}")
        self.envs = list(envs)
        self.num_envs, self.policy, self.postproc = num_envs, policy, postproc
        self._outputs = PolicyOutputs(policy)  # the TensorDict-free path of a GaussianPolicy, looked up once
        self.steps_per_env = frames_per_batch // num_envs
        self.cost_keys = tuple(cost_keys)
        space = self.envs[0].observation_space
        spaces = dict(space.spaces) if isinstance(space, gym.spaces.Dict) else {OBSERVATION_KEY: space}
        self.obs_shapes = {key: tuple(s.shape) for key, s in spaces.items()}
        self._seed = None if seed is None else int(seed)
        self._obs: dict[str, np.ndarray] | None = None  # the current observation of every env; None: reset first
        self._cost = np.zeros((len(self.cost_keys), len(self.envs)), dtype=np.float32)  # the last step's, 0 at reset
        self._traj_ids = torch.arange(num_envs)
        self._next_traj_id = num_envs

    # ------------------------------------------------------------------ seeding and snapshots
    def set_seed(self, seed: int) -> None:
        """Reset env ``i`` with ``seed + i`` before the next batch (episodes in progress are dropped)."""
        self._seed, self._obs = int(seed), None

    def _reset_all(self) -> None:
        observations = [env.reset(seed=self._env_seed(i))[0] for i, env in enumerate(self.envs)]
        self._obs = {key: np.stack([self._split(o)[key] for o in observations]) for key in self.obs_shapes}
        self._cost[:] = 0.0

    def _env_seed(self, i: int) -> int | None:
        return None if self._seed is None else self._seed + i

    def _split(self, obs: Any) -> dict[str, np.ndarray]:
        return obs if isinstance(obs, dict) else {OBSERVATION_KEY: obs}

    def state_dict(self) -> dict[str, Any] | None:
        """Every env's :func:`env_state`, the current observations and the episode ids (tensors, numbers and
        strings: a checkpoint holding them loads with ``weights_only=True``); ``None`` if an env cannot be read."""
        if self._obs is None:
            return None
        states = [env_state(env) for env in self.envs]
        if any(s is None for s in states):
            return None
        return {"envs": states, "obs": {k: torch.from_numpy(v.copy()) for k, v in self._obs.items()},
                "cost": torch.from_numpy(self._cost.copy()), "traj_ids": self._traj_ids.clone(),
                "next_traj_id": self._next_traj_id}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from :meth:`state_dict` (the envs are reset once first, as Gymnasium requires before a step)."""
        if len(state["envs"]) != self.num_envs:
            raise ValueError(f"the saved collector holds {len(state['envs'])} envs, this one {self.num_envs}")
        for i, (env, saved) in enumerate(zip(self.envs, state["envs"], strict=True)):
            env.reset(seed=self._env_seed(i))
            set_env_state(env, saved)
        self._obs = {k: v.numpy().copy() for k, v in state["obs"].items()}
        self._cost = state["cost"].numpy().copy()
        self._traj_ids, self._next_traj_id = state["traj_ids"].clone(), int(state["next_traj_id"])

    # ------------------------------------------------------------------ collection
    def __iter__(self) -> Iterator[TensorDictBase]:
        while True:
            yield self.collect()

    @torch.no_grad()
    def collect(self) -> TensorDictBase:
        """The next ``[N, T]`` batch."""
        if self._obs is None:
            self._reset_all()
        n, steps = self.num_envs, self.steps_per_env
        obs = {k: np.empty((n, steps, *shape), dtype=np.float32) for k, shape in self.obs_shapes.items()}
        next_obs = {k: np.empty_like(v) for k, v in obs.items()}
        reward = np.empty((n, steps), dtype=np.float32)
        costs = np.zeros((len(self.cost_keys), n, steps), dtype=np.float32)
        root_costs = np.empty_like(costs)  # torchrl's layout: the observation-side cost, the previous step's
        terminated = np.zeros((n, steps), dtype=bool)
        truncated = np.zeros((n, steps), dtype=bool)
        traj_ids = torch.empty(n, steps, dtype=torch.long)
        outputs: dict[str, torch.Tensor] = {}
        with set_exploration_type(ExplorationType.RANDOM):
            for t in range(steps):
                for key, value in self._obs.items():
                    obs[key][:, t] = value
                traj_ids[:, t] = self._traj_ids
                root_costs[:, :, t] = self._cost
                step_out = self._act({k: torch.from_numpy(v[:, t]) for k, v in obs.items()})
                if not outputs:
                    outputs = {k: torch.empty(n, steps, *v.shape[1:], dtype=v.dtype) for k, v in step_out.items()}
                for key, buffer in outputs.items():
                    buffer[:, t] = step_out[key]
                actions = step_out["action"].numpy()
                for i, env in enumerate(self.envs):
                    o, r, term, trunc, info = env.step(actions[i])
                    parts = self._split(o)
                    for key in self.obs_shapes:
                        next_obs[key][i, t] = parts[key]
                    reward[i, t] = r
                    for j, key in enumerate(self.cost_keys):
                        costs[j, i, t] = self._cost[j, i] = np.asarray(info[key]).reshape(-1)[0]
                    terminated[i, t], truncated[i, t] = term, trunc
                    if term or trunc:
                        parts = self._split(env.reset()[0])
                        self._cost[:, i] = 0.0
                        self._traj_ids[i] = self._next_traj_id
                        self._next_traj_id += 1
                    for key in self.obs_shapes:
                        self._obs[key][i] = parts[key]
        done = terminated | truncated
        flags = {"done": torch.from_numpy(done).unsqueeze(-1), "terminated": torch.from_numpy(terminated).unsqueeze(-1),
                 "truncated": torch.from_numpy(truncated).unsqueeze(-1)}
        nxt = {**{k: torch.from_numpy(v) for k, v in next_obs.items()}, "reward": torch.from_numpy(reward).unsqueeze(-1),
               **{key: torch.from_numpy(costs[j]).unsqueeze(-1) for j, key in enumerate(self.cost_keys)}, **flags}
        batch = TensorDict({**{k: torch.from_numpy(v) for k, v in obs.items()}, **outputs,
                            **{key: torch.from_numpy(root_costs[j]).unsqueeze(-1) for j, key in enumerate(self.cost_keys)},
                            **{k: torch.zeros_like(v) for k, v in flags.items()},
                            "next": TensorDict(nxt, batch_size=[n, steps]),
                            "collector": TensorDict({"traj_ids": traj_ids}, batch_size=[n, steps])},
                           batch_size=[n, steps])
        return batch if self.postproc is None else self.postproc(batch)

    def _act(self, observations: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The policy's outputs for one batch step: through ``sample_on_tensors`` when the policy has it (a
        :class:`~capo_rl.modules.GaussianPolicy`; the same numbers without the TensorDict round trip), else
        through a ``[N]`` TensorDict."""
        return self._outputs(observations, [self.num_envs])

    def shutdown(self) -> None:
        """Close every env."""
        for env in self.envs:
            env.close()
