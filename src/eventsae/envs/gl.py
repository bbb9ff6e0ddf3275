"""OpenGL backend choice for MuJoCo rendering (imported before MuJoCo itself)."""

from __future__ import annotations

import os


def gl_backend() -> str:
    """The OpenGL backend to use: $MUJOCO_GL, else ``glfw`` with a display, else ``egl``."""
    backend = os.environ.get("MUJOCO_GL", "").strip().lower()
    if backend:
        return backend
    return "glfw" if os.environ.get("DISPLAY") else "egl"


# MuJoCo (and gymnasium's renderer) read MUJOCO_GL when mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", gl_backend())
