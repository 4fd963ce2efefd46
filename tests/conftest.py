"""Test-session set-up shared by every test module."""

import os

# MuJoCo picks its OpenGL backend when it is first imported, and torchrl imports dm_control (hence
# mujoco) on its own import: choose the headless backend before any test module imports either.
os.environ.setdefault("MUJOCO_GL", "egl")
