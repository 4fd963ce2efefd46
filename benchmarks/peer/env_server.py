"""Serve one of our Gymnasium envs over stdin/stdout, for a peer library living in another virtual environment.

    python -m capo_rl.benchmarks.peer.env_server ENV_ID SEED [JSON_KWARGS]

runs under *our* python: it imports :mod:`capo_rl.envs` and :mod:`capo_rl.algos` (which register
ids such as ``capo_rl/PendulumCost-v0`` and ``capo_rl/SafetyHopperVelocity-v1``), makes
``gymnasium.make(ENV_ID, **JSON_KWARGS)`` and answers requests until its stdin closes. The peer's
side (``omnisafe_client.py``, under OmniSafe's python) loads this file's frame functions by path,
so everything at module level here needs only the standard library and numpy.

The wire: each message is a frame ``<II`` (header length, payload length, little-endian) + a UTF-8
JSON header ``{"msg": {...}, "arrays": [[name, dtype, shape], ...]}`` + the arrays' raw bytes in
that order. Arrays are numeric only (bool, int, uint, float dtypes), rebuilt with
``np.frombuffer``: reading a frame never unpickles, so it executes no code (ARCHITECTURE.md,
"Conventions"). JSON floats round-trip a Python float exactly.

Requests and replies (``op``):

* on start the server sends ``spec``: the Box spaces' bounds (``observation_low``,
  ``observation_high``, ``action_low``, ``action_high``) and ``max_episode_steps`` (or None);
* ``reset`` (``seed``: an int or None) -> ``reset`` with ``observation``. The first reset that
  names no seed uses ``SEED``, so a served env is deterministic from its command line alone;
* ``step`` (``action``: an array of the action space's shape) -> ``step`` with ``observation``,
  ``reward``, ``cost`` (``info["cost"]``; an env without it is a one-line error), ``terminated``,
  ``truncated``;
* ``close``, or end of input: the server exits (0).

Any failure is answered with ``error`` (a one-line ``message``) and the server exits (1). Observations
travel in the env's own dtype (float64 for MuJoCo), so the peer sees exactly what our env returned.
Our stdout is the wire: the server moves file descriptor 1 to stderr before importing anything, so
prints and C libraries' messages cannot corrupt it.

Examples:
    >>> import io
    >>> import numpy as np
    >>> buf = io.BytesIO()
    >>> write_frame(buf, {"op": "step", "action": np.array([0.25, -1.0], np.float32)})
    >>> _ = buf.seek(0)
    >>> msg = read_frame(buf)
    >>> msg["op"], msg["action"].dtype, msg["action"].tolist()
    ('step', dtype('float32'), [0.25, -1.0])
    >>> read_frame(buf) is None  # end of input
    True

    Serving a whole session in-process (the command line does the same over the real pipes):

    >>> import gymnasium
    >>> import capo_rl.algos  # registers capo_rl/PendulumCost-v0
    >>> requests = io.BytesIO()
    >>> write_frame(requests, {"op": "reset", "seed": 3})
    >>> write_frame(requests, {"op": "step", "action": np.array([1.0], np.float32)})
    >>> _ = requests.seek(0)
    >>> replies = io.BytesIO()
    >>> serve(gymnasium.make("capo_rl/PendulumCost-v0"), requests, replies, seed=0)
    0
    >>> _ = replies.seek(0)
    >>> spec, reset, step = read_frame(replies), read_frame(replies), read_frame(replies)
    >>> spec["max_episode_steps"], reset["observation"].shape, step["cost"], step["truncated"]
    (200, (3,), 0.0, False)
"""

from __future__ import annotations

import contextlib
import json
import os
import struct
import sys
from collections.abc import Mapping
from typing import Any, BinaryIO

import numpy as np

