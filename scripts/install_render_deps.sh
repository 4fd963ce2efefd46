#!/usr/bin/env bash
# Offscreen OpenGL for MuJoCo's scene pictures (benchmarks/ultrasound_figures.py, tests/envs/test_scene.py):
# Mesa's EGL (MUJOCO_GL=egl, the default capo_rl.envs sets) and OSMesa (MUJOCO_GL=osmesa), from Debian.
# Installs only what is missing; needs root (or sudo) on a Debian/Ubuntu machine.
set -euo pipefail
packages=(libegl-mesa0 libgl1-mesa-dri libosmesa6)
missing=()
for p in "${packages[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -eq 0 ]; then exit 0; fi
sudo_cmd=""; [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
$sudo_cmd apt-get install -y --no-install-recommends "${missing[@]}" || {
  $sudo_cmd apt-get update && $sudo_cmd apt-get install -y --no-install-recommends "${missing[@]}"; }
