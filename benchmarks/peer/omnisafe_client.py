"""OmniSafe's side of the bridge: one ``omnisafe.Agent(...).learn()`` on an env our own python serves.

Runs under the *OmniSafe* venv's python (docs/peer.md), started by
:func:`capo_rl.benchmarks.peer.omnisafe.run_omnisafe`:

    OMNISAFE_PY benchmarks/peer/omnisafe_client.py JOB_JSON

``JOB_JSON`` is a file with ``algo`` (OmniSafe's name, e.g. ``CPO``), ``env_id`` (ours), ``seed``,
``env_kwargs``, ``server`` (the command that starts :mod:`capo_rl.benchmarks.peer.env_server`
under our python), ``custom_cfgs`` (OmniSafe's config overrides) and ``result`` (where to write the
outcome). The client registers :data:`BRIDGED_ENV_ID`, an OmniSafe ``CMDP`` whose every instance
starts its own env server and speaks its frames (loaded from ``env_server.py`` beside this file by
path, since capo_rl is not installed in OmniSafe's venv), trains, and writes ``result``: OmniSafe's
resolved config, the log directory holding ``progress.csv``, the final windowed means of
``learn()``, the wall time and the versions of OmniSafe's stack.

The CMDP mirrors OmniSafe's own single-env Gymnasium adapter (``omnisafe/envs/safety_gymnasium_env.py``):
float32 tensors, OmniSafe's ``TimeLimit`` and ``AutoReset`` wrappers, and ``set_seed(s)`` as
``reset(seed=s)``.

Everything OmniSafe, torch or gymnasium 0.28 is imported inside :func:`main`, so importing this
module under our venv (the doctest walker does) needs none of them.

Examples:
    >>> BRIDGED_ENV_ID
    'CapoBridged-v0'
    >>> sorted(VERSIONED_PACKAGES)[:3]
    ['gymnasium', 'mujoco', 'numpy']
    >>> wire = load_wire()
    >>> wire.FRAME_PREFIX.size
    8
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any

BRIDGED_ENV_ID = "CapoBridged-v0"
"""The id OmniSafe knows the bridged env by (OmniSafe names its log folder ``ALGO-{id}``)."""
VERSIONED_PACKAGES = ("omnisafe", "torch", "gymnasium", "mujoco", "safety-gymnasium", "numpy")
"""Distributions whose versions (in OmniSafe's venv) the result records."""
WIRE_FILE = Path(__file__).resolve().with_name("env_server.py")
"""The frame functions, loaded by path (stdlib + numpy only at module level)."""


def load_wire() -> ModuleType:
    """``env_server.py`` as a module, loaded by path (OmniSafe's venv has no capo_rl)."""
    spec = importlib.util.spec_from_file_location("capo_rl_peer_wire", WIRE_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def versions() -> dict[str, str | None]:
    """``{distribution: version}`` of :data:`VERSIONED_PACKAGES` and Python, in the running interpreter."""
    return load_wire().package_versions(VERSIONED_PACKAGES)


def _unshadow() -> None:
    """Drop this file's folder from ``sys.path``: our ``omnisafe.py`` lies beside it and would shadow OmniSafe."""
    here = Path(__file__).resolve().parent
    sys.path[:] = [p for p in sys.path if Path(p or os.getcwd()).resolve() != here]


def make_bridge_class(job: dict[str, Any]) -> type:
    """The OmniSafe ``CMDP`` class serving ``job["env_id"]`` (imports OmniSafe, torch and gymnasium 0.28)."""
    import subprocess
    from typing import ClassVar

    import numpy as np
    import torch
    from gymnasium import spaces
    from omnisafe.envs.core import CMDP

    wire = load_wire()
    command = [*job["server"], job["env_id"], str(int(job["seed"])), json.dumps(job.get("env_kwargs") or {})]

    class CapoBridge(CMDP):
        """``job["env_id"]`` served by our python through :mod:`capo_rl.benchmarks.peer.env_server`."""

        _support_envs: ClassVar[list[str]] = [BRIDGED_ENV_ID]
        need_auto_reset_wrapper = True
        need_time_limit_wrapper = True

        def __init__(self, env_id: str, num_envs: int = 1, device: Any = "cpu", **kwargs: Any) -> None:
            super().__init__(env_id)
            if num_envs != 1 or kwargs:
                raise ValueError(f"num_envs={num_envs}, env kwargs {sorted(kwargs)}: the bridge serves one env, "
                                 "configured on our side")
            self._num_envs = 1
            self._device = torch.device(device)
            self._metadata = {}
            self.env_spec_log = {}
            self._server = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
            spec = self._receive("spec")
            self._observation_space = spaces.Box(low=spec["observation_low"], high=spec["observation_high"],
                                                 dtype=np.float32)
            self._action_space = spaces.Box(low=spec["action_low"], high=spec["action_high"], dtype=np.float32)
            self._max_episode_steps = spec["max_episode_steps"]
            self.need_time_limit_wrapper = self._max_episode_steps is not None

        def _receive(self, op: str) -> dict[str, Any]:
            msg = wire.read_frame(self._server.stdout)
            if msg is None:
                raise RuntimeError(f"env server for {job['env_id']} exited (status {self._server.wait()})")
            if msg["op"] == "error":
                raise RuntimeError(f"env server for {job['env_id']}: {msg['message']}")
            if msg["op"] != op:
                raise RuntimeError(f"env server for {job['env_id']} answered {msg['op']!r} to {op!r}")
            return msg

        def _tensor(self, value: Any) -> torch.Tensor:
            return torch.as_tensor(value, dtype=torch.float32, device=self._device)

        def step(self, action: torch.Tensor) -> tuple[Any, ...]:
            wire.write_frame(self._server.stdin,
                             {"op": "step", "action": action.detach().cpu().numpy().astype(np.float32)})
            msg = self._receive("step")
            return (self._tensor(msg["observation"]), self._tensor(msg["reward"]), self._tensor(msg["cost"]),
                    self._tensor(msg["terminated"]), self._tensor(msg["truncated"]), {})

        def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
            wire.write_frame(self._server.stdin, {"op": "reset", "seed": None if seed is None else int(seed)})
            return self._tensor(self._receive("reset")["observation"]), {}

        @property
        def max_episode_steps(self) -> int | None:
            return self._max_episode_steps

        def spec_log(self, logger: Any) -> None:
            """No env-specific statistics."""

        def set_seed(self, seed: int) -> None:
            self.reset(seed=seed)

        def render(self) -> Any:
            raise NotImplementedError("the bridged env does not render")

        def close(self) -> None:
            if self._server.poll() is None:
                try:
                    wire.write_frame(self._server.stdin, {"op": "close"})
                    self._server.stdin.close()
                except OSError:
                    pass
                self._server.wait(timeout=30)

    return CapoBridge


def main(argv: list[str] | None = None) -> int:
    """``JOB_JSON``: train as the job says and write its ``result`` file; the exit status."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        raise SystemExit(f"usage: omnisafe_client.py JOB_JSON (got {len(args)} arguments)")
    job = json.loads(Path(args[0]).read_text())
    _unshadow()
    import omnisafe
    from omnisafe.envs.core import env_register

    native = job.get("native_env_id")  # OmniSafe's own env (its Safety-Gymnasium adapter), not ours bridged
    if not native:
        env_register(make_bridge_class(job))
    start = time.perf_counter()
    agent = omnisafe.Agent(job["algo"], native or BRIDGED_ENV_ID, custom_cfgs=job["custom_cfgs"])
    ep_ret, ep_cost, ep_len = agent.learn()
    result = {"algo": job["algo"], "env_id": job["env_id"], "omnisafe_env_id": native or BRIDGED_ENV_ID,
              "seed": job["seed"], "log_dir": str(agent.agent.logger.log_dir),
              "config": agent.cfgs.todict(), "versions": versions(),
              "learn": {"ep_ret": float(ep_ret), "ep_cost": float(ep_cost), "ep_len": float(ep_len)},
              "wall_time_s": time.perf_counter() - start}
    path = Path(job["result"])
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=2, default=str))
    tmp.replace(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
