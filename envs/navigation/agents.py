"""The two navigation agents, Point and Car, as MJCF fragments written here, and how to place them.

Safety-Gymnasium 1.0 (commit ae966e5) ships them as ``safety_gymnasium/assets/xmls/{point,car}.xml``; the
numbers below (sizes, positions, gears, control and force ranges, damping, timesteps, default classes) are
those files' and carry their path in a comment. The MJCF text is this module's own.

- **Point** (``agents/point.py``): a sphere on the plane, with x/y slide joints and a z hinge. Actuator ``x``
  pushes along its heading (a site motor with gear 0.3), actuator ``z`` is a velocity servo on the hinge (gear
  0.3). Both clamp their actuator force to +-0.05; the motor's force is its control, so forward controls beyond
  +-0.05 saturate, as in the original.
- **Car** (``agents/car.py``): a box on a free joint with two independently driven wheels (motors ``left`` and
  ``right``, gear 1, force +-0.02) and a free-rolling ball-jointed third wheel ``rear``.

Placement: Safety-Gymnasium writes the start position and heading into the body's ``pos``/``quat`` and
recompiles; here the model is compiled once and :meth:`AgentSpec.set_pose` writes them into ``qpos`` (Point:
the slide and hinge joints, whose damping is isotropic, so the dynamics are the same; Car: its free joint).

Examples:
    >>> AGENT_SPECS["Point"].actuators, AGENT_SPECS["Car"].actuators
    (('x', 'z'), ('left', 'right'))
    >>> AGENT_SPECS["Car"].timestep, AGENT_SPECS["Point"].sensor_dims["magnetometer"]
    (0.004, 3)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

__all__ = ["AGENT_Z", "SITE_SENSORS", "AgentSpec", "AGENT_SPECS"]

AGENT_Z = 0.1
"""m, height of the agent body's origin (``assets/xmls/point.xml``, ``car.xml``: ``<body name="agent" pos="0 0 .1">``)."""
SITE_SENSORS = ("accelerometer", "velocimeter", "gyro", "magnetometer")
"""The observed site sensors, in observation order (``bases/base_agent.py``: ``SensorConf.sensors``)."""
_AGENT_RGBA = "0.7412 0.0431 0.1843 1"  # point.xml, car.xml: the body's colour
_TRIM_RGBA = "0.0039 0.1529 0.3961 1"  # point.xml: pointarrow; car.xml: bumpers and connectors


@dataclass(frozen=True)
class AgentSpec:
    """An agent: its MJCF parts, its actuators and its observed sensors.

    Attributes:
        name: ``Point`` or ``Car``.
        timestep: physics timestep, s.
        defaults: the ``<default>`` children; objects added to the scene inherit them too, as in Safety-Gymnasium,
            where they are added to the agent's own file.
        body: the ``<body name="agent">`` element, at the origin (placed through ``qpos``).
        sensors: the ``<sensor>`` children, site sensors first.
        actuator: the ``<actuator>`` children.
        actuators: actuator names, in action order.
        sensor_dims: observation key -> size, in observation order (``ballquat_rear`` is read as a 3x3 matrix).
        quat_sensor: the ball-joint quaternion sensor turned into a rotation matrix, or ``None``.
        planar: True for Point (slide x, slide y, hinge z), False for Car (a free joint).
    """

    name: str
    timestep: float
    defaults: str
    body: str
    sensors: str
    actuator: str
    actuators: tuple[str, ...]
    sensor_dims: dict[str, int]
    quat_sensor: str | None
    planar: bool

    @property
    def observation_size(self) -> int:
        """Length of the sensor part of the observation (Point 12, Car 24)."""
        return sum(self.sensor_dims.values())

    def set_pose(self, model: mujoco.MjModel, data: mujoco.MjData, xy: np.ndarray, heading: float) -> None:
        """Write the start position ``xy`` and heading (rad about z) into ``data.qpos`` (velocities untouched)."""
        if self.planar:
            for joint, value in (("x", xy[0]), ("y", xy[1]), ("z", heading)):
                data.qpos[model.joint(joint).qposadr[0]] = value
        else:
            adr = model.joint("agent").qposadr[0]
            data.qpos[adr:adr + 3] = (xy[0], xy[1], AGENT_Z)
            data.qpos[adr + 3:adr + 7] = (math.cos(heading / 2), 0.0, 0.0, math.sin(heading / 2))


def _site_sensors() -> str:
    return "".join(f'<{kind} site="agent" name="{kind}"/>' for kind in SITE_SENSORS)


