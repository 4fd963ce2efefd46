"""The names ``capo-rl benchmark`` offers, in a module that imports nothing heavy (``capo-rl --help`` builds its parser).

:data:`DEFAULT_ALGOS` and :data:`PEERS` live here (only the command line reads them); :data:`SUITE_NAMES` is a
copy of the keys of :data:`capo_rl.benchmarks.suite.suites.SUITES`, whose suites need the envs, and ``suites``
checks on import that they match (:func:`capo_rl.algos.choices.check_listed`).

Examples:
    >>> SUITE_NAMES, DEFAULT_ALGOS[0], PEERS
    (('velocity', 'pendulum', 'navigation'), 'capo', ('omnisafe',))
"""

from __future__ import annotations

SUITE_NAMES = ("velocity", "pendulum", "navigation")
"""``--suite`` choices: the keys of :data:`capo_rl.benchmarks.suite.suites.SUITES`, in order."""
DEFAULT_ALGOS = ("capo", "cpo", "ppo_lag", "trpo", "pg")
"""What ``--algos`` runs unless told otherwise: CAPO, the constrained baselines, the unconstrained references."""
PEERS = ("omnisafe",)
"""Peer libraries ``--peer`` accepts."""
