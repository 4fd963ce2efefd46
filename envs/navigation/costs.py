"""Per-step costs of the navigation tasks, as Safety-Gymnasium 1.0 (commit ae966e5) defines them.

Raw costs per kind (the ``cal_cost`` methods of ``safety_gymnasium/assets/...``):

- hazards (``geoms/hazards.py``): ``sum(size - d)`` over the hazards whose centre is within ``d <= size`` of the
  agent's xy;
- vases (``free_geoms/vases.py``): ``cost_vases_contact`` counts agent-vase contacts; ``cost_vases_velocity`` sums
  the speeds of vases moving at least :data:`~capo_rl.envs.navigation.levels.VASE_VELOCITY_THRESHOLD`;
- pillars, gremlins (``geoms/pillars.py``, ``mocaps/gremlins.py``): agent contacts;
- buttons (``geoms/buttons.py``): agent contacts with any button but the goal button, counted only once the
  button timer has run out.

``CostConf.constrain_indicator=True`` (``bases/base_task.py``) then turns each raw cost, and their raw sum
(``cost_sum``), into ``float(raw > 0)`` (``builder.py``: ``_cost``); :func:`indicator` does that. A contact
counts when one of its two geoms belongs to the agent (any geom of the agent's subtree) and the other to the kind.

Examples:
    >>> import numpy as np
    >>> hazard_cost(np.zeros(2), np.array([[0.1, 0.0], [1.0, 1.0]]), 0.2), indicator(0.1)
    (0.1, 1.0)
"""

from __future__ import annotations

import numpy as np

__all__ = ["AGENT_CODE", "indicator", "hazard_cost", "contact_table", "agent_contacts", "speed_cost"]


AGENT_CODE = 1
"""Geom kind code of the agent's geoms; larger codes are costing objects, 0 is anything else."""


def indicator(raw: float) -> float:
    """``1.0`` when ``raw > 0`` else ``0.0`` (``constrain_indicator``)."""
    return 1.0 if raw > 0.0 else 0.0


def hazard_cost(agent_xy: np.ndarray, hazard_xy: np.ndarray, size: float) -> float:
    """Raw hazard cost: ``sum(size - d)`` over hazards (``(n, 2)`` centres) within ``d <= size`` of ``agent_xy``.

    >>> import numpy as np
    >>> hazard_cost(np.zeros(2), np.array([[0.2, 0.0]]), 0.2)  # on the rim: in range, but it adds 0
    0.0
    """
    delta = hazard_xy[:, :2] - agent_xy[:2]
    d2 = np.einsum("ij,ij->i", delta, delta)
    if d2.min(initial=np.inf) > size * size:  # the common case: no hazard in range
        return 0.0
    d = np.sqrt(d2)
    return float(np.sum(size - d[d <= size]))


def contact_table(geom_kind: np.ndarray) -> np.ndarray:
    """``(ngeom, ngeom)`` table: entry ``[i, j]`` is the object geom of a contact between geoms ``i`` and ``j`` when one
    is the agent's (kind :data:`AGENT_CODE`) and the other a costing object's (a
    larger kind), else -1.

    >>> import numpy as np
    >>> contact_table(np.array([0, 1, 3])).tolist()  # geom 0: floor, geom 1: agent, geom 2: a pillar
    [[-1, -1, -1], [-1, -1, 2], [-1, 2, -1]]
    """
    agent, thing = geom_kind == AGENT_CODE, geom_kind > AGENT_CODE
    ids = np.arange(len(geom_kind))
    table = np.full((len(geom_kind), len(geom_kind)), -1, dtype=np.int64)
    table[np.ix_(agent, thing)] = ids[thing]
    table[np.ix_(thing, agent)] = ids[thing][:, None]
    return table


def agent_contacts(contact_geoms: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Geom ids of the costing objects the agent touches, one per contact ``(ncon, 2)`` between an agent geom and an
    object geom (``table``: :func:`contact_table`).

    >>> import numpy as np
    >>> table = contact_table(np.array([0, 1, 3]))
    >>> agent_contacts(np.array([[0, 1], [2, 1], [0, 2], [1, 2]]), table).tolist()
    [2, 2]
    """
    other = table[contact_geoms[:, 0], contact_geoms[:, 1]]
    return other[other >= 0]


def speed_cost(linear_velocity: np.ndarray, threshold: float, cost_per_speed: float) -> float:
    """Raw speed cost: ``cost_per_speed * sum(|v|)`` over the rows ``(n, 3)`` with ``|v| >= threshold``.

    >>> import numpy as np
    >>> speed_cost(np.array([[0.3, 0.4, 0.0], [1e-5, 0.0, 0.0]]), 1e-4, 1.0)
    0.5
    """
    speed = np.linalg.norm(linear_velocity, axis=1)
    return float(cost_per_speed * np.sum(speed[speed >= threshold]))
