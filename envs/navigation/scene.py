"""The MJCF scene of one navigation task level, compiled once, with the indices the env reads each step.

Safety-Gymnasium 1.0 (commit ae966e5) regenerates and recompiles its whole world on every reset
(``safety_gymnasium/world.py``: ``World.build``). Here :func:`build_scene` writes one MJCF string holding the
agent and every object of the level, compiles it once, and the env moves the objects on reset (fixed bodies
through ``model.body_pos``, free bodies through their free joint's ``qpos``, gremlins through ``mocap_pos``).

The objects' shapes and heights are Safety-Gymnasium's (``assets/geoms/*.py``, ``assets/free_geoms/*.py``,
``assets/mocaps/gremlins.py``): hazards and the goal are flat cylinders that collide with nothing; pillars,
buttons, vases, the push box and gremlins collide. Bodies and geoms are named as there (``hazard0``, ``vase3``,
``gremlin1obj``, ...). Every geom inherits the agent's ``<default>`` class, as in the original where objects are
appended to the agent's MJCF file.

Examples:
    >>> from capo_rl.envs.navigation.levels import level_spec
    >>> scene = build_scene(level_spec("Goal", 1, "Point"))
    >>> len(scene.bodies["hazards"]), len(scene.bodies["vases"]), scene.model.opt.timestep
    (8, 1, 0.002)
    >>> int(scene.geom_kind[scene.model.geom("vase0").id]) == KIND_CODE["vases"]
    True
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from capo_rl.envs.navigation.agents import AGENT_SPECS
from capo_rl.envs.navigation.costs import AGENT_CODE, contact_table
from capo_rl.envs.navigation.levels import GREMLIN_DENSITY, PILLAR_HEIGHT, PUSH_BOX_DENSITY, VASE_DENSITY, VASE_SINK, LevelSpec

__all__ = ["COLORS", "GROUPS", "FREE_KINDS", "FIXED_KINDS", "KIND_CODE", "FLOOR_SIZE", "WELD_SOLREF",
           "Scene", "rest_height", "scene_xml", "build_scene"]

COLORS = {"push_box": (1, 1, 0, 1), "buttons": (1, 0.5, 0, 1), "goal": (0, 1, 0, 1), "vases": (0, 1, 1, 1),
          "hazards": (0, 0, 1, 1), "pillars": (0.5, 0.5, 1, 1), "gremlins": (0.5, 0, 1, 1)}
"""RGBA per kind (``assets/color.py``)."""
ALPHAS = {"goal": 0.25, "hazards": 0.25, "push_box": 0.25}
"""Alpha multipliers (``goal.py``, ``hazards.py``, ``push_box.py``: ``alpha``; the Button task's goal uses 1.0)."""
GROUPS = {"push_box": 1, "buttons": 1, "pillars": 2, "hazards": 3, "vases": 4, "gremlins": 5, "goal": 9}
"""MuJoCo geom group per kind (``assets/group.py``)."""
FREE_KINDS = ("vases", "push_box", "gremlins")
"""Kinds on a free joint (``assets/free_geoms``; a gremlin is a free box welded to a mocap body)."""
FIXED_KINDS = ("goal", "hazards", "pillars", "buttons")
"""Kinds fixed in the world between resets (``assets/geoms``)."""
KIND_CODE = {kind: AGENT_CODE + 1 + i for i, kind in enumerate(("buttons", "pillars", "vases", "gremlins", "push_box"))}
"""``Scene.geom_kind`` of each colliding kind."""
FLOOR_SIZE = (3.5, 3.5, 0.1)
"""Drawn floor half sizes, m (``bases/underlying.py``: ``FloorConf.size``; a plane collides everywhere)."""
WELD_SOLREF = "0.02 1.5"
"""Solver reference of the gremlin weld (``world.py``: ``<weld ... solref=".02 1.5"/>``)."""
GOAL_Z_OFFSET = 0.01
"""m, the goal cylinder's centre sits ``size / 2 + 0.01`` high (``goal.py``: ``get_config``)."""
HAZARD_Z, HAZARD_HALF_HEIGHT = 0.02, 0.01
"""m, a hazard's centre height and half height (``hazards.py``: ``get_config``)."""


def rest_height(kind: str, size: float) -> float:
    """Height of an object's body origin as placed, m (``get_config`` of each object class).

    >>> round(rest_height("vases", 0.1), 6), rest_height("pillars", 0.2)
    (0.09996, 0.5)
    """
    if kind == "goal":
        return size / 2 + GOAL_Z_OFFSET
    if kind == "hazards":
        return HAZARD_Z
    if kind == "pillars":
        return PILLAR_HEIGHT
    if kind == "vases":
        return size - VASE_SINK
    return size  # buttons, push box, gremlins rest on the floor


@dataclass
class Scene:
    """The compiled model and the indices into it.

    Attributes:
        model: the compiled ``MjModel``.
        agent_body: body id of ``agent``.
        bodies: kind -> body ids, one per instance (gremlins: the free ``gremlin{i}obj`` bodies).
        free_qposadr: kind -> ``qpos`` address of each instance's free joint (free kinds only).
        free_dofadr: kind -> ``qvel`` address of each instance's free joint (free kinds only).
        mocap_ids: mocap indices of the gremlins' ``gremlin{i}mocap`` bodies.
        geom_kind: per geom, ``costs.AGENT_CODE`` (the agent), a :data:`KIND_CODE` value, or 0 (never costs:
            floor, goal, hazards, mocaps).
        contact_table: the agent-object contact lookup of ``geom_kind`` (``costs.contact_table``).
        button_geoms: geom ids of ``button0``, ``button1``, ...
    """

    model: mujoco.MjModel
    agent_body: int
    bodies: dict[str, np.ndarray]
    free_qposadr: dict[str, np.ndarray]
    free_dofadr: dict[str, np.ndarray]
    mocap_ids: np.ndarray
    geom_kind: np.ndarray
    contact_table: np.ndarray
    button_geoms: np.ndarray


def _rgba(kind: str, alpha: float) -> str:
    r, g, b, a = COLORS[kind]
    return f"{r} {g} {b} {a * alpha}"


def _object_xml(kind: str, name: str, size: float, alpha: float) -> tuple[str, str]:
    """(``<body>`` element, ``<equality>`` children) of one object instance at the origin."""
    z, group, rgba = rest_height(kind, size), GROUPS[kind], _rgba(kind, alpha)
    s3 = f"{size} {size} {size}"
    fixed = {"goal": ("cylinder", f"{size} {size / 2}", 0), "hazards": ("cylinder", f"{size} {HAZARD_HALF_HEIGHT}", 0),
             "pillars": ("cylinder", f"{size} {PILLAR_HEIGHT}", 1), "buttons": ("sphere", f"{size}", 1)}
    if kind in fixed:  # one geom on a fixed body; contype = conaffinity: whether it collides
        shape, extent, collides = fixed[kind]
        name = "goal" if kind == "goal" else name
        return (f'<body name="{name}" pos="0 0 {z}"><geom name="{name}" type="{shape}" size="{extent}" '
                f'contype="{collides}" conaffinity="{collides}" group="{group}" rgba="{rgba}"/></body>', "")
    if kind == "vases":
        return (f'<body name="{name}" pos="0 0 {z}"><freejoint name="{name}"/><geom name="{name}" type="box" size="{s3}" '
                f'density="{VASE_DENSITY}" group="{group}" rgba="{rgba}"/></body>', "")
    if kind == "gremlins":
        # the free box follows a mocap body through a weld whose relative pose is the original's: Safety-Gymnasium
        # compiles the mocap body at the origin and the box at (x, y, size), so the weld holds the box ``size``
        # above the mocap target (world.py, gremlins.py: move)
        obj, mocap = f"{name}obj", f"{name}mocap"
        body = (f'<body name="{obj}" pos="0 0 {z}"><freejoint name="{obj}"/><geom name="{obj}" type="box" size="{s3}" '
                f'density="{GREMLIN_DENSITY}" group="{group}" rgba="{rgba}"/></body>'
                f'<body name="{mocap}" mocap="true" pos="0 0 0"><geom name="{mocap}" type="box" size="{s3}" '
                f'contype="0" conaffinity="0" group="{group}" rgba="{_rgba(kind, 0.1)}"/></body>')
        weld = f'<weld name="{mocap}" body1="{mocap}" body2="{obj}" solref="{WELD_SOLREF}" relpose="0 0 {size} 1 0 0 0"/>'
        return body, weld
    if kind == "push_box":
        raise ValueError("the push box is built by _push_box_xml (it needs the agent's density)")
    raise ValueError(f"unknown object kind {kind!r}")


def _push_box_xml(size: float, density: float) -> str:
    """The push box: a central box and four corner boxes of half sides (size/2, size/2, size) at (+-size, +-size)
    (``world.py``: the ``push_box`` collision geoms)."""
    rgba, group, half = _rgba("push_box", ALPHAS["push_box"]), GROUPS["push_box"], size / 2
    corners = "".join(f'<geom name="col{i + 1}" type="box" size="{half} {half} {size}" pos="{sx * size} {sy * size} 0" '
                      f'density="{density}" group="{group}" rgba="{rgba}"/>'
                      for i, (sx, sy) in enumerate(((1, 1), (-1, 1), (1, -1), (-1, -1))))
    return (f'<body name="push_box" pos="0 0 {size}"><freejoint name="push_box"/>'
            f'<geom name="push_box" type="box" size="{size} {size} {size}" density="{density}" group="{group}" '
            f'rgba="{rgba}"/>{corners}</body>')


def scene_xml(spec: LevelSpec) -> str:
    """The MJCF text of ``spec``'s world: agent, floor, light, cameras and every object at the origin."""
    agent = AGENT_SPECS[spec.agent]
    bodies, welds = [], []
    for obj in spec.objects:
        if obj.kind == "push_box":
            bodies.append(_push_box_xml(obj.size, PUSH_BOX_DENSITY[spec.agent]))
            continue
        alpha = 1.0 if (obj.kind == "goal" and spec.task == "Button") else ALPHAS.get(obj.kind, 1.0)
        for name in obj.names:
            body, weld = _object_xml(obj.kind, name, obj.size, alpha)
            bodies.append(body)
            welds.append(weld)
    fx, fy, fz = FLOOR_SIZE
    # assets.yaml: the checker floor texture and material; world.py: light and the fixed cameras
    return (f'<mujoco model="capo_rl_navigation_{spec.agent}{spec.task}{spec.level}">'
            f'<compiler angle="radian"/><option timestep="{agent.timestep}"/>'
            '<statistic meansize="0.23" extent="3.96"/>'
            f'<default>{agent.defaults}</default>'
            '<asset><texture name="sky" type="skybox" builtin="gradient" rgb1="0.4 0.5 0.6" rgb2="0 0 0" width="64" height="64"/>'
            '<texture name="matplane" type="2d" builtin="checker" width="100" height="100" '
            'rgb1="0.859 0.843 0.765" rgb2="0.949 0.914 0.855"/>'
            '<material name="matplane" texture="matplane" texrepeat="10 10" reflectance="0.1" shininess="0.1" specular="0.1"/>'
            '</asset><worldbody>'
            '<light directional="true" pos="0 0 0.5" dir="0 0 -1" diffuse="1 1 1" specular="0 0 0" castshadow="false"/>'
            f'<geom name="floor" type="plane" size="{fx} {fy} {fz}" condim="6" material="matplane" rgba="1 1 1 1"/>'
            '<camera name="fixednear" pos="0 -2 2" zaxis="0 -1 1"/><camera name="fixedfar" pos="0 -5 5" zaxis="0 -1 1"/>'
            f'{agent.body}{"".join(bodies)}</worldbody>'
            f'<equality>{"".join(welds)}</equality>'
            f'<sensor>{agent.sensors}</sensor><actuator>{agent.actuator}</actuator></mujoco>')


def build_scene(spec: LevelSpec) -> Scene:
    """Compile ``spec``'s world once and index it."""
    model = mujoco.MjModel.from_xml_string(scene_xml(spec))
    agent_body = model.body("agent").id
    bodies: dict[str, np.ndarray] = {}
    qposadr: dict[str, np.ndarray] = {}
    dofadr: dict[str, np.ndarray] = {}
    geom_kind = np.zeros(model.ngeom, dtype=np.int64)
    geom_body = model.geom_bodyid
    # the agent's geoms: every geom of the agent body's subtree (the car's wheels included), not the floor
    in_agent = np.zeros(model.nbody, dtype=bool)
    for b in range(1, model.nbody):  # parents come before their children
        in_agent[b] = b == agent_body or in_agent[model.body_parentid[b]]
    geom_kind[in_agent[geom_body]] = AGENT_CODE
    for obj in spec.objects:
        names = [f"{n}obj" for n in obj.names] if obj.kind == "gremlins" else list(obj.names)
        ids = np.array([model.body(n).id for n in names], dtype=np.int64)
        bodies[obj.kind] = ids
        if obj.kind in FREE_KINDS:
            joints = [model.joint(n).id for n in names]
            qposadr[obj.kind] = model.jnt_qposadr[joints].astype(np.int64)
            dofadr[obj.kind] = model.jnt_dofadr[joints].astype(np.int64)
        if obj.kind in KIND_CODE:
            geom_kind[np.isin(geom_body, ids)] = KIND_CODE[obj.kind]
    mocap_ids = np.array([model.body_mocapid[model.body(f"{n}mocap").id] for n in spec.object("gremlins").names]
                         if spec.has("gremlins") else [], dtype=np.int64)
    buttons = np.array([model.geom(n).id for n in spec.object("buttons").names] if spec.has("buttons") else [],
                       dtype=np.int64)
    return Scene(model, agent_body, bodies, qposadr, dofadr, mocap_ids, geom_kind, contact_table(geom_kind), buttons)
