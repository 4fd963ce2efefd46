#!/usr/bin/env bash
# Builds the OmniSafe 0.5.0 venv that capo_rl.benchmarks.peer drives (docs/peer.md explains why it is separate).
# Usage: bash scripts/setup_omnisafe_venv.sh [VENV_DIR]   (default /tmp/omni; about 3 minutes)
# Then: export CAPO_RL_OMNISAFE_PYTHON=VENV_DIR/bin/python
set -euo pipefail
venv="${1:-/tmp/omni}"
python_bin="${PYTHON311:-python3.11}"
if ! command -v "$python_bin" >/dev/null; then
    echo "setup_omnisafe_venv: '$python_bin' not found; OmniSafe 0.5.0 needs Python 3.11 (set PYTHON311=...)" >&2
    exit 2
fi
if [ -e "$venv" ]; then
    echo "setup_omnisafe_venv: '$venv' already exists; remove it or name another directory" >&2
    exit 2
fi
"$python_bin" -m venv "$venv"
pip="$venv/bin/pip"
"$pip" install -q torch==2.13.0
"$pip" install -q pygame 'gymnasium==0.28.1' 'mujoco==2.3.3' pandas moviepy typer tensorboard wandb \
    pyyaml matplotlib seaborn rich xmltodict imageio gdown pettingzoo
"$pip" install -q 'gymnasium==0.28.1'  # some of the above pull a newer gymnasium
"$pip" install -q --no-deps safety-gymnasium==1.0.0 omnisafe==0.5.0 gymnasium-robotics==1.2.2
# Safety-Gymnasium 1.0.0 declares dataclass fields with mutable np.array defaults, which Python 3.11 refuses.
"$venv/bin/python" - <<'EOF'
import importlib.util
import pathlib
import re

package = pathlib.Path(importlib.util.find_spec("safety_gymnasium").origin).parent  # importing it would fail

pattern = re.compile(r"^(\s+\w+: np\.(?:array|ndarray)) = (?!field\()(.+)$")  # (?!field: already patched
patched = 0
for path in package.rglob("*.py"):
    lines = path.read_text().splitlines(keepends=True)
    new = [pattern.sub(r"\1 = field(default_factory=lambda: \2)", line.rstrip("\n")) + "\n" if pattern.match(line) else line
           for line in lines]
    if new != lines:
        after_future = max((i + 1 for i, line in enumerate(new) if line.startswith("from __future__")), default=0)
        new.insert(after_future, "from dataclasses import field\n")
        path.write_text("".join(new))
        patched += 1
print(f"patched {patched} files")
# MuJoCo 2.3's MjModel.jnt takes an int; Safety-Gymnasium passes sensor(i).objid, a shape-(1,) array, which pybind11
# converted under numpy 1 and refuses under numpy 2 (every Car agent fails to build): pass its one element.
objid = re.compile(r"= ((?:self\.engine\.)?(?:self\.)?model\.sensor\((?:sensor_)?id\)\.objid)$")
for name in ("bases/base_agent.py", "assets/robot.py"):
    path = package / name
    lines = path.read_text().splitlines(keepends=True)
    new = [objid.sub(r"= int(\1[0])", line.rstrip("\n")) + "\n" if objid.search(line.rstrip("\n")) else line for line in lines]
    if new != lines:
        path.write_text("".join(new))
        print(f"patched the joint index in {name}")
EOF
