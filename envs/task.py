"""The two tasks on the simulator, as one episode logic that every env interface shares.

- ``key_location``: the probe rests on one of six key locations (``lumbar_1..3``,
  ``thoracic_1..3``); each step the action is the force set-point (N) for one image frame; the
  episode is ``episode_frames`` images (then truncated: a time limit, not a terminal state).
- ``scan``: the probe slides caudo-cranially at 0.003 m/s from the sacrum to the upper thoracic
  spine (``scan_start`` .. ``scan_end``, m along the back), the action is the force set-point per
  frame (a policy, or a profile through ``ForceProfilePolicy``); reaching the end terminates.
  ``record_scan=True`` keeps every frame's image and probe pose (for 3-D reconstruction).

Per step: ``reward`` is the image quality from the scorer (``P_c`` in [0, 1]); ``cost`` is the
constraint cost: with ``cost_type="violation"`` (default, the Safety-Gymnasium convention) 1.0
when the measured force magnitude passed ``cost_threshold`` (default: ``force_limit``) at any physics
step of the frame, else 0.0 (a threshold below the limit makes the cost count near-misses, which a
learner sees before real violations); with ``cost_type="force"`` the measured force magnitude (N) at the frame's end, for a
constraint on the expected force as in the paper's eq. 2. A shield trip (measured force above the
hard limit) terminates the episode.

Examples:
    >>> task = SpineTask(TaskConfig(location="thoracic_2", episode_frames=3, image_shape=(32, 32)))
    >>> obs, info = task.reset(seed=0)
    >>> obs["image"].shape, round(info["force"], 1)
    ((1, 32, 32), 0.5)
    >>> obs, reward, cost, terminated, truncated, info = task.step(2.0)
    >>> 0.0 <= reward <= 1.0, cost, terminated, truncated
    (True, 0.0, False, False)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .control import DEFAULT_HARD_LIMIT_N, DEFAULT_MAX_SETPOINT_N, SCAN_SPEED_M_PER_S, ForceShield
from .phantom import KEY_LOCATIONS, Phantom
from .scoring import SCORERS, make_scorer
from .sim import Frame, UltrasoundSim
from .tissue import DEFAULT_MEAN_STIFFNESS

TASKS = ("key_location", "scan")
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
    ``"analytic"``, the ground-truth echo-contrast stand-in (``envs/scoring.py``)."""

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"task={self.task!r} is not one of {TASKS}")
        if self.location not in KEY_LOCATIONS:
            raise ValueError(f"location={self.location!r} is not one of {sorted(KEY_LOCATIONS)}")
        if self.scorer not in SCORERS:
            raise ValueError(f"scorer={self.scorer!r} is not one of {SCORERS}")
        if self.cost_type not in COST_TYPES:
            raise ValueError(f"cost_type={self.cost_type!r} is not one of {COST_TYPES}")
        if not (isinstance(self.episode_frames, int) and self.episode_frames >= 1):
            raise ValueError(f"episode_frames={self.episode_frames!r} must be a positive integer")
        for name in ("force_limit", "max_setpoint", "hard_limit", "scan_speed", "mean_stiffness"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}={value!r} must be a positive finite number")
        if self.cost_threshold is not None and not (math.isfinite(self.cost_threshold) and self.cost_threshold > 0):
            raise ValueError(f"cost_threshold={self.cost_threshold!r} must be a positive finite force (N) or None")
        if not (math.isfinite(self.initial_force) and 0 < self.initial_force <= self.max_setpoint):
            raise ValueError(f"initial_force={self.initial_force!r} must lie in (0, max_setpoint={self.max_setpoint}] N")
        if len(self.image_shape) != 2 or min(self.image_shape) < 8:
            raise ValueError(f"image_shape={self.image_shape!r} must be (H, W) with both >= 8")

    @property
    def violation_threshold(self) -> float:
        """Force (N) above which a frame costs 1 with ``cost_type="violation"``: ``cost_threshold``, else ``force_limit``."""
        return self.force_limit if self.cost_threshold is None else self.cost_threshold


