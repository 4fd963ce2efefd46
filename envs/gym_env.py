"""The ultrasound world as Gymnasium environments, with Safety-Gymnasium conventions.

Registered on ``import capo_rl.envs``:

- ``capo_rl/SpineKeyLocation-v0``: hold one key location; action = force set-point (N), shape
  (1,); 20 frames per episode by default (``gymnasium.make(..., max_episode_steps=T)`` changes it).
- ``capo_rl/SpineScan-v0``: slide from the sacrum to the upper thoracic spine at 0.003 m/s; the
  episode terminates at the end of the back.

``info`` carries ``cost`` (Safety-Gymnasium's key), ``force`` (measured magnitude, N) and
``indentation`` (m), and more (see ``SpineUltrasoundTask.info`` in ``envs/task.py``). Keyword arguments of ``gymnasium.make``
are ``TaskConfig`` fields: ``location``, ``phantom_seed``, ``force_limit``, ``cost_type``, ...

Examples:
    >>> import gymnasium
    >>> import capo_rl.envs  # registers the ids
    >>> env = gymnasium.make("capo_rl/SpineKeyLocation-v0", location="lumbar_2", image_shape=(32, 32))
    >>> obs, info = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = env.step(np.array([3.0], dtype=np.float32))
    >>> sorted(k for k in ("cost", "force", "indentation") if k in info), env.action_space.shape
    (['cost', 'force', 'indentation'], (1,))
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from capo_rl.envs.task import POSE_SIZE, TaskConfig, TaskRunner

KEY_LOCATION_ID = "capo_rl/SpineKeyLocation-v0"
SCAN_ID = "capo_rl/SpineScan-v0"
KEY_LOCATION_FRAMES = 20
"""Default key-location episode length (images)."""
SCAN_FRAME_LIMIT = 4200
"""Safety time limit on a scan: the nominal 0.485 m at 3 mm/s is 4042 frames at 25 frames/s."""


class SpineUltrasoundGymEnv(gym.Env):
    """Gymnasium interface over the composer task (``envs/task.py``; episode length set by Gymnasium's ``TimeLimit``)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(self, task: str = "key_location", render_mode: str | None = None, scorer=None, **config):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} is not one of (None, 'rgb_array')")
        # the TimeLimit wrapper ends key-location episodes; the task itself never truncates here
        self.task = TaskRunner(TaskConfig(task=task, episode_frames=2 ** 31 - 1, **config), scorer)
        cfg = self.task.config
        h, w = cfg.image_shape
        inf = np.inf
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0.0, 1.0, (1, h, w), np.float32),
            "force": spaces.Box(-inf, inf, (3,), np.float32),
            "force_magnitude": spaces.Box(0.0, inf, (1,), np.float32),
            "indentation": spaces.Box(-inf, inf, (1,), np.float32),
            "probe_pose": spaces.Box(-inf, inf, (POSE_SIZE,), np.float32),
            "location": spaces.Box(-inf, inf, (1,), np.float32),
        })
        self.action_space = spaces.Box(0.0, cfg.max_setpoint, (1,), np.float32)
        self.render_mode = render_mode
        self._last_image = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        noise_seed = int(self.np_random.integers(2 ** 31))
        obs, info = self.task.reset(seed=noise_seed)
        self._last_image = obs["image"]
        return obs, info

    def step(self, action):
        obs, reward, cost, terminated, truncated, info = self.task.step(action)
        self._last_image = obs["image"]
        return obs, reward, terminated, truncated, info

    def render(self):
        """The last B-mode image as an RGB uint8 array (H, W, 3)."""
        if self._last_image is None:
            return None
        grey = (np.clip(self._last_image[0], 0.0, 1.0) * 255).astype(np.uint8)
        return np.repeat(grey[..., None], 3, axis=-1)


def register() -> None:
    """Register both ids (idempotent)."""
    entry = f"{__name__}:SpineUltrasoundGymEnv"
    if KEY_LOCATION_ID not in gym.registry:
        gym.register(KEY_LOCATION_ID, entry_point=entry, kwargs={"task": "key_location"},
                     max_episode_steps=KEY_LOCATION_FRAMES)
    if SCAN_ID not in gym.registry:
        gym.register(SCAN_ID, entry_point=entry, kwargs={"task": "scan"}, max_episode_steps=SCAN_FRAME_LIMIT)
