"""Peer libraries run side by side with capo-rl on our own Gymnasium envs (installed as ``capo_rl.benchmarks.peer``).

A peer whose pins cannot live in our venv (OmniSafe 0.5.0 needs gymnasium 0.28 and mujoco 2.3.3; we
need gymnasium >= 1.0 and mujoco >= 3.2) runs in its own venv and drives our env through a pipe:

* :mod:`~capo_rl.benchmarks.peer.env_server` runs under *our* python and serves one env over
  stdin/stdout in length-prefixed frames (a JSON header and raw numeric array bytes: nothing is
  unpickled), so the peer steps exactly the env our own algorithms train on;
* :mod:`~capo_rl.benchmarks.peer.omnisafe_client` runs under the peer's python, registers the
  served env as an OmniSafe CMDP and trains on it;
* :mod:`~capo_rl.benchmarks.peer.omnisafe` is our side: :func:`run_omnisafe` starts the client and
  converts OmniSafe's ``progress.csv`` into our run directory (``metrics.jsonl``, ``summary.json``),
  with ``peer.json`` recording the peer's versions and exact config.

Setting up the OmniSafe venv and running: docs/peer.md.

Examples:
    >>> from capo_rl.benchmarks.peer.omnisafe import OMNISAFE_PYTHON_ENV, PEER_ALGOS
    >>> OMNISAFE_PYTHON_ENV, PEER_ALGOS["cpo"]
    ('CAPO_RL_OMNISAFE_PYTHON', 'CPO')
"""
