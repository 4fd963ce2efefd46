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

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        seed = None if self._seed is None else self._seed + self._episode
        self._episode += 1
        self.task.reset(seed=seed)
        out = self._tensordict()
        false = torch.zeros(1, dtype=torch.bool, device=self.device)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy().astype(np.float64)
        _, reward, _, terminated, truncated, _ = self.task.step(action)
        out = self._tensordict()
        out.update({
            "reward": torch.tensor([reward], dtype=torch.float32, device=self.device),
            "terminated": torch.tensor([terminated], device=self.device),
            "truncated": torch.tensor([truncated], device=self.device),
            "done": torch.tensor([terminated or truncated], device=self.device),
        })
        return out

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


def make_key_location_env(location: str = "lumbar_1", **overrides) -> SpineUltrasoundEnv:
    """Factory for ``capo-rl train --env capo_rl.envs.torchrl_env:make_key_location_env``."""
    return SpineUltrasoundEnv(location=location, **overrides)
