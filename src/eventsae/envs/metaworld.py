"""Meta-World 3.x as a :class:`~eventsae.envs.base.BatchEnv`.

``n`` Meta-World environments of one task run in-process and are stepped together.
Observations are Meta-World's fully observable (MT) 39-D vectors (goal included, which
the scripted experts need), split into named fields, plus a rendered image.

Episodes are reproducible from (task, variation index, seed): the variation index fixes
the object/goal placement (see :mod:`eventsae.envs.suites` for the mapping); the seed
picks the instruction paraphrase (Meta-World's dynamics are deterministic once the
placement is fixed). Success is latched: Meta-World's ``info['success']`` is per step. A task whose
:class:`~eventsae.envs.suites.TaskSpec` sets ``success_tolerance`` succeeds instead when Meta-World's own
``info['obj_to_target']`` is at most that many metres (the task's calibration). Every observation after a step
carries the step's phase flags (:data:`eventsae.envs.base.PHASES`: reached, grasped, lifted, placed; all False
after reset and after ``set_state``, which restores no per-step info).

Simulator state layout (float64 [state_dim], from :meth:`MetaWorldBatchEnv.get_states`)::

    [0]        variation index
    [1]        episode seed
    [2]        step t
    [3]        latched success (0/1)
    [4:43]     Meta-World observation vector at t (39; it frame-stacks the previous step)
    [43:]      mujoco.mj_getState(..., mjSTATE_INTEGRATION): time, qpos, qvel, act,
               warm start, ctrl, applied forces, mocap pose, ...

Restoring it (:meth:`MetaWorldBatchEnv.set_state`) re-creates the variation's placement
when env i holds another one, then sets the MuJoCo state and Meta-World's step counter
and frame-stack, so stepping on with the same actions reproduces the same frames and
states bit for bit.
"""

from __future__ import annotations

import logging
import warnings
import zlib
from typing import Sequence

import mujoco  # noqa: E402  (after render: MUJOCO_GL)
import numpy as np

from eventsae.envs.base import (
    LIFT_HEIGHT,
    PHASES,
    REACH_RADIUS,
    STATE_HEADER,
    CameraConfig,
    Observation,
    check_state_row,
)
from eventsae.envs.render import BatchRenderer  # sets MUJOCO_GL before mujoco is imported
from eventsae.envs.suites import instruction_for, task_spec

log = logging.getLogger(__name__)

OBS_DIM = 39
_H = len(STATE_HEADER)
_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION

_RAND_VECS: dict[tuple[str, int], np.ndarray] = {}


