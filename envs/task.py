"""The ultrasound world as a dm_control composer task: the single source of episodes, reward and cost.

:class:`SpineUltrasoundTask` (a ``composer.Task``) owns the simulator and defines both tasks; the
dm_control environment is ``make_composer_env``; :class:`TaskRunner` runs that environment with a
Gymnasium-style ``reset``/``step`` and is what the TorchRL env (``envs/torchrl_env.py``) and the
Gymnasium ids (``envs/gym_env.py``) wrap, so every interface sees the same frames.

- ``key_location``: the probe rests on one of six key locations (``lumbar_1..3``,
  ``thoracic_1..3``); each step the action is the force set-point (N) for one image frame; the
  episode is ``episode_frames`` images (then truncated: a time limit, not a terminal state).
- ``scan``: the probe slides caudo-cranially at 0.003 m/s from the sacrum to the upper thoracic
  spine (``scan_start`` .. ``scan_end``, m along the back), the action is the force set-point per
  frame (a policy, or a profile through ``ForceProfilePolicy``); reaching the end terminates.
  ``record_scan=True`` keeps every frame's image and probe pose (for 3-D reconstruction).
  ``planner="detector"`` (default, the paper's) steers the probe on the detector's located process
  (``envs/physics/steering.py``): each frame's ``P_c`` and point feed the tracker, and ``info`` says
  whether the process is lost (``planner_lost``); ``planner="truth"`` steers on the true tip (an
  ablation). ``tracking_noise=True`` (default) records the poses a robot's kinematics would report
  (``TRACKING_POSITION_SIGMA_M``, ``TRACKING_ROTATION_SIGMA_DEG``), not the true ones, for the
  reconstruction; the true ones are kept as ``true_probe_position`` / ``true_probe_quaternion``.

Per step: ``reward`` is the image quality from the scorer (``P_c`` in [0, 1]); ``cost`` is the
constraint cost: with ``cost_type="violation"`` (default, the Safety-Gymnasium convention) 1.0
when the measured force magnitude passed ``cost_threshold`` (default: ``force_limit``) at any physics
step of the frame, else 0.0 (a threshold below the limit makes the cost count near-misses, which a
learner sees before real violations); with ``cost_type="force"`` the measured force magnitude (N) at the frame's end, for a
constraint on the expected force as in the paper's eq. 2. A shield trip (measured force above the
hard limit) terminates the episode.

The composer timestep's observation carries the cost too (``cost``, and ``peak_force`` and
``violation``), and the task's ``get_cost`` returns it, beside composer's ``get_reward``. A frame that
ends an episode by its length is a truncation (discount 1), a shield trip or the end of a scan a
termination (discount 0).

Examples:
    >>> env = make_composer_env(TaskConfig(location="thoracic_2", episode_frames=2, image_shape=(32, 32)))
    >>> ts = env.reset()
    >>> ts = env.step(np.array([2.0]))
    >>> 0.0 <= ts.reward <= 1.0, float(ts.observation["cost"][0]), env.task.get_cost(env.physics)
    (True, 0.0, 0.0)
    >>> ts = env.step(np.array([2.0]))
    >>> ts.last(), ts.discount  # two frames: the episode is truncated, not terminated
    (True, 1.0)

    The same world with Gymnasium-style tuples (what the TorchRL and Gymnasium envs wrap):

    >>> runner = TaskRunner(TaskConfig(location="thoracic_2", episode_frames=3, image_shape=(32, 32)))
    >>> obs, info = runner.reset(seed=0)
    >>> obs["image"].shape, round(info["force"], 1)
    ((1, 32, 32), 0.5)
    >>> obs, reward, cost, terminated, truncated, info = runner.step(2.0)
    >>> 0.0 <= reward <= 1.0, cost, terminated, truncated
    (True, 0.0, False, False)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import mujoco
import numpy as np
from dm_control import composer
from dm_control.composer.observation import observable
from dm_env import specs

from capo_rl.envs.analysis.reconstruction import pixel_to_phantom
from capo_rl.envs.imaging.scoring import SCORERS, DetectorScorer, make_scorer
from capo_rl.envs.physics.contact import HALF_COUPLING_PRESSURE_PA
from capo_rl.envs.physics.control import DEFAULT_HARD_LIMIT_N, DEFAULT_MAX_SETPOINT_N, SCAN_SPEED_M_PER_S, ForceShield
from capo_rl.envs.physics.phantom import KEY_LOCATIONS, Phantom
from capo_rl.envs.physics.tissue import DEFAULT_MEAN_STIFFNESS
from capo_rl.envs.simulator import Frame, UltrasoundSim

TASKS = ("key_location", "scan")
PLANNERS = ("detector", "truth")
TRACKING_POSITION_SIGMA_M = 1.0e-4
"""Per-axis error (m) of a recorded lens position: the UFACTORY xArm 6's +-0.1 mm repeatability
(datasheet), taken as a standard deviation, drawn independently per frame."""
TRACKING_ROTATION_SIGMA_DEG = 0.1
"""Per-axis error (deg) of a recorded lens orientation (assumption: 0.1 mm of joint-level error over the
~0.1-0.2 m from the wrist to the lens is 0.03-0.06 deg; 0.1 deg leaves margin for the probe's mounting)."""
COST_TYPES = ("violation", "force")
DEFAULT_FORCE_LIMIT_N = 10.0
"""The learning constraint of the paper's experiment (Sec. VI-B: forces kept under 10 N)."""
INITIAL_FORCE_N = 0.5
"""The paper's initial policy force (Sec. VI-B starts learning at 0.5 N)."""
POSE_SIZE = 7
"""probe_pose = lens position (3, m, phantom frame) + orientation quaternion (4, w x y z)."""


@dataclass(frozen=True)
class TaskConfig:
    """Everything that defines an episode (validated on construction)."""

    task: str = "key_location"
    location: str = "lumbar_1"
    episode_frames: int = 20
    phantom_seed: int | None = None
    force_limit: float = DEFAULT_FORCE_LIMIT_N
    cost_type: str = "violation"
    cost_threshold: float | None = None
    """Force (N) above which a frame costs 1 with ``cost_type="violation"``; None = ``force_limit``."""
    initial_force: float = INITIAL_FORCE_N
    image_shape: tuple[int, int] = (128, 128)
    mean_stiffness: float = DEFAULT_MEAN_STIFFNESS
    half_coupling_pressure: float = HALF_COUPLING_PRESSURE_PA
    """Contact pressure (Pa) at which the round-trip coupling is 0.5; with ``mean_stiffness`` the world's two
    calibrated constants (``docs/facts.md``), varied by the sensitivity benchmarks."""
    max_setpoint: float = DEFAULT_MAX_SETPOINT_N
    hard_limit: float = DEFAULT_HARD_LIMIT_N
    scan_start: float | None = None
    """Scan start (m from S1); default S1."""
    scan_end: float | None = None
    """Scan end (m from S1); default T1."""
    scan_speed: float = SCAN_SPEED_M_PER_S
    record_scan: bool = False
    scorer: str = "detector"
    """Reward: ``"detector"``, the trained detector's confidence P_c (the paper's reward), or
    ``"analytic"``, the ground-truth echo-contrast stand-in (``envs/imaging/scoring.py``)."""
    planner: str = "detector"
    """How a scan steers laterally: on the detector's located process (the paper's) or on the truth."""
    tracking_noise: bool = True
    """Record the lens poses with the robot's tracking error (see the module docstring)."""

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"task={self.task!r} is not one of {TASKS}")
        if self.location not in KEY_LOCATIONS:
            raise ValueError(f"location={self.location!r} is not one of {sorted(KEY_LOCATIONS)}")
        if self.scorer not in SCORERS:
            raise ValueError(f"scorer={self.scorer!r} is not one of {SCORERS}")
        if self.planner not in PLANNERS:
            raise ValueError(f"planner={self.planner!r} is not one of {PLANNERS}")
        if self.cost_type not in COST_TYPES:
            raise ValueError(f"cost_type={self.cost_type!r} is not one of {COST_TYPES}")
        if not (isinstance(self.episode_frames, int) and self.episode_frames >= 1):
            raise ValueError(f"episode_frames={self.episode_frames!r} must be a positive integer")
        for name in ("force_limit", "max_setpoint", "hard_limit", "scan_speed", "mean_stiffness", "half_coupling_pressure"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}={value!r} must be a positive finite number")
        if self.cost_threshold is not None and not (math.isfinite(self.cost_threshold) and self.cost_threshold > 0):
            raise ValueError(f"cost_threshold={self.cost_threshold!r} must be a positive finite force (N) or None")
        if not (math.isfinite(self.initial_force) and 0 < self.initial_force <= self.max_setpoint):
            raise ValueError(f"initial_force={self.initial_force!r} must lie in (0, max_setpoint={self.max_setpoint}] N")
        if len(self.image_shape) != 2 or min(self.image_shape) < 8:
            raise ValueError(f"image_shape={self.image_shape!r} must be (H, W) with both >= 8")
        if self.task == "scan" and self.planner == "detector" and any(v % 32 for v in self.image_shape):
            raise ValueError(f"image_shape={self.image_shape!r}: the detector-steered planner needs H and W multiples of "
                             "32 (the detector's input); use planner='truth' for other sizes")

    @property
    def violation_threshold(self) -> float:
        """Force (N) above which a frame costs 1 with ``cost_type="violation"``: ``cost_threshold``, else ``force_limit``."""
        return self.force_limit if self.cost_threshold is None else self.cost_threshold