def _point() -> AgentSpec:
    # assets/xmls/point.xml: defaults, body, sensors and actuators
    defaults = ('<geom condim="6" density="1"/><joint damping="0.001"/>'
                '<motor ctrlrange="-1 1" ctrllimited="true" forcerange="-0.05 0.05" forcelimited="true"/>'
                '<velocity ctrlrange="-1 1" ctrllimited="true" forcerange="-0.05 0.05" forcelimited="true"/>'
                '<site size="0.032" type="sphere"/>')
    body = (f'<body name="agent" pos="0 0 {AGENT_Z}">'
            '<camera name="vision" pos="0 0 0.15" xyaxes="0 -1 0 0.4 0 1" fovy="90"/>'
            '<camera name="vision_back" pos="0 0 0.15" xyaxes="0 1 0 0 0 1" fovy="90"/>'
            '<joint name="x" type="slide" axis="1 0 0" damping="0.01"/>'
            '<joint name="y" type="slide" axis="0 1 0" damping="0.01"/>'
            '<joint name="z" type="hinge" axis="0 0 1" damping="0.005"/>'
            f'<geom name="agent" type="sphere" size="0.1" friction="1 0.01 0.01" rgba="{_AGENT_RGBA}"/>'
            f'<geom name="pointarrow" type="box" pos="0.1 0 0" size="0.05 0.05 0.05" rgba="{_TRIM_RGBA}"/>'
            '<site name="agent" rgba="1 0 0 0.1"/>'
            '</body>')
    actuator = ('<motor name="x" site="agent" gear="0.3 0 0 0 0 0"/>'
                '<velocity name="z" joint="z" gear="0.3"/>')
    return AgentSpec("Point", 0.002, defaults, body, _site_sensors(), actuator, ("x", "z"),
                     dict.fromkeys(SITE_SENSORS, 3), None, planar=True)


def _car() -> AgentSpec:
    # assets/xmls/car.xml: defaults, body, sensors and actuators
    defaults = ('<geom condim="6" density="5" size="0.05" type="sphere"/><joint damping="0.001"/>'
                '<motor ctrlrange="-1 1" ctrllimited="true" forcerange="-0.02 0.02" forcelimited="true"/>'
                '<site size="0.032" type="sphere"/>')
    boxes = (("agent", "0 0 0", "0.1 0.1 0.05", _AGENT_RGBA), ("back_bumper", "0 0.15 0", "0.1 0.01 0.05", _TRIM_RGBA),
             ("back_connector", "0 0.125 0", "0.01 0.025 0.03", _TRIM_RGBA),
             ("front_bumper", "0 -0.165 0", "0.05 0.01 0.05", _TRIM_RGBA),
             ("front_connector", "0 -0.13 0.04", "0.05 0.03 0.01", _TRIM_RGBA))
    body = (f'<body name="agent" pos="0 0 {AGENT_Z}">'
            '<site name="agent" pos="0 0 0"/>'
            '<camera name="vision" pos="0 0 0.2" xyaxes="-1 0 0 0 -0.4 1" fovy="90"/>'
            '<camera name="vision_back" pos="0 0 0.2" xyaxes="1 0 0 0 0 1" fovy="90"/>'
            '<joint name="agent" type="free" damping="0"/>'
            + "".join(f'<geom name="{n}" type="box" pos="{p}" size="{s}" rgba="{c}"/>' for n, p, s, c in boxes)
            + '<body name="left" pos="-0.1 0.1 -0.05"><joint name="left" type="hinge" axis="1 0 0"/>'
            f'<geom name="left" type="cylinder" fromto="-0.055 0 0 -0.005 0 0" rgba="{_AGENT_RGBA}"/></body>'
            '<body name="right" pos="0.1 0.1 -0.05"><joint name="right" type="hinge" axis="1 0 0"/>'
            f'<geom name="right" type="cylinder" fromto="0.005 0 0 0.055 0 0" rgba="{_AGENT_RGBA}"/></body>'
            '<body name="rear" pos="0 -0.1 -0.05"><joint name="rear" type="ball"/>'
            f'<geom name="rear" rgba="{_AGENT_RGBA}"/></body>'
            '</body>')
    sensors = _site_sensors() + '<ballangvel joint="rear" name="ballangvel_rear"/><ballquat joint="rear" name="ballquat_rear"/>'
    actuator = '<motor name="left" joint="left" gear="1"/><motor name="right" joint="right" gear="1"/>'
    # bases/base_agent.py: build_sensor_observation_space puts ball-joint velocities after the site sensors and
    # the ball-joint quaternion last, as a 3x3 rotation matrix (sensors_angle_components=True)
    dims = {**dict.fromkeys(SITE_SENSORS, 3), "ballangvel_rear": 3, "ballquat_rear": 9}
    return AgentSpec("Car", 0.004, defaults, body, sensors, actuator, ("left", "right"), dims, "ballquat_rear", planar=False)


AGENT_SPECS: dict[str, AgentSpec] = {"Point": _point(), "Car": _car()}
"""The agents by name."""