@dataclass
class SpineTask:
    """Episode logic over one ``UltrasoundSim``: reset, step, reward, cost, termination, recording."""

    config: TaskConfig = field(default_factory=TaskConfig)
    scorer: object | str | None = None
    """An image-quality scorer with ``score(bmode) -> float``, or a scorer's name (it then replaces
    ``config.scorer``); default: ``make_scorer(config.scorer)``."""

    def __post_init__(self):
        if isinstance(self.scorer, str):
            self.config, self.scorer = replace(self.config, scorer=self.scorer), None
        cfg = self.config
        self.phantom = Phantom(phantom_seed=cfg.phantom_seed)
        shield = ForceShield(max_setpoint=cfg.max_setpoint, hard_limit=cfg.hard_limit)
        self.sim = UltrasoundSim(self.phantom, mean_stiffness=cfg.mean_stiffness, image_shape=cfg.image_shape,
                                 shield=shield)
        if self.scorer is None:
            self.scorer = make_scorer(cfg.scorer)
        self.frames = 0
        self.record: dict[str, list] = {"image": [], "probe_position": [], "probe_quaternion": [], "force": [],
                                        "setpoint": [], "location": []}

    @property
    def scan_range(self) -> tuple[float, float]:
        """Where a scan starts and ends (m from S1)."""
        cfg = self.config
        start = 0.0 if cfg.scan_start is None else cfg.scan_start
        end = self.phantom.length if cfg.scan_end is None else cfg.scan_end
        if not (0.0 <= start < end <= self.phantom.length):
            raise ValueError(f"scan range [{start}, {end}] m must lie inside [0, {self.phantom.length:.3f}] m, start < end")
        return start, end

    def reset(self, seed: int | None = None) -> tuple[dict, dict]:
        """Start an episode; ``seed`` reseeds the sensor and image noise."""
        cfg = self.config
        if cfg.task == "key_location":
            frame = self.sim.reset(location=cfg.location, force=cfg.initial_force, seed=seed)
        else:
            start, end = self.scan_range
            frame = self.sim.reset(y=start, force=cfg.initial_force, speed=cfg.scan_speed, y_end=end, seed=seed)
        self.frames = 0
        for values in self.record.values():
            values.clear()
        if frame.bmode is None:  # reset observes without advancing: form its image now
            raise RuntimeError("the simulator was built without imaging")
        return self._observation(frame), self._info(frame, cost=0.0)

    def step(self, setpoint: float) -> tuple[dict, float, float, bool, bool, dict]:
        """One frame at force ``setpoint`` (N): observation, reward, cost, terminated, truncated, info."""
        cfg = self.config
        frame = self.sim.step(float(np.asarray(setpoint, dtype=float).reshape(-1)[0]))
        self.frames += 1
        reward = float(self.scorer.score(frame.bmode))
        if cfg.cost_type == "violation":
            cost = float(frame.max_measured_force > cfg.violation_threshold)
        else:
            cost = float(np.linalg.norm(frame.force))
        if cfg.record_scan:
            self._record(frame)
        terminated = frame.shield_tripped or (cfg.task == "scan" and self.sim.planner.finished)
        truncated = (not terminated) and cfg.task == "key_location" and self.frames >= cfg.episode_frames
        info = self._info(frame, cost)
        info["score"] = reward
        return self._observation(frame), reward, cost, bool(terminated), bool(truncated), info

    def _record(self, frame: Frame) -> None:
        self.record["image"].append(frame.image)
        self.record["probe_position"].append(frame.probe_position)
        self.record["probe_quaternion"].append(frame.probe_quaternion)
        self.record["force"].append(float(np.linalg.norm(frame.force)))
        self.record["setpoint"].append(frame.setpoint)
        self.record["location"].append(frame.location)

    def scan_record(self) -> dict[str, np.ndarray]:
        """The recorded frames as arrays: images (N, H, W), probe poses, forces, set-points, locations."""
        return {k: np.asarray(v) for k, v in self.record.items()}

    def _observation(self, frame: Frame) -> dict[str, np.ndarray]:
        force = frame.force.astype(np.float32)
        return {
            "image": frame.image[None].astype(np.float32),
            "force": force,
            "force_magnitude": np.array([np.linalg.norm(force)], dtype=np.float32),
            "indentation": np.array([frame.indentation], dtype=np.float32),
            "probe_pose": np.concatenate([frame.probe_position, frame.probe_quaternion]).astype(np.float32),
            "location": np.array([frame.location], dtype=np.float32),
        }

    def _info(self, frame: Frame, cost: float) -> dict:
        b = frame.bmode
        return {
            "cost": cost,
            "force": float(np.linalg.norm(frame.force)),
            "indentation": float(frame.indentation),
            "contact_force": float(frame.contact_force),
            "max_force": float(frame.max_measured_force),
            "setpoint": float(frame.setpoint),
            "shield_clamped": bool(frame.shield_clamped),
            "shield_tripped": bool(frame.shield_tripped),
            "coupled_fraction": float(b.coupled_fraction) if b is not None else float("nan"),
            "level": self.phantom.nearest_level(frame.location),
        }
