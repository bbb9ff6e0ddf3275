"""The embedded simulated world: batched Meta-World environments, task suites, instructions.

``MUJOCO_GL`` defaults to ``egl`` on machines without a display; importing this package
sets it before MuJoCo is loaded.
"""

from eventsae.envs.base import BatchEnv, CameraConfig, Observation
from eventsae.envs.gl import gl_backend  # first: sets MUJOCO_GL before anything imports mujoco
from eventsae.envs.suites import (
    EVAL_VARIATIONS,
    SUITES,
    TRAIN_VARIATIONS,
    TaskSpec,
    all_instructions,
    get_suite,
    instruction_for,
    instruction_index,
    max_steps_for,
    task_names,
    task_spec,
)


def make_env(task: str, n: int, **kwargs) -> "BatchEnv":
    """A batch env for ``task`` (Meta-World); ``kwargs`` go to :class:`MetaWorldBatchEnv`."""
    from eventsae.envs.metaworld import MetaWorldBatchEnv

    return MetaWorldBatchEnv(task, n, **kwargs)


__all__ = [
    "BatchEnv", "CameraConfig", "Observation", "TaskSpec", "SUITES", "TRAIN_VARIATIONS", "EVAL_VARIATIONS",
    "get_suite", "task_spec", "task_names", "instruction_for", "instruction_index", "all_instructions",
    "max_steps_for",
    "make_env", "gl_backend",
]