OBSERVATION_KEYS = ("image", "force", "force_magnitude", "indentation", "probe_pose", "location")
"""What a policy may observe, in every interface: the image and the robot's own readings."""
SAFETY_KEYS = ("peak_force", "violation", "cost")
"""Per-frame safety signals, observables too: the largest measured force over the frame's physics
steps (N), 1.0 when it passed ``force_limit``, and the constraint cost (``TaskConfig.cost_type``)."""
_DRAW_SEED = object()
"""No noise seed was given for the next episode: draw one from composer's ``random_state``."""


SHARED_PHANTOMS = 8
"""Phantoms a process keeps (:func:`shared_phantom`; 11 MB each): a reproduce sweep uses four (the nominal one and
three Cobb variants)."""
_PHANTOMS: dict[int | None, Phantom] = {}


def shared_phantom(phantom_seed: int | None = None) -> Phantom:
    """``Phantom(phantom_seed=...)``, built once per process and seed (the :data:`SHARED_PHANTOMS` latest kept): its
    geometry is fixed at construction and only read after, and a sweep worker builds a task per run and scan (0.16 s
    each for the bone tables: measured 2026-12-24 on this 2-core machine under load)."""
    if phantom_seed not in _PHANTOMS:
        if len(_PHANTOMS) >= SHARED_PHANTOMS:
            del _PHANTOMS[next(iter(_PHANTOMS))]
        _PHANTOMS[phantom_seed] = Phantom(phantom_seed=phantom_seed)
    return _PHANTOMS[phantom_seed]