FRAME_PREFIX = struct.Struct("<II")
"""Header length and payload length of a frame, little-endian uint32."""
ARRAY_KINDS = frozenset("biuf")
"""numpy dtype kinds a frame may carry: bool, signed and unsigned int, float (never object)."""
COST_KEY = "cost"
"""The info key of the per-step cost (the Safety-Gymnasium convention, as ``capo_rl.algos.env_factory``)."""
REGISTERING_MODULES = ("capo_rl.envs", "capo_rl.algos")
"""Imported before ``gymnasium.make``: they register our Gymnasium ids."""


# ---------------------------------------------------------------------------- frames
def package_versions(names: tuple[str, ...]) -> dict[str, str | None]:
    """``{distribution: version}`` (``None``: not installed) of ``names``, and Python's, in the running interpreter
    (stdlib only: OmniSafe's side loads this file by path and calls it too).

    >>> package_versions(("numpy", "no-such-distribution"))["no-such-distribution"] is None
    True
    """
    import platform
    from importlib import metadata

    found: dict[str, str | None] = {"python": platform.python_version()}
    for name in names:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = None
    return found


def write_frame(stream: BinaryIO, msg: Mapping[str, Any]) -> None:
    """Write ``msg`` (JSON values and numeric numpy arrays, at top level) as one frame, and flush."""
    fields: dict[str, Any] = {}
    arrays: list[list[Any]] = []
    chunks: list[bytes] = []
    for key, value in msg.items():
        if isinstance(value, np.ndarray):
            if value.dtype.kind not in ARRAY_KINDS:
                raise ValueError(f"frame field {key!r} has dtype {value.dtype}: only bool, int and float arrays travel")
            value = np.ascontiguousarray(value)
            arrays.append([key, value.dtype.str, list(value.shape)])
            chunks.append(value.tobytes())
        else:
            fields[key] = value
    header = json.dumps({"msg": fields, "arrays": arrays}).encode()
    payload = b"".join(chunks)
    stream.write(FRAME_PREFIX.pack(len(header), len(payload)) + header + payload)
    stream.flush()


