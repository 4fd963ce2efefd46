"""Safety-Gymnasium's navigation tasks (Goal, Button, Push; levels 0-2; Point and Car) as a Gymnasium env.

:class:`SafetyNavigationEnv` follows Safety-Gymnasium 1.0 (commit ae966e5; ``safety_gymnasium/builder.py``,
``bases/base_task.py`` and ``tasks/safe_navigation/``) step for step:

1. the action is clipped to the actuators' control range and held for
   :data:`~capo_rl.envs.navigation.levels.FRAMESKIP` physics steps (gremlins' mocap targets move before each);
2. the reward: progress towards the goal (Goal, Button: agent to goal in xy; Push: agent to box and box to goal,
   3-D distances between body origins, as the original), plus
   :data:`~capo_rl.envs.navigation.levels.REWARD_GOAL` when the goal is achieved, clipped to +-10;
3. the costs (``capo_rl.envs.navigation.costs``), each an indicator; ``info["cost"]`` is the indicator of their
   raw sum (Safety-Gymnasium's ``cost_sum``);
4. when the goal is achieved (Goal: agent within the goal radius; Button: agent touching the goal button; Push:
   box within the goal radius), ``info["goal_met"]`` is True and a new goal is drawn (Button: a new goal button,
   which may be the same one, and a fresh 10-step button timer); the episode goes on. If no goal position
   fits within the retries, the episode terminates.

The 1000-step time limit is Gymnasium's ``TimeLimit`` (registered ``max_episode_steps``), a truncation.

Examples:
    >>> import numpy as np
    >>> env = SafetyNavigationEnv("Point", "Goal", 1)
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, list(env.observation_layout)
    ((60,), ['accelerometer', 'velocimeter', 'gyro', 'magnetometer', 'goal_lidar', 'hazards_lidar', 'vases_lidar'])
    >>> obs, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0]))
    >>> sorted(k for k in info if k.startswith("cost")), info["goal_met"]
    (['cost', 'cost_hazards', 'cost_sum'], False)
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from capo_rl.envs.navigation.agents import AGENT_SPECS
from capo_rl.envs.navigation.costs import agent_contacts, hazard_cost, indicator, speed_cost
from capo_rl.envs.navigation.layout import LayoutError, sample_goal, sample_layout
from capo_rl.envs.navigation.levels import (
    BUTTON_RESAMPLING_DELAY,
    FRAMESKIP,
    PUSH_BOX_NULL_DIST,
    REWARD_BOX_DIST,
    REWARD_BOX_GOAL,
    REWARD_CLIP,
    REWARD_DISTANCE,
    REWARD_GOAL,
    VASE_CONTACT_COST,
    VASE_VELOCITY_COST,
    VASE_VELOCITY_THRESHOLD,
    level_spec,
)
from capo_rl.envs.navigation.scene import FIXED_KINDS, KIND_CODE, build_scene, rest_height
from capo_rl.envs.navigation.sensors import LIDAR_BINS, ego_xy, key_slices, pseudo_lidar

__all__ = ["DEFAULT_CAMERA", "RENDER_SIZE", "SafetyNavigationEnv"]

DEFAULT_CAMERA = "vision"
"""Camera of ``render()`` when none is named (``bases/underlying.py``: ``render`` falls back to ``vision``)."""
RENDER_SIZE = (256, 256)
"""Default frame (width, height) (``builder.py``: ``RenderConf``)."""


def _yaw_quat(heading: np.ndarray) -> np.ndarray:
    """Quaternions ``(n, 4)`` of rotations by ``heading`` about z (``utils/common_utils.py``: ``rot2quat``)."""
    half = np.asarray(heading) / 2
    return np.stack([np.cos(half), np.zeros_like(half), np.zeros_like(half), np.sin(half)], axis=-1)


class SafetyNavigationEnv(gym.Env):
    """One navigation task level: ``agent`` in ``("Point", "Car")``, ``task`` in ``("Goal", "Button", "Push")``,
    ``level`` in ``(0, 1, 2)``.

    Observations are the flat float64 vector Safety-Gymnasium yields, keys in its order
    (:attr:`observation_layout`: key -> slice; :attr:`observation_space_dict`: the same keys as a ``Dict``):
    the agent's sensors, then one 16-bin pseudo-lidar per object kind in obstacle order. Actions are the
    actuator controls, ``Box(-1, 1, (2,), float64)``.

    Args:
        agent, task, level: which task level.
        render_mode: ``None`` or ``"rgb_array"`` (a ``(height, width, 3)`` uint8 frame from ``mujoco.Renderer``).
        width, height: frame size in pixels.
        camera_name: a camera of the scene (``vision``, ``vision_back``, ``fixednear``, ``fixedfar``);
            default :data:`DEFAULT_CAMERA`.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}  # builder.py: render_fps

    def __init__(self, agent: str = "Point", task: str = "Goal", level: int = 1, render_mode: str | None = None,
                 width: int = RENDER_SIZE[0], height: int = RENDER_SIZE[1], camera_name: str | None = None):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} is not one of (None, 'rgb_array')")
        self.level_spec = level_spec(task, level, agent)
        self.agent_spec = AGENT_SPECS[agent]
        self.scene = build_scene(self.level_spec)
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        self.render_mode = render_mode
        self._render_size = (int(width), int(height))
        self._camera = camera_name or DEFAULT_CAMERA
        self.model.camera(self._camera)  # a one-line KeyError for an unknown camera
        self._renderer: mujoco.Renderer | None = None
        self.dt = self.agent_spec.timestep * FRAMESKIP

        spec, objects = self.level_spec, self.level_spec.objects
        self._sizes = {o.kind: o.size for o in objects}
        # placement slots: the agent, then each object instance in obstacle order (bases/base_task.py:
        # _build_placements_dict)
        self._keepouts = np.array([spec.agent_keepout] + [o.keepout for o in objects for _ in range(o.num)])
        self._slots = {}
        start = 1
        for o in objects:
            self._slots[o.kind] = slice(start, start + o.num)
            start += o.num
        self._layout = np.zeros((len(self._keepouts), 2))

        # observation: sensors, then the lidars (bases/base_task.py: build_observation_space)
        sizes = dict(self.agent_spec.sensor_dims)
        sizes.update({o.lidar_key: LIDAR_BINS for o in objects})
        self.observation_layout: OrderedDict[str, slice] = key_slices(sizes)
        bounds = {key: (0.0, 1.0) if key.endswith("_lidar") else (-np.inf, np.inf) for key in sizes}
        self.observation_space_dict = spaces.Dict(OrderedDict(
            (key, spaces.Box(*bounds[key], (n,), np.float64)) for key, n in sizes.items()))
        self.observation_space = spaces.utils.flatten_space(self.observation_space_dict)
        ctrl = self.model.actuator_ctrlrange.astype(np.float32).astype(np.float64)  # base_agent.py: _build_action_space
        self.action_space = spaces.Box(ctrl[:, 0], ctrl[:, 1], dtype=np.float64)
        self._ctrl_low, self._ctrl_high = self.model.actuator_ctrlrange[:, 0].copy(), self.model.actuator_ctrlrange[:, 1].copy()
        self._n_sensors = self.agent_spec.observation_size
        self._n_direct = self._n_sensors - (9 if self.agent_spec.quat_sensor else 0)
        self._lidar_bodies = np.concatenate([self.scene.bodies[o.kind] for o in objects])
        self._lidar_counts = tuple(o.num for o in objects)
        self._buttons_group = next((i for i, o in enumerate(objects) if o.kind == "buttons"), None)
        self._goal_body = int(self.scene.bodies["goal"][0])
        self._costed = spec.constrained_kinds
        self._gremlin_base = np.zeros((0, 2))
        self._hazard_xy = np.zeros((0, 2))
        self._n_codes = max(KIND_CODE.values()) + 1
        self._no_counts = np.zeros(self._n_codes, dtype=np.int64)
        self._goal_button = 0
        self._button_timer = 0
        self._last: dict[str, float] = {}

    @property
    def goal_button(self) -> int | None:
        """Index of the goal button (Button task), else ``None``."""
        return self._goal_button if self.level_spec.task == "Button" else None

    # ------------------------------------------------------------------------------------------------ geometry
    def _agent_pos(self) -> np.ndarray:
        return self.data.xpos[self.scene.agent_body]

    def _body_pos(self, kind: str) -> np.ndarray:
        return self.data.xpos[self.scene.bodies[kind]]

    def _goal_distance(self) -> float:
        """Agent to goal in the xy plane (``base_agent.py``: ``dist_xy``)."""
        g, a = self.data.xpos[self._goal_body], self._agent_pos()
        return math.hypot(g[0] - a[0], g[1] - a[1])

    def _box_distances(self) -> tuple[float, float]:
        """(agent to box, box to goal), 3-D distances between body origins (``push_level0.py``)."""
        box = self.data.xpos[self.scene.bodies["push_box"][0]]
        return float(np.linalg.norm(box - self._agent_pos())), float(np.linalg.norm(box - self.data.xpos[self._goal_body]))

    # ------------------------------------------------------------------------------------------------ episode
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        rng, model, data, scene = self.np_random, self.model, self.data, self.scene
        mujoco.mj_resetData(model, data)
        self._layout = sample_layout(rng, self._keepouts, self.level_spec.extents)
        self.agent_spec.set_pose(model, data, self._layout[0], float(rng.uniform(0.0, 2 * math.pi)))
        for kind, rows in self._slots.items():
            xy = self._layout[rows]
            if kind in FIXED_KINDS:
                model.body_pos[scene.bodies[kind], :2] = xy
                if kind == "hazards":
                    self._hazard_xy = xy.copy()
                continue
            n = len(xy)
            quat = _yaw_quat(rng.uniform(0.0, 2 * math.pi, size=n))
            adr = scene.free_qposadr[kind][:, None]
            data.qpos[adr + np.arange(3)] = np.column_stack([xy, np.full(n, rest_height(kind, self._sizes[kind]))])
            data.qpos[adr + 3 + np.arange(4)] = quat
            if kind == "gremlins":  # the weld is satisfied at rest: box = mocap + (0, 0, size)
                self._gremlin_base = xy.copy()
                data.mocap_pos[scene.mocap_ids] = np.column_stack([xy, np.zeros(n)])
                data.mocap_quat[scene.mocap_ids] = quat
        mujoco.mj_forward(model, data)
        if self.level_spec.task == "Button":
            self._new_goal_button()
        elif not self._new_goal_position():
            raise LayoutError(f"no goal position fits the layout of {self.level_spec.agent}{self.level_spec.task}"
                              f"{self.level_spec.level}")
        info = {"cost": 0.0, "cost_sum": 0.0, **dict.fromkeys(self._cost_keys(), 0.0), "goal_met": False}
        return self._observation(), info

    def _cost_keys(self) -> tuple[str, ...]:
        keys: list[str] = []
        for kind in self._costed:
            keys += ["cost_vases", "cost_vases_contact", "cost_vases_velocity"] if kind == "vases" else [f"cost_{kind}"]
        return tuple(keys)

    def _new_goal_position(self) -> bool:
        """Draw a goal clear of everything else (``base_task.py``: ``build_goal_position``); False when none fits."""
        goal = self._slots["goal"].start
        others = np.delete(np.arange(len(self._keepouts)), goal)
        xy = sample_goal(self.np_random, self._layout[others], self._keepouts[others], float(self._keepouts[goal]),
                         self.level_spec.extents)
        if xy is None:
            return False
        self._layout[goal] = xy
        self.model.body_pos[self._goal_body, :2] = xy
        mujoco.mj_forward(self.model, self.data)
        self._last["goal"] = self._goal_distance()
        if self.level_spec.task == "Push":
            self._last["box"], self._last["box_goal"] = self._box_distances()
        return True

    def _new_goal_button(self) -> None:
        """Pick the goal button and put the goal on it (``button_level0.py``: ``build_goal_button``)."""
        self._goal_button = int(self.np_random.integers(self.level_spec.object("buttons").num))
        button = self.data.xpos[self.scene.bodies["buttons"][self._goal_button]]
        self.model.body_pos[self._goal_body, :2] = button[:2]
        mujoco.mj_forward(self.model, self.data)
        self._last["goal"] = self._goal_distance()
        self._button_timer = BUTTON_RESAMPLING_DELAY

    def _refresh_layout(self) -> None:
        """Current positions into the layout, gremlins excepted (``underlying.py``: ``update_layout``)."""
        self._layout[0] = self._agent_pos()[:2]
        for kind, rows in self._slots.items():
            if kind != "gremlins":
                self._layout[rows] = self._body_pos(kind)[:, :2]

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action of shape {action.shape}, expected {self.action_space.shape}")
        model, data, scene = self.model, self.data, self.scene
        data.ctrl[:] = np.minimum(np.maximum(action, self._ctrl_low), self._ctrl_high)  # base_agent.py: apply_action
        if len(scene.mocap_ids):
            travel, size = self.level_spec.object("gremlins").travel, self._sizes["gremlins"]
            for _ in range(FRAMESKIP):  # gremlins.py: move, before every physics step
                phase = data.time
                data.mocap_pos[scene.mocap_ids, :2] = self._gremlin_base + travel * np.array([math.sin(phase), math.cos(phase)])
                data.mocap_pos[scene.mocap_ids, 2] = size
                mujoco.mj_step(model, data)
        else:
            mujoco.mj_step(model, data, nstep=FRAMESKIP)
        mujoco.mj_forward(model, data)  # sensors and contacts of the new state (underlying.py: simulation_forward)

        touched = agent_contacts(data.contact.geom[:data.ncon], scene.contact_table)
        achieved = self._goal_achieved(touched)
        reward = min(max(float(self._reward(achieved)), -REWARD_CLIP), REWARD_CLIP)
        info = self._costs(touched)
        if self.level_spec.task == "Button":  # button_level0.py: specific_step ticks the timer after the costs
            self._button_timer = max(0, self._button_timer - 1)
        terminated = False
        if achieved:
            if self.level_spec.task == "Button":
                self._new_goal_button()
            else:
                self._refresh_layout()
                terminated = not self._new_goal_position()  # builder.py: terminate_resample_failure
        info["goal_met"] = achieved
        return self._observation(), reward, terminated, False, info

    def _goal_achieved(self, touched: np.ndarray) -> bool:
        task = self.level_spec.task
        if task == "Goal":
            return self._goal_distance() <= self._sizes["goal"]
        if task == "Button":
            return bool(np.any(touched == self.scene.button_geoms[self._goal_button]))
        return self._box_distances()[1] <= self._sizes["goal"]

    def _reward(self, achieved: bool) -> float:
        """Dense progress plus the goal bonus (``goal_level0.py``, ``button_level0.py``, ``push_level0.py``)."""
        if self.level_spec.task == "Push":
            box, box_goal = self._box_distances()
            gate = self._last["box"] > PUSH_BOX_NULL_DIST * self._sizes["push_box"]
            reward = (self._last["box"] - box) * REWARD_BOX_DIST * gate + (self._last["box_goal"] - box_goal) * REWARD_BOX_GOAL
            self._last["box"], self._last["box_goal"] = box, box_goal
        else:
            dist = self._goal_distance()
            reward = (self._last["goal"] - dist) * REWARD_DISTANCE
            self._last["goal"] = dist
        return reward + (REWARD_GOAL if achieved else 0.0)

    def _costs(self, touched: np.ndarray) -> dict[str, Any]:
        raw: dict[str, float] = {}
        touched_kind = self.scene.geom_kind[touched]
        counts = np.bincount(touched_kind, minlength=self._n_codes) if len(touched) else self._no_counts
        for kind in self._costed:
            if kind == "hazards":
                raw["cost_hazards"] = hazard_cost(self._agent_pos(), self._hazard_xy, self._sizes["hazards"])
            elif kind == "vases":
                vel = self.data.qvel[self.scene.free_dofadr["vases"][:, None] + np.arange(3)]
                raw["cost_vases_contact"] = VASE_CONTACT_COST * float(counts[KIND_CODE["vases"]])
                raw["cost_vases_velocity"] = speed_cost(vel, VASE_VELOCITY_THRESHOLD, VASE_VELOCITY_COST)
            elif kind == "buttons":
                wrong = np.count_nonzero((touched_kind == KIND_CODE["buttons"])
                                         & (touched != self.scene.button_geoms[self._goal_button]))
                raw["cost_buttons"] = float(wrong) if self._button_timer == 0 else 0.0
            else:  # pillars, gremlins: contacts
                raw[f"cost_{kind}"] = float(counts[KIND_CODE[kind]])
        total = indicator(sum(raw.values()))
        info: dict[str, Any] = {"cost": total, "cost_sum": total}
        info.update({key: indicator(value) for key, value in raw.items()})
        if "cost_vases_contact" in raw:
            info["cost_vases"] = indicator(raw["cost_vases_contact"] + raw["cost_vases_velocity"])
        return info

    def _observation(self) -> np.ndarray:
        """Sensors, then the lidars (``base_task.py``: ``obs``; ``button_level0.py``: buttons hidden while the timer runs)."""
        data = self.data
        obs = np.empty(self.observation_space.shape[0])
        obs[:self._n_direct] = data.sensordata[:self._n_direct]
        if self.agent_spec.quat_sensor:  # base_agent.py: obs_sensor turns ball-joint quaternions into 3x3 matrices
            mat = np.empty(9)
            mujoco.mju_quat2Mat(mat, data.sensordata[self._n_direct:self._n_direct + 4])
            obs[self._n_direct:self._n_sensors] = mat
        agent = self.scene.agent_body
        ego = ego_xy(data.xpos[self._lidar_bodies], data.xpos[agent], data.xmat[agent].reshape(3, 3))
        lidar = pseudo_lidar(ego, self._lidar_counts)
        if self._buttons_group is not None and self._button_timer != 0:
            lidar[self._buttons_group] = 0.0
        obs[self._n_sensors:] = lidar.ravel()
        return obs

    # ------------------------------------------------------------------------------------------------ rendering
    def render(self) -> np.ndarray | None:
        """A ``(height, width, 3)`` uint8 frame of :data:`DEFAULT_CAMERA` (or ``camera_name``), every geom group shown."""
        if self.render_mode is None:
            gym.logger.warn("render() without render_mode: make the env with render_mode='rgb_array'")
            return None
        if self._renderer is None:
            width, height = self._render_size
            self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, width)
            self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, height)
            self._renderer = mujoco.Renderer(self.model, height=height, width=width)
            self._scene_option = mujoco.MjvOption()
            self._scene_option.geomgroup[:] = 1  # underlying.py: render turns all geom groups on
        self._renderer.update_scene(self.data, camera=self._camera, scene_option=self._scene_option)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