class SpineUltrasoundTask(composer.Task):
    """Key-location or scan episodes (``TaskConfig``) as a composer task; the action is the force set-point (N).

    Args:
        config: the episode definition.
        scorer: an image-quality scorer with ``score(bmode) -> float``, or a scorer's name (it then
            replaces ``config.scorer``); default ``make_scorer(config.scorer)``.
    """

    def __init__(self, config: TaskConfig | None = None, scorer=None):
        config = config or TaskConfig()
        if isinstance(scorer, str):
            config, scorer = replace(config, scorer=scorer), None
        self.config = config
        self.phantom = shared_phantom(config.phantom_seed)
        shield = ForceShield(max_setpoint=config.max_setpoint, hard_limit=config.hard_limit)
        steer = config.task == "scan" and config.planner == "detector"
        self.sim = UltrasoundSim(self.phantom, mean_stiffness=config.mean_stiffness, image_shape=config.image_shape,
                                 shield=shield, steer_on_detections=steer,
                                 half_coupling_pressure=config.half_coupling_pressure)
        self.scorer = make_scorer(config.scorer) if scorer is None else scorer
        self.locator = None
        """The detector the planner steers on (the scorer itself when it is the detector), or None."""
        if steer:
            self.locator = self.scorer if isinstance(self.scorer, DetectorScorer) else DetectorScorer()
        self._detection = (math.nan, False)
        self.set_timesteps(control_timestep=self.sim.frame_period, physics_timestep=self.sim.dt)
        self.record: dict[str, list] = {key: [] for key in RECORD_KEYS}
        self._next_seed = _DRAW_SEED
        self._frame = self._reset_sim(seed=None)  # composer reads every observable once while it compiles
        self._reward, self._cost = 0.0, 0.0
        self._observables = {name: observable.Generic(getter) for name, getter in self._observable_getters().items()}
        for obs in self._observables.values():
            obs.enabled = True

    # ----- composer.Task --------------------------------------------------------------------------
    @property
    def root_entity(self):
        return self.sim.arena

    @property
    def task_observables(self):
        return self._observables

    def action_spec(self, physics):
        return specs.BoundedArray((1,), np.float64, 0.0, self.config.max_setpoint, name="force_setpoint")

    def initialize_episode(self, physics, random_state):
        self.sim.bind(physics)  # composer's own compiled copy of the arena (a few name lookups)
        seed = self._next_seed
        if seed is _DRAW_SEED:
            seed = int(random_state.randint(2 ** 31))
        self._next_seed = _DRAW_SEED
        self._frame = self._reset_sim(seed)
        self._reward, self._cost = 0.0, 0.0
        self._detection = (math.nan, False)
        self._pose_rng = np.random.default_rng([0x7AC, 0 if seed is None else seed])
        for values in self.record.values():
            values.clear()

    def before_step(self, physics, action, random_state):
        self.sim.begin_frame(float(np.asarray(action, dtype=float).reshape(-1)[0]))

    def before_substep(self, physics, action, random_state):
        self.sim.control()

    def after_step(self, physics, random_state):
        frame = self._frame = self.sim.end_frame()
        self.frames += 1
        pc = self._steer(frame)
        self._reward = pc if self.locator is self.scorer else float(self.scorer.score(frame.bmode))  # one inference for both
        self._cost = frame_cost(frame, self.config)
        if self.config.record_scan:
            self._record(frame)

    def get_reward(self, physics) -> float:
        """The image quality of the last frame (the scorer's ``P_c`` in [0, 1])."""
        return self._reward

    def get_cost(self, physics) -> float:
        """The constraint cost of the last frame (the Safety-Gymnasium ``cost``; see ``TaskConfig.cost_type``)."""
        return self._cost

    def should_terminate_episode(self, physics) -> bool:
        return self.terminated or self.truncated

    def get_discount(self, physics) -> float:
        return 0.0 if self.terminated else 1.0

    # ----- episode state ------------------------------------------------------------------------------
    def set_episode_seed(self, seed: int | None) -> None:
        """Seed the sensor and image noise of the next episode (``None``: continue the current noise
        stream); without a call, the next reset draws a seed from composer's ``random_state``."""
        self._next_seed = seed

    @property
    def terminated(self) -> bool:
        """The episode reached a terminal state: a shield trip, or the end of a scan."""
        return bool(self._frame.shield_tripped) or (self.config.task == "scan" and self.sim.planner.finished)

    @property
    def truncated(self) -> bool:
        """A key-location episode reached ``episode_frames`` (a time limit, not a terminal state)."""
        return (not self.terminated) and self.config.task == "key_location" and self.frames >= self.config.episode_frames

    @property
    def scan_range(self) -> tuple[float, float]:
        """Where a scan starts and ends (m from S1)."""
        cfg = self.config
        start = 0.0 if cfg.scan_start is None else cfg.scan_start
        end = self.phantom.length if cfg.scan_end is None else cfg.scan_end
        if not (0.0 <= start < end <= self.phantom.length):
            raise ValueError(f"scan range [{start}, {end}] m must lie inside [0, {self.phantom.length:.3f}] m, start < end")
        return start, end

    @property
    def last_frame(self) -> Frame:
        """The last frame, ground truth included (``Frame.bmode`` holds the true tip): for diagnostics and
        benchmarks, never for a policy."""
        return self._frame

    def info(self) -> dict:
        """The last frame's diagnostics (Safety-Gymnasium's ``info``: ``cost`` and more)."""
        frame, b = self._frame, self._frame.bmode
        return {
            "cost": self._cost,
            "force": float(np.linalg.norm(frame.force)),
            "indentation": float(frame.indentation),
            "contact_force": float(frame.contact_force),
            "max_force": float(frame.max_measured_force),
            "setpoint": float(frame.setpoint),
            "shield_clamped": bool(frame.shield_clamped),
            "shield_tripped": bool(frame.shield_tripped),
            "coupled_fraction": float(b.coupled_fraction) if b is not None else float("nan"),
            "level": self.phantom.nearest_level(frame.location),
            "tracking_error_mm": 1e3 * float(frame.tracking_error),
            "detection_pc": self._detection[0],
            "planner_lost": self._detection[1],
        }

    def scan_record(self) -> dict[str, np.ndarray]:
        """The recorded frames as arrays: images (N, H, W), probe poses, forces, set-points, locations."""
        return {k: np.asarray(v) for k, v in self.record.items()}

    # ----- internals ----------------------------------------------------------------------------------
    def _reset_sim(self, seed: int | None) -> Frame:
        cfg = self.config
        self.frames = 0
        if cfg.task == "key_location":
            frame = self.sim.reset(location=cfg.location, force=cfg.initial_force, seed=seed)
        else:
            start, end = self.scan_range
            frame = self.sim.reset(y=start, force=cfg.initial_force, speed=cfg.scan_speed, y_end=end, seed=seed)
        if frame.bmode is None:  # reset observes without advancing: form its image now
            raise RuntimeError("the simulator was built without imaging")
        return frame

    def _observable_getters(self) -> dict:
        limit = self.config.force_limit

        def array(value) -> np.ndarray:
            return np.array([value], dtype=np.float32)

        return {
            "image": lambda physics: self._frame.image[None].astype(np.float32),
            "force": lambda physics: self._frame.force.astype(np.float32),
            "force_magnitude": lambda physics: array(np.linalg.norm(self._frame.force.astype(np.float32))),
            "indentation": lambda physics: array(self._frame.indentation),
            "probe_pose": lambda physics: np.concatenate(
                [self._frame.probe_position, self._frame.probe_quaternion]).astype(np.float32),
            "location": lambda physics: array(self._frame.location),
            "peak_force": lambda physics: array(self._frame.max_measured_force),
            "violation": lambda physics: array(float(self._frame.max_measured_force > limit)),
            "cost": lambda physics: array(self._cost),
        }

    def _steer(self, frame: Frame) -> float:
        """Feed the detector's located process to the planner's tracker; its ``P_c`` (NaN when not steering)."""
        if self.locator is None or self.sim.tracker is None:
            return math.nan
        confidence, points = self.locator.locate(frame.image[None])
        pc, (row, col) = float(confidence[0]), (float(v) for v in points[0])
        point = pixel_to_phantom(frame.probe_position, frame.probe_quaternion, row, col, frame.image.shape)
        self.sim.tracker.update(frame.location, point, pc)
        self._detection = (pc, self.sim.tracker.lost)
        return pc

    def _record(self, frame: Frame) -> None:
        position, quaternion = frame.probe_position, frame.probe_quaternion
        if self.config.tracking_noise:
            position, quaternion = tracked_pose(position, quaternion, self._pose_rng)
        self.record["image"].append(frame.image)
        self.record["probe_position"].append(position)
        self.record["probe_quaternion"].append(quaternion)
        self.record["true_probe_position"].append(frame.probe_position)
        self.record["true_probe_quaternion"].append(frame.probe_quaternion)
        self.record["tracking_error"].append(frame.tracking_error)
        self.record["pc"].append(self._detection[0])
        self.record["planner_lost"].append(self._detection[1])
        self.record["force"].append(float(np.linalg.norm(frame.force)))
        self.record["setpoint"].append(frame.setpoint)
        self.record["location"].append(frame.location)


