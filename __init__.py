"""Stubborn: humanoid motion tracking for the Unitree G1 (29 DoF)."""

import os

# MuJoCo picks its OpenGL backend when it is first imported, so the headless default (Mesa's EGL)
# is set here, before any subpackage imports mujoco. Users can still choose glfw or osmesa.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
