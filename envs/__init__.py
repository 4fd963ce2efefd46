"""capo_rl.envs: the robotic-ultrasound world (xArm6, probe, spine phantom, B-mode imaging).

Installed as ``capo_rl.envs``; it never imports the learners in ``capo_rl`` proper.
The world itself arrives with its own issue; this package is its home.
"""
