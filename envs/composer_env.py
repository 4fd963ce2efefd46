"""The ultrasound world as a dm_control composer environment, for dm_control users.

The composer task drives the same ``UltrasoundSim``: composer compiles the scene's arena, the
simulator binds to that physics, ``before_step`` takes the force set-point, ``before_substep``
runs one control cycle (dm_control's ``Physics.step`` leaves the state after ``mj_step1``, as
the simulator's own loop does), and ``after_step`` forms the image. Observables: ``image``,
``force``, ``indentation``, ``probe_pose``; reward: the scorer's image quality.

Examples:
    >>> env = make_composer_env(TaskConfig(location="thoracic_2", episode_frames=2, image_shape=(32, 32)))
    >>> ts = env.reset()
    >>> ts = env.step(np.array([2.0]))
    >>> sorted(ts.observation), 0.0 <= ts.reward <= 1.0
    (['image', 'indentation', 'measured_force', 'probe_pose'], True)
"""

from __future__ import annotations

import numpy as np
from dm_control import composer
from dm_control.composer.observation import observable
from dm_env import specs

from .task import SpineTask, TaskConfig


class SpineUltrasoundTask(composer.Task):
    """Key-location episodes (``TaskConfig``) as a composer task; the action is the force set-point (N)."""

    def __init__(self, config: TaskConfig | None = None, scorer=None):
        config = config or TaskConfig()
        if config.task != "key_location":
            raise ValueError(f"task={config.task!r}: the composer interface runs key_location episodes")
        self._task = SpineTask(config, scorer)
        self._sim = self._task.sim
        self.set_timesteps(control_timestep=self._sim.frame_period, physics_timestep=self._sim.dt)
        # composer calls the observables once while it compiles: give them a frame to read
        self._frame = self._sim.reset(location=config.location, force=config.initial_force)
        self._observables = {
            "image": observable.Generic(lambda physics: self._frame.image[None].astype(np.float32)),
            "measured_force": observable.Generic(lambda physics: self._frame.force.astype(np.float32)),
            "indentation": observable.Generic(lambda physics: np.array([self._frame.indentation], np.float32)),
            "probe_pose": observable.Generic(lambda physics: np.concatenate(
                [self._frame.probe_position, self._frame.probe_quaternion]).astype(np.float32)),
        }
        for obs in self._observables.values():
            obs.enabled = True

    @property
    def root_entity(self):
        return self._sim.arena

    @property
    def task_observables(self):
        return self._observables

    def action_spec(self, physics):
        return specs.BoundedArray((1,), np.float64, 0.0, self._task.config.max_setpoint, name="force_setpoint")

    def initialize_episode(self, physics, random_state):
        self._sim.bind(physics)
        self._frame = self._sim.reset(location=self._task.config.location, force=self._task.config.initial_force,
                                      seed=int(random_state.randint(2 ** 31)))
        self._frames = 0

    def before_step(self, physics, action, random_state):
        self._sim.begin_frame(float(np.asarray(action).reshape(-1)[0]))

    def before_substep(self, physics, action, random_state):
        self._sim.control()

    def after_step(self, physics, random_state):
        self._frame = self._sim.end_frame()
        self._frames += 1

    def get_reward(self, physics):
        return float(self._task.scorer.score(self._frame.bmode))

    def should_terminate_episode(self, physics):
        return bool(self._frame.shield_tripped) or self._frames >= self._task.config.episode_frames

    def get_discount(self, physics):
        return 0.0 if self._frame.shield_tripped else 1.0


def make_composer_env(config: TaskConfig | None = None, scorer=None, random_state: int = 0) -> composer.Environment:
    """A ``composer.Environment`` over ``SpineUltrasoundTask``."""
    return composer.Environment(SpineUltrasoundTask(config, scorer), random_state=random_state,
                                strip_singleton_obs_buffer_dim=True)