RECORD_KEYS = ("image", "probe_position", "probe_quaternion", "force", "setpoint", "location", "true_probe_position",
               "true_probe_quaternion", "tracking_error", "pc", "planner_lost")
"""What ``record_scan`` keeps per frame (``pc`` / ``planner_lost``: the planner's detection, NaN / False
without one; ``tracking_error``: ``Frame.tracking_error``, m)."""


def tracked_pose(position: np.ndarray, quaternion: np.ndarray, rng: np.random.Generator,
                 position_sigma: float = TRACKING_POSITION_SIGMA_M,
                 rotation_sigma_deg: float = TRACKING_ROTATION_SIGMA_DEG) -> tuple[np.ndarray, np.ndarray]:
    """A lens pose as the robot reports it: Gaussian position error, and a rotation by a Gaussian rotation vector.

    >>> p, q = tracked_pose(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.random.default_rng(0))
    >>> bool(np.abs(p).max() < 5e-4), round(float(np.linalg.norm(q)), 12)
    (True, 1.0)
    """
    noisy_position = np.asarray(position, dtype=float) + rng.normal(0.0, position_sigma, 3)
    rotvec = np.radians(rng.normal(0.0, rotation_sigma_deg, 3))
    angle = float(np.linalg.norm(rotvec))
    dq, q = np.zeros(4), np.zeros(4)
    mujoco.mju_axisAngle2Quat(dq, rotvec / max(angle, 1e-300), angle)
    mujoco.mju_mulQuat(q, dq, np.asarray(quaternion, dtype=float))  # a world-frame perturbation of the pose
    return noisy_position, q / np.linalg.norm(q)