def variation_rng(task: str, variation: int) -> np.random.Generator:
    """The generator that Meta-World's own reset sampling uses for ``variation`` of ``task``."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([zlib.crc32(task.encode()), int(variation)])))


def _check_index(kind: str, value, where: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or int(value) < 0:
        raise ValueError(f"{where}: {kind} must be a non-negative integer, got {value!r}")
    return int(value)


class MetaWorldBatchEnv:
    """A batch of ``n`` Meta-World environments of ``task`` (see module docstring).

    ``render=False`` skips rendering (images then have shape [B, 0, 0, 3]);
    ``mesh_max_faces`` caps the triangles per mesh used for rendering (None: full meshes).
    """

    action_dim = 4

    def __init__(self, task: str, n: int, *, image_size: int = 64, camera: CameraConfig | None = None,
                 max_steps: int | None = None, render: bool = True, mesh_max_faces: int | None = 1000):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
        from metaworld.policies import ENV_POLICY_MAP

        spec = task_spec(task)  # ValueError listing valid tasks
        if task not in ALL_V3_ENVIRONMENTS or task not in ENV_POLICY_MAP:
            raise ValueError(f"task {task!r} has no Meta-World environment or scripted expert in this metaworld version")
        if not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"{task}: number of environments must be a positive integer, got {n!r}")
        if not isinstance(image_size, (int, np.integer)) or image_size < 8:
            raise ValueError(f"{task}: image_size must be an integer >= 8, got {image_size!r}")
        if max_steps is not None and (not isinstance(max_steps, (int, np.integer)) or max_steps < 1):
            raise ValueError(f"{task}: max_steps must be a positive integer, got {max_steps!r}")
        self.task = task
        self.n = int(n)
        self.image_size = int(image_size)
        self.max_steps = int(max_steps if max_steps is not None else spec.max_steps)
        self.success_tolerance = spec.success_tolerance
        self.camera = camera if camera is not None else CameraConfig()
        self.rendering = bool(render)
        self._envs = []
        self._renderer: BatchRenderer | None = None
        try:
            cls = ALL_V3_ENVIRONMENTS[task]
            for _ in range(self.n):
                env = cls()
                env._set_task_called = True
                if env._partially_observable:
                    env._partially_observable = False  # MT setting: the goal is in the observation
                    env.__dict__.pop("sawyer_observation_space", None)  # cached_property: recompute bounds
                env.max_path_length = self.max_steps
                self._envs.append(env)
            self._expert = ENV_POLICY_MAP[task]()
            m0 = self._envs[0].model
            self.state_dim = _H + OBS_DIM + int(mujoco.mj_stateSize(m0, _STATE_SPEC))
            if self.rendering:
                self._renderer = BatchRenderer(m0, self.image_size, self.camera, key=self._envs[0].model_name,
                                               mesh_max_faces=mesh_max_faces)
        except BaseException:
            self.close()
            raise
        self._obs = np.zeros((self.n, OBS_DIM), np.float64)
        self._t = np.full(self.n, -1, np.int64)  # -1: not reset yet
        self._success = np.zeros(self.n, bool)
        self._variation = np.full(self.n, -1, np.int64)
        self._seed = np.full(self.n, -1, np.int64)
        self._instruction = [""] * self.n
        self._phases = np.zeros((self.n, len(PHASES)), bool)
        self._obj_z0 = np.zeros(self.n, np.float64)
        size = self.image_size if self.rendering else 0
        self._images = np.zeros((self.n, size, size, 3), np.uint8)

    # ------------------------------------------------------------------ episodes

    def _rand_vec(self, env, variation: int) -> np.ndarray:
        """Meta-World's reset vector for ``variation``: the task's own sampler, seeded by the index."""
        key = (self.task, variation)
        if key not in _RAND_VECS:
            env._freeze_rand_vec = False
            env.seeded_rand_vec = True
            env.np_random = variation_rng(self.task, variation)
            env.reset()  # runs the task's sampling and rejection rule
            _RAND_VECS[key] = np.array(env._last_rand_vec, np.float64, copy=True)
        return _RAND_VECS[key]

    def _reset_env(self, i: int, variation: int, seed: int) -> None:
        env = self._envs[i]
        rand_vec = self._rand_vec(env, variation)
        env._last_rand_vec = rand_vec.copy()
        env._freeze_rand_vec = True
        obs, _ = env.reset()  # mj_resetData inside: no history carries over
        self._obs[i] = obs
        self._t[i] = 0
        self._success[i] = False
        self._phases[i] = False
        self._obj_z0[i] = obs[6]
        self._variation[i] = variation
        self._seed[i] = seed
        self._instruction[i] = instruction_for(self.task, seed)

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
        """Apply ``actions`` float [B, 4] (clipped to [-1, 1]: dx, dy, dz, gripper; positive closes).

        ``active`` (bool [B], optional): only these envs are simulated and rendered; the others
        keep their state and image (an episode whose outcome is already decided) while the
        step counter of every env advances.
        """
        t = self._common_step("step")
        if t >= self.max_steps:
            raise RuntimeError(f"{self.task}: episode is over (t = {t} = max_steps); call reset")
        a = np.asarray(actions, np.float64)
        if a.shape != (self.n, self.action_dim):
            raise ValueError(f"{self.task}: actions must have shape ({self.n}, {self.action_dim}), got {a.shape}")
        run = np.ones(self.n, bool) if active is None else np.asarray(active, bool)
        if run.shape != (self.n,):
            raise ValueError(f"{self.task}: active must be a bool mask of shape ({self.n},), got {run.shape}")
        bad = ~np.isfinite(a).all(axis=1) & run
        if bad.any():
            raise ValueError(f"{self.task}: non-finite actions for envs {np.flatnonzero(bad).tolist()} at t = {t}")
        a = np.clip(a, -1.0, 1.0)
        for i, env in enumerate(self._envs):
            self._t[i] += 1
            if not run[i]:
                continue
            obs, _, _, _, info = env.step(a[i])
            self._obs[i] = obs
            placed = self._placed(info)
            self._phases[i] = (np.linalg.norm(obs[0:3] - obs[4:7]) <= REACH_RADIUS, bool(info["grasp_success"]),
                               obs[6] >= self._obj_z0[i] + LIFT_HEIGHT, placed)
            self._success[i] |= placed
            self._render(i)
        return self.observe()

    def _placed(self, info: dict) -> bool:
        """This step's success: Meta-World's flag, or ``obj_to_target <= success_tolerance`` when the task sets one."""
        if self.success_tolerance is None:
            return bool(info["success"])
        return bool(info["obj_to_target"] <= self.success_tolerance)

    def _common_step(self, what: str) -> int:
        if (self._t < 0).any():
            raise RuntimeError(f"{self.task}: {what} before reset (envs {np.flatnonzero(self._t < 0).tolist()})")
        if (self._t != self._t[0]).any():
            raise RuntimeError(f"{self.task}: envs are at different steps {self._t.tolist()} (after set_state); "
                               "restore every env to the same step before stepping")
        return int(self._t[0])

    def observe(self) -> Observation:
        """The observation at the current step (after reset, step or set_state)."""
        t = self._common_step("observe")
        o = self._obs
        ee = o[:, 0:3].astype(np.float32)
        grip = o[:, 3].astype(np.float32)
        return Observation(
            image=self._images.copy(),
            proprio=np.concatenate([ee, grip[:, None]], axis=1),
            ee_pos=ee,
            gripper=grip,
            obj_pos=o[:, 4:7].astype(np.float32),
            goal_pos=o[:, 36:39].astype(np.float32),
            success=self._success.copy(),
            step=t,
            instruction=list(self._instruction),
            task=self.task,
            phases=self._phases.copy(),
        )

    @property
    def variations(self) -> np.ndarray:
        """int64 [B] variation index of each env's episode (-1 before reset)."""
        return self._variation.copy()

    @property
    def seeds(self) -> np.ndarray:
        """int64 [B] episode seed of each env (-1 before reset)."""
        return self._seed.copy()

    @property
    def raw_observations(self) -> np.ndarray:
        """float64 [B, 39] Meta-World observation vectors at the current step."""
        return self._obs.copy()

    # ------------------------------------------------------------------ expert

    def expert_actions(self) -> np.ndarray:
        """float32 [B, 4] Meta-World scripted expert action for the current state, clipped to [-1, 1]."""
        self._common_step("expert_actions")
        out = np.empty((self.n, self.action_dim), np.float32)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the experts warn when their gains saturate; the env clips anyway
            for i in range(self.n):
                out[i] = self._expert.get_action(self._obs[i])
        return np.clip(out, -1.0, 1.0)

    # ------------------------------------------------------------------ state

    def get_states(self) -> np.ndarray:
        """float64 [B, state_dim] full simulator state of every env (layout: module docstring)."""
        if (self._t < 0).any():
            raise RuntimeError(f"{self.task}: get_states before reset")
        out = np.empty((self.n, self.state_dim), np.float64)
        for i, env in enumerate(self._envs):
            out[i, :_H] = (self._variation[i], self._seed[i], self._t[i], float(self._success[i]))
            out[i, _H:_H + OBS_DIM] = self._obs[i]
            mujoco.mj_getState(env.model, env.data, out[i, _H + OBS_DIM:], _STATE_SPEC)
        return out

    def set_state(self, i: int, state: np.ndarray) -> None:
        """Restore env ``i`` to ``state`` (one row of :meth:`get_states` of a ``task`` env).

        The env takes the state's variation (re-created if it held another one), seed,
        step, success latch and MuJoCo state; its image is re-rendered.
        """
        s, variation, seed, t = check_state_row(self, i, state)
        env = self._envs[i]
        if self._variation[i] != variation or self._t[i] < 0:
            self._reset_env(i, variation, seed)
        self._seed[i] = seed
        self._instruction[i] = instruction_for(self.task, seed)
        mj_state = s[_H + OBS_DIM:]
        mujoco.mj_setState(env.model, env.data, mj_state, _STATE_SPEC)
        mujoco.mj_forward(env.model, env.data)  # derived quantities (poses for rendering, contacts)
        # mj_forward's constraint solver rewrites the warm start, which the next step starts
        # from; set the state again so the continuation is bit-for-bit the original one.
        mujoco.mj_setState(env.model, env.data, mj_state, _STATE_SPEC)
        obs = s[_H:_H + OBS_DIM].copy()
        env.curr_path_length = t
        env._prev_obs = obs[:18].copy()  # Meta-World frame-stacks the previous step's first 18 entries
        env._last_stable_obs = obs.copy()
        env._did_see_sim_exception = False
        self._obs[i] = obs
        self._t[i] = t
        self._success[i] = bool(s[3])
        self._phases[i] = False  # (_obj_z0[i] is this variation's: set_state resets an env holding another one)
        self._render(i)

    # ------------------------------------------------------------------ rendering

    def _render(self, i: int) -> None:
        if self._renderer is not None:
            env = self._envs[i]
            self._renderer.render(env.model, env.data, self._images[i])

    def render_markers(self, i: int, points: np.ndarray, *, radius: float = 0.012,
                       rgba: Sequence[float] = (0.0, 1.0, 0.0, 1.0)) -> np.ndarray:
        """Image uint8 [H, W, 3] of env i with unlit spheres at world ``points`` [K, 3] (for checks and figures)."""
        if self._renderer is None:
            raise RuntimeError(f"{self.task}: rendering is off")
        env = self._envs[i]
        out = np.empty((self.image_size, self.image_size, 3), np.uint8)
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        return self._renderer.render(env.model, env.data, out, [(p, radius, rgba) for p in pts])

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points [..., 3] -> (column, row) pixel coordinates [..., 2] in this env's images."""
        if self._renderer is None:
            raise RuntimeError(f"{self.task}: rendering is off")
        return self._renderer.project(points, self._envs[0].data)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        for env in self._envs:
            env.close()
        self._envs = []

    def __enter__(self) -> "MetaWorldBatchEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
