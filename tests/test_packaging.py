"""A plain wheel install (not only the editable one) imports every public module."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_install_imports_every_public_module(tmp_path):
    wheel_dir, site = tmp_path / "wheel", tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "-q", "-w", str(wheel_dir)],
                   check=True, cwd=tmp_path)
    (wheel,) = wheel_dir.glob("capo_rl-*.whl")
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
                   check=True, cwd=tmp_path)
    # every module of the wheel imports (walked, not listed: a new module is covered without editing this test)
    code = ("import importlib, pkgutil, capo_rl; "
            "names = [m.name for m in pkgutil.walk_packages(capo_rl.__path__, 'capo_rl.')]; "
            "[importlib.import_module(m) for m in names]; assert len(names) > 50, names; "
            f"assert capo_rl.__file__.startswith({str(site)!r}), capo_rl.__file__; "
            "import capo_rl.envs.entities.xarm6 as arm, capo_rl.envs.entities.probe as probe, "
            "capo_rl.envs.entities.ft_sensor as ft, capo_rl.envs.entities.arena as world, "
            "capo_rl.envs.imaging.scoring as scoring; "
            "assert all(p.is_file() for p in (arm.ASSET, probe.ASSET, ft.ASSET, world.ARENA_ASSET, "
            "scoring.SHIPPED_DETECTOR)); "
            "import gymnasium; assert 'capo_rl/SpineScan-v0' in gymnasium.registry; print('ok')")  # MJCF shipped
    # -I: isolated mode, so neither the checkout nor the editable install is on sys.path
    env_path = [sys.executable, "-I", "-c", f"import sys; sys.path.insert(0, {str(site)!r}); exec({code!r})"]
    out = subprocess.run(env_path, check=True, cwd=tmp_path, capture_output=True, text=True)
    assert out.stdout.strip() == "ok"
