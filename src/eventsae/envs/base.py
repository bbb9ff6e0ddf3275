"""The built-in environments' data types (the batched :class:`Observation`, the camera) and their shared base.

:class:`SimBatchEnv` holds what the in-process simulator envs (Meta-World's and LIBERO's) share: the argument
checks, the episode bookkeeping (step, success latch, variation and seed per env), reset, the step's checks and
loop, the state rows' header, state restore and rendering's plumbing; each env fills in its simulator's part.

The env interface itself, :class:`~eventsae.protocols.BatchEnv` (re-exported here), lives in
:mod:`eventsae.protocols`: a batch env steps ``n`` environments of one task together
(synchronously: they share the step index ``t``). Observations are batched numpy arrays;
actions are float [B, action_dim] in [-1, 1].
"""

from __future__ import annotations

import abc
import functools
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Self, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from eventsae.protocols import BatchEnv, RolloutEnvFactory

if TYPE_CHECKING:
    from eventsae.envs.render import BatchRenderer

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


def _check_index(kind: str, value, where: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or int(value) < 0:
        raise ValueError(f"{where}: {kind} must be a non-negative integer, got {value!r}")
    return int(value)


class SimBatchEnv(abc.ABC):
    """The scaffolding of a batch of ``n`` in-process simulator envs of one ``task``, stepped together.

    A subclass builds its simulators, calls :meth:`_check_sizes` and :meth:`_init_episodes`, and fills in
    :meth:`_reset_env`, :meth:`_env_actions`, :meth:`_step_env`, :meth:`_write_state`, :meth:`_set_env_state`,
    :meth:`_mj`, :meth:`observe` and :meth:`close`. State rows are float64 [state_dim]: :data:`STATE_HEADER`, then
    the simulator's own part.
    """

    task: str
    n: int
    image_size: int
    action_dim: int
    max_steps: int
    state_dim: int
    rendering: bool
    _renderer: BatchRenderer | None

    @staticmethod
    def _check_sizes(task: str, n, image_size, max_steps) -> None:
        """ValueError naming ``task`` unless ``n`` >= 1, ``image_size`` >= 8 and ``max_steps`` (None or >= 1) are
        integers."""
        if not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"{task}: number of environments must be a positive integer, got {n!r}")
        if not isinstance(image_size, (int, np.integer)) or image_size < 8:
            raise ValueError(f"{task}: image_size must be an integer >= 8, got {image_size!r}")
        if max_steps is not None and (not isinstance(max_steps, (int, np.integer)) or max_steps < 1):
            raise ValueError(f"{task}: max_steps must be a positive integer, got {max_steps!r}")

    def _init_episodes(self) -> None:
        """The per-env bookkeeping before the first reset: step -1, no success, variation and seed -1, black
        images uint8 [B, image_size, image_size, 3] ([B, 0, 0, 3] when not rendering)."""
        self._t = np.full(self.n, -1, np.int64)  # -1: not reset yet
        self._success = np.zeros(self.n, bool)
        self._variation = np.full(self.n, -1, np.int64)
        self._seed = np.full(self.n, -1, np.int64)
        size = self.image_size if self.rendering else 0
        self._images = np.zeros((self.n, size, size, 3), np.uint8)

    # ------------------------------------------------------------------ the simulator's part

    @abc.abstractmethod
    def _reset_env(self, i: int, variation: int, seed: int) -> None:
        """Start env i's episode of ``variation`` at t = 0 (sets ``_t``, ``_success``, ``_variation``, ``_seed``)."""

    @property
    def _action_widths(self) -> tuple[int, ...]:
        """The action widths :meth:`step` takes (the first is named first in its error)."""
        return (self.action_dim,)

    @abc.abstractmethod
    def _env_actions(self, a: np.ndarray, run: np.ndarray) -> np.ndarray:
        """float64 [B, width] finite where ``run`` (bool [B]) -> the simulator's actions [B, ...], clipped."""

    @abc.abstractmethod
    def _step_env(self, i: int, action: np.ndarray) -> None:
        """Simulate one step of env i with its row of :meth:`_env_actions` (latching its success)."""

    @abc.abstractmethod
    def _write_state(self, i: int, out: np.ndarray) -> None:
        """Write env i's simulator state into ``out`` float64 [state_dim - len(STATE_HEADER)]."""

    @abc.abstractmethod
    def _set_env_state(self, i: int, sim: np.ndarray, t: int) -> None:
        """Restore env i's simulator from ``sim`` (a state row past its header) at step ``t``; env i already
        holds the row's variation and seed."""

    @abc.abstractmethod
    def _mj(self, i: int) -> tuple[Any, Any]:
        """Env i's (MjModel, MjData)."""

    @abc.abstractmethod
    def observe(self) -> Observation:
        """The observation at the current step (after reset, step or set_state)."""

    @abc.abstractmethod
    def close(self) -> None: ...

    # ------------------------------------------------------------------ episodes

    def reset(self, variations: Sequence[int], seeds: Sequence[int]) -> Observation:
        """Start an episode in every env: env i gets variation ``variations[i]`` and ``seeds[i]``."""
        variations, seeds = list(variations), list(seeds)
        if len(variations) != self.n or len(seeds) != self.n:
            raise ValueError(f"{self.task}: reset needs {self.n} variations and seeds, got {len(variations)} and {len(seeds)}")
        v = [_check_index("variation", x, f"{self.task} env {i}") for i, x in enumerate(variations)]
        s = [_check_index("seed", x, f"{self.task} env {i}") for i, x in enumerate(seeds)]
        for i in range(self.n):
            self._reset_env(i, v[i], s[i])
            self._render(i)
        return self.observe()

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> Observation:
        """Apply ``actions`` float [B, width] (one of the env's action widths: see :meth:`_env_actions`), clipped
        to [-1, 1].

        ``active`` (bool [B], optional): only these envs are simulated and rendered; the others keep their state
        and image (an episode whose outcome is already decided) while the step counter of every env advances.
        """
        t = self._common_step("step")
        if t >= self.max_steps:
            raise RuntimeError(f"{self.task}: episode is over (t = {t} = max_steps); call reset")
        a = np.asarray(actions, np.float64)
        widths = self._action_widths
        if a.ndim != 2 or a.shape[0] != self.n or a.shape[1] not in widths:
            shapes = " or ".join(f"({self.n}, {w})" for w in widths)
            raise ValueError(f"{self.task}: actions must have shape {shapes}, got {a.shape}")
        run = np.ones(self.n, bool) if active is None else np.asarray(active, bool)
        if run.shape != (self.n,):
            raise ValueError(f"{self.task}: active must be a bool mask of shape ({self.n},), got {run.shape}")
        bad = ~np.isfinite(a).all(axis=1) & run
        if bad.any():
            raise ValueError(f"{self.task}: non-finite actions for envs {np.flatnonzero(bad).tolist()} at t = {t}")
        a = self._env_actions(a, run)
        for i in range(self.n):
            self._t[i] += 1
            if not run[i]:
                continue
            self._step_env(i, a[i])
            self._render(i)
        return self.observe()

    def _common_step(self, what: str) -> int:
        """The step every env is at; RuntimeError before reset or when the envs are at different steps."""
        if (self._t < 0).any():
            raise RuntimeError(f"{self.task}: {what} before reset (envs {np.flatnonzero(self._t < 0).tolist()})")
        if (self._t != self._t[0]).any():
            raise RuntimeError(f"{self.task}: envs are at different steps {self._t.tolist()} (after set_state); "
                               "restore every env to the same step before stepping")
        return int(self._t[0])

    @property
    def variations(self) -> np.ndarray:
        """int64 [B] variation index of each env's episode (-1 before reset)."""
        return self._variation.copy()

    @property
    def seeds(self) -> np.ndarray:
        """int64 [B] episode seed of each env (-1 before reset)."""
        return self._seed.copy()

    # ------------------------------------------------------------------ state

    def get_states(self) -> np.ndarray:
        """float64 [B, state_dim] full simulator state of every env (layout: the env module's docstring)."""
        if (self._t < 0).any():
            raise RuntimeError(f"{self.task}: get_states before reset")
        out = np.empty((self.n, self.state_dim), np.float64)
        h = len(STATE_HEADER)
        for i in range(self.n):
            out[i, :h] = (self._variation[i], self._seed[i], self._t[i], float(self._success[i]))
            self._write_state(i, out[i, h:])
        return out

    def set_state(self, i: int, state: np.ndarray) -> None:
        """Restore env ``i`` to ``state`` (one row of :meth:`get_states` of a ``task`` env).

        The env takes the state's variation (its episode is reset first when it held another one), seed, step,
        success latch and simulator state (the env module's layout); its image is re-rendered.
        """
        s, variation, seed, t = check_state_row(self, i, state)
        if self._variation[i] != variation or self._t[i] < 0:
            self._reset_env(i, variation, seed)
        self._seed[i] = seed
        self._set_env_state(i, s[len(STATE_HEADER):], t)
        self._t[i] = t
        self._success[i] = bool(s[3])
        self._render(i)

    # ------------------------------------------------------------------ rendering

    def _render(self, i: int) -> None:
        """Render env i's image into ``_images[i]`` (nothing when rendering is off)."""
        if self._renderer is not None:
            model, data = self._mj(i)
            self._renderer.render(model, data, self._images[i])

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points [..., 3] -> (column, row) pixel coordinates [..., 2] in env 0's images."""
        if self._renderer is None:
            raise RuntimeError(f"{self.task}: rendering is off")
        return self._renderer.project(points, self._mj(0)[1])

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def meta_world_env_factory(image_size: int = 64, **kwargs) -> RolloutEnvFactory:
    """The default env factory of the stages that simulate: ``(task, n) ->`` a batch of Meta-World envs
    rendering ``image_size`` x ``image_size`` frames (``kwargs`` go to ``MetaWorldBatchEnv`` too)."""
    from eventsae.envs import make_env

    return functools.partial(make_env, image_size=image_size, **kwargs)


__all__ = ["BatchEnv", "CameraConfig", "Observation", "SimBatchEnv", "meta_world_env_factory"]
