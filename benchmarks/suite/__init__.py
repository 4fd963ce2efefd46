"""``capo-rl benchmark``: the standard safe-RL benchmark runner (installed as ``capo_rl.benchmarks.suite``).

``suites.py`` (the suites and the command line's choices), ``layout.py`` (where runs live), ``runs.py``
(configs, resumable runs, OmniSafe's beside them), ``results.py`` (final windows, tables, claims),
``curves.py`` (learning curves on a common step grid), ``report.py`` (figures, ``results.md``,
``results.json``), ``cli.py`` (the sub-command).
"""
