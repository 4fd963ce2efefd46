"""The ultrasound world as a TorchRL ``EnvBase``: a small wrapper of the composer task (``envs/task.py``).

torchrl's ``DMControlWrapper`` accepts only ``dm_control.rl.control.Environment`` (a
``composer.Environment`` raises TypeError), so this class maps the composer timesteps itself:
observables -> entries, ``get_reward`` -> ``("next", "reward")``, the task's cost -> ``("next", "cost")``,
discount 0 -> ``terminated``, the episode-length end -> ``truncated``.

TensorDict keys (all float32): ``image`` (1 x H x W, in [0, 1]), ``force`` (3, N, measured,
probe frame, z = beam), ``force_magnitude`` (1, N), ``indentation`` (1, m), ``probe_pose`` (7:
lens position in the phantom frame, m, then quaternion w x y z), ``location`` (1, m along the
back from S1), ``peak_force`` (1, N, the largest measured force magnitude over the frame's physics
steps), ``violation`` (1, 1.0 when ``peak_force`` passed ``force_limit``, whatever ``cost_type``
is), ``cost`` (1, the task's ``get_cost``, see ``envs/task.py``); ``action`` is the force set-point (1, N); the
reward is the image quality in [0, 1]. ``done = terminated | truncated``: the key-location task
truncates after ``episode_frames``; a scan terminates at its end; a shield trip terminates.

Examples:
    >>> from torchrl.envs.utils import check_env_specs
    >>> env = SpineUltrasoundEnv(location="thoracic_2", episode_frames=3, image_shape=(32, 32))
    >>> check_env_specs(env, seed=0)
    >>> td = env.rollout(5)
    >>> td.batch_size, bool(td["next", "truncated"][-1])
    (torch.Size([3]), True)
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import ExplorationType, set_exploration_type

from capo_rl.envs.task import OBSERVATION_KEYS, POSE_SIZE, SAFETY_KEYS, TaskConfig, TaskRunner


class SpineUltrasoundEnv(EnvBase):
    """Key-location or scan episodes of the ultrasound simulator, as a TorchRL environment.

    Args:
        config: a ``TaskConfig``; keyword overrides (``location=``, ``phantom_seed=``, ...) replace its fields.
        scorer: image-quality scorer or its name (default: ``config.scorer``, the trained detector's ``P_c``).
        device: where the tensordicts live (the simulator runs on the CPU).
    """

    batch_locked = True

    def __init__(self, config: TaskConfig | None = None, scorer=None, device: str | torch.device = "cpu", **overrides):
        config = replace(config or TaskConfig(), **overrides)
        super().__init__(device=device, batch_size=torch.Size([]))
        self.task = TaskRunner(config, scorer)
        self._seed: int | None = None
        self._episode = 0
        h, w = config.image_shape
        self.observation_spec = Composite(
            image=Bounded(0.0, 1.0, shape=(1, h, w), dtype=torch.float32, device=self.device),
            force=Unbounded(shape=(3,), dtype=torch.float32, device=self.device),
            force_magnitude=Unbounded(shape=(1,), dtype=torch.float32, device=self.device),
            indentation=Unbounded(shape=(1,), dtype=torch.float32, device=self.device),
            probe_pose=Unbounded(shape=(POSE_SIZE,), dtype=torch.float32, device=self.device),
            location=Unbounded(shape=(1,), dtype=torch.float32, device=self.device),
            peak_force=Unbounded(shape=(1,), dtype=torch.float32, device=self.device),
            violation=Bounded(0.0, 1.0, shape=(1,), dtype=torch.float32, device=self.device),
            cost=Unbounded(shape=(1,), dtype=torch.float32, device=self.device),
            shape=(),
        )
        self.action_spec = Bounded(0.0, config.max_setpoint, shape=(1,), dtype=torch.float32, device=self.device)
        self.reward_spec = Bounded(0.0, 1.0, shape=(1,), dtype=torch.float32, device=self.device)
        flag = Categorical(2, shape=(1,), dtype=torch.bool, device=self.device)
        self.full_done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=())

    @property
    def config(self) -> TaskConfig:
        """The episode configuration."""
        return self.task.config

    def _tensordict(self) -> TensorDict:
        observables = self.task.observables
        data = {k: torch.as_tensor(observables[k], device=self.device) for k in (*OBSERVATION_KEYS, *SAFETY_KEYS)}
        return TensorDict(data, batch_size=())

    def reset_observables(self) -> dict[str, np.ndarray]:
        """Start the next episode (episode ``k`` after :meth:`set_seed` is seeded ``seed + k``); its observables
        (:data:`~capo_rl.envs.task.OBSERVATION_KEYS` and :data:`~capo_rl.envs.task.SAFETY_KEYS`, numpy)."""
        seed = None if self._seed is None else self._seed + self._episode
        self._episode += 1
        self.task.reset(seed=seed)
        return self.task.observables

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self.reset_observables()
        out = self._tensordict()
        false = torch.zeros(1, dtype=torch.bool, device=self.device)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy().astype(np.float64)
        reward, terminated, truncated = self.task.advance(action)
        out = self._tensordict()
        out.update({
            "reward": torch.tensor([reward], dtype=torch.float32, device=self.device),
            "terminated": torch.tensor([terminated], device=self.device),
            "truncated": torch.tensor([truncated], device=self.device),
            "done": torch.tensor([terminated or truncated], device=self.device),
        })
        return out

    def episode_collector(self, policy, frames_per_batch: int, max_steps: int | None = None,
                          action_bounds=None, postproc=None) -> EpisodeCollector:
        """This env's whole-episode batches in a plain loop (:class:`EpisodeCollector`): what torchrl's collector
        gives, faster; the trainer uses it for the env as ``make_env`` wraps it."""
        return EpisodeCollector(self, policy, frames_per_batch, max_steps, action_bounds, postproc)

    def _set_seed(self, seed: int | None):
        """Seeds the noise of every following episode (episode k uses ``seed + k``)."""
        self._seed, self._episode = seed, 0
        return seed


class DetectorReward(Transform):
    """Sets ``("next", "reward")`` to the detector's ``P_c`` from ``("next", "image")``, one batched pass.

    For batched envs: ``TransformedEnv(ParallelEnv(n, make_env_with_scorer_analytic), DetectorReward())``
    runs the network once per step on all ``n`` images in the main process instead of ``n`` single
    inferences in the workers (``envs/scoring.DetectorScorer``; ``checkpoint`` default: the shipped one).
    """

    def __init__(self, checkpoint=None):
        super().__init__(in_keys=["image"], out_keys=["reward"])
        from capo_rl.envs.imaging.scoring import DetectorScorer

        self.scorer = DetectorScorer(checkpoint)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return score_images(self.scorer, next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset


def score_images(scorer, data: TensorDictBase) -> TensorDictBase:
    """Set ``reward`` (``[..., 1]``) to the detector's ``P_c`` of ``image`` (``[..., 1, H, W]``), one batched pass."""
    images = data.get("image")
    confidence, _ = scorer.locate(images.reshape(-1, *images.shape[-2:]).detach().cpu().numpy())
    reward = torch.as_tensor(confidence, dtype=torch.float32, device=images.device)
    data.set("reward", reward.reshape(*images.shape[:-3], 1))
    return data


class BatchDetectorReward:
    """Writes ``("next", "reward")`` = ``P_c`` for a whole collected batch in one network pass.

    For a collector (``postproc=``) or ``capo-rl train batch_reward=capo_rl.envs.torchrl_env:BatchDetectorReward``,
    with the env built with ``scorer="deferred"``: the same reward as ``scorer="detector"`` at about
    half the collection time (``envs/scoring.DeferredScorer``).
    """

    def __init__(self, checkpoint=None):
        from capo_rl.envs.imaging.scoring import DetectorScorer

        self.scorer = DetectorScorer(checkpoint)

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        score_images(self.scorer, batch.get("next"))
        return batch


class EpisodeCollector:
    """Whole-episode batches of one :class:`SpineUltrasoundEnv`, stepped in a plain loop: what torchrl's
    ``Collector(env, policy, frames_per_batch, reset_at_each_iter=True)`` yields for the env behind a
    ``StepCounter(max_steps)`` and an action clip (the trainer's ``make_env``), bit for bit.

    torchrl's collector moves a TensorDict through the env's transforms, spec checks and ``step_mdp`` on every
    frame, and the policy through its TensorDict wrapper; at one env this costs about as much again as the
    simulator's frame (measured 2026-12-24 on this project's 2-core machine, lumbar_2, 100 frames per batch,
    under the same load: torchrl 0.41-0.50 s a batch, the bare ``TaskRunner`` 0.24-0.31 s). This collector steps
    the composer task directly (:meth:`~capo_rl.envs.task.TaskRunner.advance`), samples the policy on the image
    tensor (:meth:`~capo_rl.modules.GaussianPolicy.sample_on_tensors` when it has it), writes into preallocated
    arrays, and builds the batch once. It repeats torchrl's sequence exactly, so the batches are the same
    (``tests/envs/test_torchrl_env_collector.py`` compares every entry):

    * when built: one reset (torchrl's carrier) and one policy call (its probe of the policy's output keys), so
      the env's episode counter, the simulator's inverse-kinematics start and torch's random stream advance as
      they do there;
    * each batch: a reset, then ``frames_per_batch`` frames; a frame that ends an episode (terminated, truncated
      by the env or at ``max_steps``) is followed by a reset, the batch's last one too;
    * entries: the observables before the frame at the root and after it under ``"next"``, the policy's outputs
      (the sampled, unclipped ``action``), ``reward``, ``done`` / ``terminated`` / ``truncated`` (False at the
      root: every root follows a reset or a frame that did not end), ``step_count`` (0 after a reset) and
      ``("collector", "traj_ids")``, torchrl's running count: one new id per reset and per ended episode.

    Args:
        env: the env (not its ``TransformedEnv``); :meth:`SpineUltrasoundEnv.set_seed` seeds the next batch.
        policy: a TensorDict module reading one observation key and writing ``action`` (and more).
        frames_per_batch: frames per batch.
        max_steps: the ``StepCounter``'s episode cap (``None``: the env's own length only).
        action_bounds: ``(low, high)`` the env receives each action clipped to (``None``: unclipped).
        postproc: applied to each batch (``BatchDetectorReward``).
    """

    def __init__(self, env: SpineUltrasoundEnv, policy, frames_per_batch: int, max_steps: int | None = None,
                 action_bounds: tuple[torch.Tensor, torch.Tensor] | None = None, postproc=None):
        if frames_per_batch < 1:
            raise ValueError(f"frames_per_batch={frames_per_batch} must be >= 1")
        keys = list(getattr(policy, "in_keys", ()))
        if len(keys) != 1 or keys[0] not in OBSERVATION_KEYS:
            raise ValueError(f"the policy must read one observation of {OBSERVATION_KEYS}, it reads {keys}")
        self.env, self.policy, self.frames_per_batch, self.postproc = env, policy, int(frames_per_batch), postproc
        self.max_steps = max_steps
        self._bounds = None if action_bounds is None else tuple(torch.as_tensor(b, dtype=torch.float32)
                                                                 for b in action_bounds)
        self._obs_key = keys[0]
        self._fast = getattr(policy, "sample_on_tensors", None)
        self._shapes = {key: tuple(env.observation_spec[key].shape) for key in (*OBSERVATION_KEYS, *SAFETY_KEYS)}
        with torch.no_grad():  # torchrl's collector, when built: its carrier's reset and its probe of the policy
            self._act(env.reset_observables())
        self._next_traj_id = 1  # id 0 went to the carrier

    def __iter__(self):
        while True:
            yield self.collect()

    def _act(self, observables: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        obs = torch.as_tensor(observables[self._obs_key])
        out = self._fast(obs) if self._fast is not None else None
        if out is None:
            td = self.policy(TensorDict({self._obs_key: obs}, batch_size=()))
            out = {k: v for k, v in td.items(include_nested=True, leaves_only=True) if k != self._obs_key}
        return out

    def _traj_id(self) -> int:
        self._next_traj_id += 1
        return self._next_traj_id - 1

    @torch.no_grad()
    def collect(self) -> TensorDictBase:
        """The next batch, ``[frames_per_batch]`` (``postproc`` applied)."""
        n, env = self.frames_per_batch, self.env
        root = {key: np.empty((n, *shape), dtype=np.float32) for key, shape in self._shapes.items()}
        after = {key: np.empty_like(buffer) for key, buffer in root.items()}
        reward = np.empty((n, 1), dtype=np.float32)
        terminated, truncated = np.zeros((n, 1), dtype=bool), np.zeros((n, 1), dtype=bool)
        step_count, traj_ids = np.empty((n, 1), dtype=np.int64), np.empty(n, dtype=np.int64)
        outputs: dict[str, torch.Tensor] = {}
        observables, count, traj = env.reset_observables(), 0, self._traj_id()
        with set_exploration_type(ExplorationType.RANDOM):
            for t in range(n):
                for key, buffer in root.items():
                    buffer[t] = observables[key]
                step_count[t], traj_ids[t] = count, traj
                out = self._act(observables)
                if not outputs:
                    outputs = {k: torch.empty(n, *v.shape, dtype=v.dtype) for k, v in out.items()}
                for key, buffer in outputs.items():
                    buffer[t] = out[key]
                action = out["action"]
                if self._bounds is not None:  # as env_factory.ClipAction: the env gets the clipped action
                    low, high = self._bounds
                    action = torch.maximum(torch.minimum(action, high.to(action)), low.to(action))
                r, ended, cut = env.task.advance(action.detach().cpu().numpy().astype(np.float64))
                observables, count = env.task.observables, count + 1
                cut = cut or (self.max_steps is not None and count >= self.max_steps)
                for key, buffer in after.items():
                    buffer[t] = observables[key]
                reward[t], terminated[t], truncated[t] = r, ended, cut
                if ended or cut:
                    observables, count, traj = env.reset_observables(), 0, self._traj_id()
        flags = {"done": terminated | truncated, "terminated": terminated, "truncated": truncated}
        nxt = TensorDict({**{k: torch.from_numpy(v) for k, v in after.items()}, "reward": torch.from_numpy(reward),
                          "step_count": torch.from_numpy(step_count + 1),
                          **{k: torch.from_numpy(v) for k, v in flags.items()}}, batch_size=[n])
        batch = TensorDict({**{k: torch.from_numpy(v) for k, v in root.items()}, **outputs,
                            "step_count": torch.from_numpy(step_count),
                            **{k: torch.zeros(n, 1, dtype=torch.bool) for k in flags},
                            "next": nxt, "collector": TensorDict({"traj_ids": torch.from_numpy(traj_ids)}, batch_size=[n])},
                           batch_size=[n])
        return batch if self.postproc is None else self.postproc(batch)

    def shutdown(self) -> None:
        """Nothing to release (the env is the caller's); torchrl's collector interface."""


def make_key_location_env(location: str = "lumbar_1", **overrides) -> SpineUltrasoundEnv:
    """Factory for ``capo-rl train --env capo_rl.envs.torchrl_env:make_key_location_env``."""
    return SpineUltrasoundEnv(location=location, **overrides)
