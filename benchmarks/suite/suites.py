"""The benchmark suites (one frozen :class:`Suite` per line of :data:`SUITES`) and the command line's choices.

A suite names its tasks by short names, maps a short name to the Gymnasium id the trainer makes,
and fixes the cost limit every run of it is judged against. ``--tasks`` takes short names or full
ids; ``--algos`` the trainer's algorithm names; ``--steps`` a whole number of env steps (``1e6``
too). Every bad value is a one-line ``ValueError`` naming it and what is allowed.

Examples:
    >>> [t.name for t in resolve_tasks(SUITES["velocity"], None)]
    ['HalfCheetah', 'Hopper']
    >>> resolve_tasks(SUITES["velocity"], "capo_rl/SafetyAntVelocity-v1")[0]
    Task(name='Ant', env_id='capo_rl/SafetyAntVelocity-v1')
    >>> SUITES["velocity"].cost_limit, SUITES["pendulum"].env_id("PendulumCost")
    (25.0, 'capo_rl/PendulumCost-v0')
    >>> nav = SUITES["navigation"]
    >>> nav.env_id("PointGoal1"), nav.peer_env_id("PointGoal1"), SUITES["velocity"].peer_env_id is None
    ('capo_rl/SafetyPointGoal1-v0', 'SafetyPointGoal1-v0', True)
    >>> parse_steps("1e6"), parse_algos("capo, cpo")
    (1000000, ('capo', 'cpo'))
    >>> parse_algos("capo,sac")
    Traceback (most recent call last):
    ...
    ValueError: algorithm 'sac' is not one of ('capo', 'pg', 'trpo', 'cpo', 'ppo_lag')
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from capo_rl.algos import PENDULUM_COST_ID, PENDULUM_MAX_EPISODE_STEPS
from capo_rl.algos.choices import check_listed
from capo_rl.algos.registry import ALGOS
from capo_rl.benchmarks.suite.options import SUITE_NAMES
from capo_rl.envs.navigation.levels import AGENTS as NAVIGATION_AGENTS
from capo_rl.envs.navigation.levels import EPISODE_STEPS as NAVIGATION_EPISODE_STEPS
from capo_rl.envs.navigation.levels import LEVELS as NAVIGATION_LEVELS
from capo_rl.envs.navigation.levels import TASKS as NAVIGATION_TASKS
from capo_rl.envs.safety_velocity import EPISODE_STEPS as VELOCITY_EPISODE_STEPS
from capo_rl.envs.safety_velocity import VELOCITY_COST_LIMIT, VELOCITY_THRESHOLDS, velocity_task_id

PENDULUM_COST_LIMIT = 20.0
"""Undiscounted episode cost limit on ``capo_rl/PendulumCost-v0``: 10% of its 200-step episode above the
speed limit (a choice for the small test suite, not a published standard; the velocity suite's 25 is 2.5%)."""
NAVIGATION_COST_LIMIT = 25.0
"""Undiscounted 1000-step episode cost limit on the navigation tasks: OmniSafe 0.5.0's on-policy default
(``omnisafe/configs/on-policy/CPO.yaml``, ``algo_cfgs.cost_limit: 25.0``), which its Safety-Gymnasium
navigation benchmarks use."""
NAVIGATION_NAMES = tuple(f"{agent}{task}{level}" for agent in NAVIGATION_AGENTS for task in NAVIGATION_TASKS
                         for level in NAVIGATION_LEVELS)
"""The navigation suite's short names, ``<Agent><Task><level>``."""


def navigation_task_id(name: str) -> str:
    """``capo_rl/Safety<name>-v0`` (our port); a one-line error for a name not in :data:`NAVIGATION_NAMES`."""
    if name not in NAVIGATION_NAMES:
        raise ValueError(f"no navigation task {name!r}: use one of {NAVIGATION_NAMES}")
    return f"capo_rl/Safety{name}-v0"


def native_navigation_id(name: str) -> str:
    """``Safety<name>-v0``: Safety-Gymnasium 1.0's own id of the task, which OmniSafe trains on in its venv."""
    return navigation_task_id(name).removeprefix("capo_rl/")


@dataclass(frozen=True)
class Task:
    """One task of a suite: its short name (run directories, figures) and the Gymnasium id the trainer makes."""

    name: str
    env_id: str


@dataclass(frozen=True)
class Suite:
    """A set of tasks judged against one cost limit.

    Attributes:
        name: what ``--suite`` calls it.
        tasks: the short names ``--tasks`` accepts.
        env_id: short name -> Gymnasium id.
        cost_limit: the limit on the undiscounted episode cost (passed as the runs' ``cost_limit``).
        default_tasks: what runs without ``--tasks``.
        episode_steps: the tasks' time limit (what the cost limit is per).
        peer_env_id: short name -> the id a peer library trains on in its own venv (the original env, e.g.
            Safety-Gymnasium's); ``None``: the peer trains on our env, served from our python.
    """

    name: str
    tasks: tuple[str, ...]
    env_id: Callable[[str], str]
    cost_limit: float
    default_tasks: tuple[str, ...]
    episode_steps: int
    peer_env_id: Callable[[str], str] | None = None

    def task(self, name_or_id: str) -> Task:
        """The task a short name or a full id names; a one-line error for any other."""
        for name in self.tasks:
            if name_or_id in (name, self.env_id(name)):
                return Task(name, self.env_id(name))
        raise ValueError(f"task {name_or_id!r} is not in suite {self.name!r}: use one of {self.tasks} "
                         f"or its id, e.g. {self.env_id(self.tasks[0])!r}")


SUITES: dict[str, Suite] = {suite.name: suite for suite in (
    # Safety-Gymnasium's velocity tasks and OmniSafe's standard limit (capo_rl.envs.safety_velocity cites both)
    Suite("velocity", tuple(VELOCITY_THRESHOLDS), velocity_task_id, VELOCITY_COST_LIMIT, ("HalfCheetah", "Hopper"),
          VELOCITY_EPISODE_STEPS),
    Suite("pendulum", ("PendulumCost",), {"PendulumCost": PENDULUM_COST_ID}.__getitem__, PENDULUM_COST_LIMIT,
          ("PendulumCost",), PENDULUM_MAX_EPISODE_STEPS),
    # Safety-Gymnasium's navigation tasks (capo_rl.envs.navigation, docs/navigation.md); OmniSafe runs the original
    Suite("navigation", NAVIGATION_NAMES, navigation_task_id, NAVIGATION_COST_LIMIT, ("PointGoal1", "CarGoal1"),
          NAVIGATION_EPISODE_STEPS, peer_env_id=native_navigation_id),
)}
"""suite name -> :class:`Suite`; a suite is one line here."""
check_listed("capo_rl.benchmarks.suite.options.SUITE_NAMES", SUITE_NAMES, tuple(SUITES))  # capo-rl benchmark --suite


def suite_named(name: str) -> Suite:
    """``SUITES[name]``; a one-line error for an unknown name."""
    if name not in SUITES:
        raise ValueError(f"suite {name!r} is not one of {tuple(SUITES)}")
    return SUITES[name]


def _items(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


def resolve_tasks(suite: Suite, text: str | None) -> tuple[Task, ...]:
    """``--tasks``: comma-separated short names or ids (``None``: the suite's defaults), without repeats."""
    names = suite.default_tasks if text is None else _items(text)
    if not names:
        raise ValueError(f"--tasks={text!r} names no task: use some of {suite.tasks}")
    return tuple(dict.fromkeys(suite.task(name) for name in names))


def parse_algos(text: str) -> tuple[str, ...]:
    """``--algos``: comma-separated names of :data:`~capo_rl.algos.registry.ALGOS`, without repeats."""
    names = tuple(dict.fromkeys(_items(text)))
    if not names:
        raise ValueError(f"--algos={text!r} names no algorithm: use some of {ALGOS}")
    for name in names:
        if name not in ALGOS:
            raise ValueError(f"algorithm {name!r} is not one of {ALGOS}")
    return names


def parse_steps(text: str) -> int:
    """``--steps``: a positive whole number of env steps per run (``1000000``, ``1e6`` and ``1_000_000`` alike)."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        value = math.nan
    if not (math.isfinite(value) and value >= 1 and value == int(value)):
        raise ValueError(f"--steps={text!r} must be a positive whole number of env steps, e.g. 1000000 or 1e6")
    return int(value)


def parse_count(name: str, text: str | int) -> int:
    """A positive integer option (``--seeds``, ``--workers``); a one-line error otherwise."""
    try:
        value = int(text)
    except (TypeError, ValueError):
        value = 0
    if value < 1 or str(text).strip() != str(value):
        raise ValueError(f"{name}={text!r} must be a positive integer")
    return value