def _read_exactly(stream: BinaryIO, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = stream.read(n - len(data))
        if not chunk:
            break
        data += chunk
    return data


def read_frame(stream: BinaryIO) -> dict[str, Any] | None:
    """The next frame's message (arrays rebuilt, never unpickled), or None at a clean end of input."""
    prefix = _read_exactly(stream, FRAME_PREFIX.size)
    if not prefix:
        return None
    if len(prefix) < FRAME_PREFIX.size:
        raise ValueError(f"truncated frame prefix: {len(prefix)} of {FRAME_PREFIX.size} bytes")
    header_len, payload_len = FRAME_PREFIX.unpack(prefix)
    body = _read_exactly(stream, header_len + payload_len)
    if len(body) < header_len + payload_len:
        raise ValueError(f"truncated frame: {len(body)} of {header_len + payload_len} bytes")
    header = json.loads(body[:header_len])
    msg = dict(header["msg"])
    offset = header_len
    for key, dtype_str, shape in header["arrays"]:
        dtype = np.dtype(dtype_str)
        if dtype.kind not in ARRAY_KINDS:
            raise ValueError(f"frame field {key!r} has dtype {dtype_str!r}: only bool, int and float arrays travel")
        count = int(np.prod(shape, dtype=np.int64))
        msg[key] = np.frombuffer(body, dtype=dtype, count=count, offset=offset).reshape(shape).copy()
        offset += count * dtype.itemsize
    return msg


# ---------------------------------------------------------------------------- the server
def _box_bounds(space: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    from gymnasium import spaces

    if not isinstance(space, spaces.Box):
        raise ValueError(f"{name} space is {type(space).__name__}: the bridge serves Box spaces only")
    return np.asarray(space.low), np.asarray(space.high)


def _step_cost(info: Mapping[str, Any], env_id: str) -> float:
    if COST_KEY not in info:
        raise ValueError(f"{env_id}: step info has no {COST_KEY!r} (keys: {sorted(info)}); "
                         f"the bridge reads the per-step cost from info[{COST_KEY!r}]")
    cost = np.asarray(info[COST_KEY], dtype=np.float64)
    if cost.size != 1:
        raise ValueError(f"{env_id}: info[{COST_KEY!r}] has shape {cost.shape}: one cost per step expected")
    return float(cost.reshape(()))


def serve(env: Any, stdin: BinaryIO, stdout: BinaryIO, seed: int | None = None) -> int:
    """Answer ``stdin``'s requests on ``env`` (spec first) until ``close`` or end of input; 0, or 1 after an error."""
    env_id = env.spec.id if env.spec is not None else type(env).__name__
    try:
        obs_low, obs_high = _box_bounds(env.observation_space, "observation")
        act_low, act_high = _box_bounds(env.action_space, "action")
        write_frame(stdout, {"op": "spec", "env_id": env_id,
                             "max_episode_steps": env.spec.max_episode_steps if env.spec is not None else None,
                             "observation_low": obs_low, "observation_high": obs_high,
                             "action_low": act_low, "action_high": act_high})
        first_seed = seed
        while (msg := read_frame(stdin)) is not None:
            op = msg.get("op")
            if op == "close":
                break
            if op == "reset":
                reset_seed = msg.get("seed")
                if reset_seed is None:
                    reset_seed, first_seed = first_seed, None
                else:
                    first_seed = None
                obs, _ = env.reset(seed=reset_seed)
                write_frame(stdout, {"op": "reset", "observation": np.asarray(obs)})
            elif op == "step":
                action = np.asarray(msg["action"], dtype=env.action_space.dtype)
                if action.shape != env.action_space.shape:
                    raise ValueError(f"action has shape {action.shape}: {env_id}'s is {env.action_space.shape}")
                obs, reward, terminated, truncated, info = env.step(action)
                write_frame(stdout, {"op": "step", "observation": np.asarray(obs), "reward": float(reward),
                                     "cost": _step_cost(info, env_id),
                                     "terminated": bool(terminated), "truncated": bool(truncated)})
            else:
                raise ValueError(f"unknown request op={op!r}: reset, step or close")
    except Exception as exc:  # noqa: BLE001 - every failure goes back to the peer as one line
        send_error(stdout, exc)
        return 1
    finally:
        env.close()
    return 0


def send_error(stdout: BinaryIO, exc: BaseException) -> None:
    """Report ``exc`` to the peer as a one-line ``error`` frame."""
    message = " ".join(f"{type(exc).__name__}: {exc}".split())
    with contextlib.suppress(OSError):  # the peer may be gone
        write_frame(stdout, {"op": "error", "message": message})


def _claim_stdout() -> BinaryIO:
    """The wire (the original stdout); file descriptor 1 and ``sys.stdout`` then point at stderr."""
    sys.stdout.flush()
    wire = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    return wire


def main(argv: list[str] | None = None) -> int:
    """``ENV_ID SEED [JSON_KWARGS]``: serve that env on stdin/stdout; the exit status."""
    wire = _claim_stdout()
    args = sys.argv[1:] if argv is None else argv
    try:
        if len(args) not in (2, 3):
            raise ValueError(f"expected ENV_ID SEED [JSON_KWARGS], got {len(args)} arguments: {args}")
        env_id, seed = args[0], int(args[1])
        kwargs = json.loads(args[2]) if len(args) == 3 else {}
        if not isinstance(kwargs, dict):
            raise ValueError(f"JSON_KWARGS={args[2]!r} is not a JSON object")
        import importlib

        import gymnasium

        for module in REGISTERING_MODULES:
            importlib.import_module(module)
        env = gymnasium.make(env_id, **kwargs)
    except Exception as exc:  # noqa: BLE001
        send_error(wire, exc)
        print(f"env_server: {exc}", file=sys.stderr)
        return 1
    return serve(env, sys.stdin.buffer, wire, seed=seed)


if __name__ == "__main__":
    sys.exit(main())
