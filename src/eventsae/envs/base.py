"""The environment interface every eventsae stage codes against.

A :class:`BatchEnv` steps ``n`` environments of one task together (synchronously: they
share the step index ``t``). Observations are batched numpy arrays; actions are
float [B, action_dim] in [-1, 1].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Sequence, runtime_checkable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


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
    distance: float = Field(1.0, gt=0)
    azimuth: float = 135.0
    elevation: float = -35.0
    name: str | None = None
    rotate_180: bool = False
    flip_vertical: bool = False


@runtime_checkable
class BatchEnv(Protocol):
    """A batch of ``n`` environments of one task, stepped together."""

    task: str
    n: int
    action_dim: int
    max_steps: int
    image_size: int
    state_dim: int

    def reset(self, variations: Sequence[int], seeds: Sequence[int]) -> Observation:
        """Start one episode per env: env i gets ``variations[i]`` and ``seeds[i]``."""
        ...

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> Observation:
        """Apply actions float [B, action_dim] in [-1, 1]; returns the observation at t + 1.

        Optional ``active`` bool [B]: simulate only these envs (the others hold still); an
        env may omit the argument, and callers then step every env."""
        ...

    def observe(self) -> Observation:
        """The observation at the current step (after reset, step or set_state)."""
        ...

    def get_states(self) -> np.ndarray:
        """float64 [B, state_dim]: full simulator state of every env at the current step."""
        ...

    def set_state(self, i: int, state: np.ndarray) -> None:
        """Restore env i to a state from :meth:`get_states` so the rollout restarts from it."""
        ...

    def expert_actions(self) -> np.ndarray:
        """float32 [B, action_dim]: the scripted expert's action for the current state."""
        ...

    def close(self) -> None:
        ...
