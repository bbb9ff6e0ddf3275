"""The built-in environments' data types: the batched :class:`Observation` and the camera.

The env interface itself, :class:`~eventsae.protocols.BatchEnv` (re-exported here), lives in
:mod:`eventsae.protocols`: a batch env steps ``n`` environments of one task together
(synchronously: they share the step index ``t``). Observations are batched numpy arrays;
actions are float [B, action_dim] in [-1, 1].
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from eventsae.protocols import BatchEnv, RolloutEnvFactory

STATE_HEADER = ("variation", "seed", "t", "success")
"""The first entries of every env state row (``get_states``), before the simulator's own state."""

PHASES = ("reached", "grasped", "lifted", "placed")
"""The behavioural phases a Meta-World env reports per step (:attr:`Observation.phases`), from Meta-World's own
``info`` and observation: ``reached`` the end effector within :data:`REACH_RADIUS` of the object, ``grasped``
Meta-World's grasp measure of the task (``grasp_success``; meaningless on some tasks, e.g. drawer-close, where it
is always 1: a task's ``phases`` leave it out there), ``lifted`` the object's height at least :data:`LIFT_HEIGHT` above its height at reset,
``placed`` the task's success test at this step (not latched). Which of them a task's success hinges on is its
:attr:`~eventsae.envs.suites.TaskSpec.phases`."""

REACH_RADIUS = 0.05
"""metres between the end effector and the object that count as ``reached``."""

LIFT_HEIGHT = 0.02
"""metres above the object's height at reset that count as ``lifted``."""


def check_state_row(env, i, state) -> tuple[np.ndarray, int, int, int]:
    """Validate one state row for env ``i`` of a batch env (``task``, ``n``, ``state_dim``, ``max_steps``).

    Returns (the row as float64 [state_dim], variation, seed, t); IndexError / ValueError naming the task,
    the env and what is wrong otherwise.
    """
    if not isinstance(i, (int, np.integer)) or not 0 <= i < env.n:
        raise IndexError(f"{env.task}: env index {i!r} out of range [0, {env.n})")
    s = np.asarray(state, np.float64)
    if s.shape != (env.state_dim,):
        raise ValueError(f"{env.task} env {i}: state has shape {s.shape}, expected ({env.state_dim},) "
                         "(a state of another task?)")
    if not np.isfinite(s).all():
        raise ValueError(f"{env.task} env {i}: state holds non-finite values")
    head = s[:len(STATE_HEADER)]
    if (head[:3] != np.round(head[:3])).any() or (head[:3] < 0).any() or head[3] not in (0.0, 1.0):
        raise ValueError(f"{env.task} env {i}: state header {head.tolist()} is not (variation, seed, t, success)")
    variation, seed, t = (int(x) for x in head[:3])
    if t > env.max_steps:
        raise ValueError(f"{env.task} env {i}: state is at step {t} > max_steps {env.max_steps}")
    return s, variation, seed, t


@dataclass
class Observation:
    """One batched observation (B = number of environments)."""

    image: np.ndarray        # uint8 [B, H, W, 3], upright (top of the scene at row 0)
    proprio: np.ndarray      # float32 [B, 4]: end-effector xyz (m) and gripper opening in [0, 1]
    ee_pos: np.ndarray       # float32 [B, 3]
    gripper: np.ndarray      # float32 [B] opening, 1 = fully open
    obj_pos: np.ndarray      # float32 [B, 3] main object position (Meta-World obs[4:7])
    goal_pos: np.ndarray     # float32 [B, 3]
    success: np.ndarray      # bool [B], latched: True once the task succeeded at some step <= t
    step: int                # env step index t of this observation (0 after reset)
    instruction: list[str]   # per env
    task: str
    # bool [B, len(PHASES)] at this step (not latched); None: the env has none (keyword-only, so subclasses may add
    # fields without defaults)
    phases: np.ndarray | None = field(default=None, kw_only=True)
    # int64 [B]: each row's own step, when the rows are at different steps (a served batch gathers requests of
    # different clients); None: every row is at ``step``. Policies pass it on as ForwardInfo.row_steps.
    steps: np.ndarray | None = field(default=None, kw_only=True)


class CameraConfig(BaseModel):
    """Camera of the rendered image.

    Default: a free camera looking at ``lookat`` from ``distance`` metres at the given
    azimuth/elevation (degrees), framing gripper, objects and goal markers on the table;
    its image needs no flip. ``name`` selects one of the model's named cameras instead
    (Meta-World's ``corner``/``corner2`` render upside down and ``corner3`` rotated: set
    ``rotate_180`` or ``flip_vertical`` accordingly).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    lookat: tuple[float, float, float] = (0.0, 0.7, 0.1)
    distance: float = Field(default=1.0, gt=0)
    azimuth: float = 135.0
    elevation: float = -35.0
    name: str | None = None
    rotate_180: bool = False
    flip_vertical: bool = False


def meta_world_env_factory(image_size: int = 64, **kwargs) -> RolloutEnvFactory:
    """The default env factory of the stages that simulate: ``(task, n) ->`` a batch of Meta-World envs
    rendering ``image_size`` x ``image_size`` frames (``kwargs`` go to ``MetaWorldBatchEnv`` too)."""
    from eventsae.envs import make_env

    return functools.partial(make_env, image_size=image_size, **kwargs)


__all__ = ["BatchEnv", "CameraConfig", "Observation", "meta_world_env_factory"]