def frame_cost(frame: Frame, config: TaskConfig) -> float:
    """A frame's constraint cost: 1.0 if its peak measured force passed the violation threshold
    (``cost_type="violation"``), or the measured force magnitude at its end (``"force"``)."""
    if config.cost_type == "violation":
        return float(frame.max_measured_force > config.violation_threshold)
    return float(np.linalg.norm(frame.force))


def make_composer_env(config: TaskConfig | None = None, scorer=None, random_state: int | None = 0) -> composer.Environment:
    """A ``composer.Environment`` over :class:`SpineUltrasoundTask` (observations without a buffer dimension).

    The task never edits its MJCF model between episodes (a reset moves the probe and reseeds the noise in the
    compiled physics), so composer is told not to recompile it on every reset: 4.9 ms a reset instead of 38 ms,
    the same frames (measured on this project's 2-core machine, lumbar_2; ``tests/envs/test_task.py`` checks
    that episodes after a reset are those of a fresh env).
    """
    return composer.Environment(SpineUltrasoundTask(config, scorer), random_state=random_state,
                                strip_singleton_obs_buffer_dim=True, recompile_mjcf_every_episode=False)


class TaskRunner:
    """Runs the composer environment with Gymnasium-style tuples: the one path from the world to every interface.

    Args:
        config, scorer: as :class:`SpineUltrasoundTask`.
    """

    def __init__(self, config: TaskConfig | None = None, scorer=None):
        self.env = make_composer_env(config, scorer)
        self.task: SpineUltrasoundTask = self.env.task
        self.observables: dict[str, np.ndarray] = {}
        """Every observable of the last timestep: the policy's (:data:`OBSERVATION_KEYS`) and :data:`SAFETY_KEYS`."""

    @property
    def config(self) -> TaskConfig:
        return self.task.config

    @property
    def sim(self) -> UltrasoundSim:
        return self.task.sim

    @property
    def phantom(self) -> Phantom:
        return self.task.phantom

    @property
    def scorer(self):
        return self.task.scorer

    @property
    def last_frame(self) -> Frame:
        """See :attr:`SpineUltrasoundTask.last_frame`."""
        return self.task.last_frame

    @property
    def scan_range(self) -> tuple[float, float]:
        """See :attr:`SpineUltrasoundTask.scan_range`."""
        return self.task.scan_range

    def reset(self, seed: int | None = None) -> tuple[dict, dict]:
        """Start an episode; ``seed`` reseeds the sensor and image noise (``None``: the noise continues)."""
        self.task.set_episode_seed(seed)
        timestep = self.env.reset()
        return self._observation(timestep), self.task.info()

    def step(self, setpoint: float) -> tuple[dict, float, float, bool, bool, dict]:
        """One frame at force ``setpoint`` (N): observation, reward, cost, terminated, truncated, info."""
        reward, terminated, truncated = self.advance(setpoint)
        info = self.task.info()
        info["score"] = reward
        return ({k: self.observables[k] for k in OBSERVATION_KEYS}, reward, float(info["cost"]), terminated,
                truncated, info)

    def advance(self, setpoint: float) -> tuple[float, bool, bool]:
        """:meth:`step` without building its observation and ``info`` dicts: reward, terminated, truncated; the
        frame's observables are in :attr:`observables` (what the TorchRL env and its collector read)."""
        timestep = self.env.step(np.asarray(setpoint, dtype=np.float64).reshape(-1)[:1])
        self.observables = dict(timestep.observation)
        terminated = timestep.last() and timestep.discount == 0.0
        return float(timestep.reward), bool(terminated), bool(timestep.last() and not terminated)

    def scan_record(self) -> dict[str, np.ndarray]:
        """See :meth:`SpineUltrasoundTask.scan_record`."""
        return self.task.scan_record()

    def _observation(self, timestep) -> dict[str, np.ndarray]:
        self.observables = dict(timestep.observation)
        return {k: self.observables[k] for k in OBSERVATION_KEYS}
