# Type stub for the checker only (pyright's stubPath, see [tool.pyright] in pyproject.toml).
# MuJoCo's Python API (MjModel, MjData, mj_* functions, mjt* enums) lives in compiled pybind11
# modules that ship no type information, so a checker sees none of it; here every attribute of
# the top-level package is Any. Submodules (mujoco.egl, mujoco.glfw, ...) still resolve to the
# installed package's Python sources.
from typing import Any

def __getattr__(name: str) -> Any: ...
