"""A plain wheel install (not only the editable one) imports every public module."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PUBLIC_MODULES = ["capo_rl", "capo_rl.optim", "capo_rl.objectives", "capo_rl.envs", "capo_rl.algos", "capo_rl.benchmarks",
                  "capo_rl.benchmarks.optimizer_bench", "capo_rl.benchmarks.update_cost_bench",
                  "capo_rl.benchmarks.env_speed", "capo_rl.benchmarks.ultrasound_figures",
                  "capo_rl.envs.xarm6", "capo_rl.envs.sim", "capo_rl.envs.bmode", "capo_rl.envs.scoring",
                  "capo_rl.envs.torchrl_env", "capo_rl.envs.gym_env", "capo_rl.envs.composer_env",
                  "capo_rl.envs.detector", "capo_rl.envs.dataset", "capo_rl.envs.detector_train",
                  "capo_rl.benchmarks.detector_bench"]


def test_wheel_install_imports_every_public_module(tmp_path):
    wheel_dir, site = tmp_path / "wheel", tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "-q", "-w", str(wheel_dir)],
                   check=True, cwd=tmp_path)
    (wheel,) = wheel_dir.glob("capo_rl-*.whl")
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
                   check=True, cwd=tmp_path)
    code = ("import importlib, capo_rl; "
            f"[importlib.import_module(m) for m in {PUBLIC_MODULES!r}]; "
            f"assert capo_rl.__file__.startswith({str(site)!r}), capo_rl.__file__; "
            "import capo_rl.envs.xarm6 as arm, capo_rl.envs.probe as probe, capo_rl.envs.ft_sensor as ft, "
            "capo_rl.envs.world as world, capo_rl.envs.scoring as scoring; "
            "assert all(p.is_file() for p in (arm.ASSET, probe.ASSET, ft.ASSET, world.ARENA_ASSET, "
            "scoring.SHIPPED_DETECTOR)); "
            "import gymnasium; assert 'capo_rl/SpineScan-v0' in gymnasium.registry; print('ok')")  # MJCF shipped
    # -I: isolated mode, so neither the checkout nor the editable install is on sys.path
    env_path = [sys.executable, "-I", "-c", f"import sys; sys.path.insert(0, {str(site)!r}); exec({code!r})"]
    out = subprocess.run(env_path, check=True, cwd=tmp_path, capture_output=True, text=True)
    assert out.stdout.strip() == "ok"
