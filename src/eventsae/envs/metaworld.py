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
from typing import Any, Sequence

import mujoco  # noqa: E402  (after render: MUJOCO_GL)
import numpy as np

from eventsae.envs.base import (
    LIFT_HEIGHT,
    PHASES,
    REACH_RADIUS,
    STATE_HEADER,
    CameraConfig,
    Observation,
    SimBatchEnv,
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


class MetaWorldBatchEnv(SimBatchEnv):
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
        self._check_sizes(task, n, image_size, max_steps)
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
        self._init_episodes()
        self._obs = np.zeros((self.n, OBS_DIM), np.float64)
        self._instruction = [""] * self.n
        self._phases = np.zeros((self.n, len(PHASES)), bool)
        self._obj_z0 = np.zeros(self.n, np.float64)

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

    def _env_actions(self, a: np.ndarray, run: np.ndarray) -> np.ndarray:
        """float [B, 4] (dx, dy, dz, gripper; positive closes) clipped to [-1, 1]."""
        return np.clip(a, -1.0, 1.0)

    def _step_env(self, i: int, action: np.ndarray) -> None:
        obs, _, _, _, info = self._envs[i].step(action)
        self._obs[i] = obs
        placed = self._placed(info)
        self._phases[i] = (np.linalg.norm(obs[0:3] - obs[4:7]) <= REACH_RADIUS, bool(info["grasp_success"]),
                           obs[6] >= self._obj_z0[i] + LIFT_HEIGHT, placed)
        self._success[i] |= placed

    def _placed(self, info: dict) -> bool:
        """This step's success: Meta-World's flag, or ``obj_to_target <= success_tolerance`` when the task sets one."""
        if self.success_tolerance is None:
            return bool(info["success"])
        return bool(info["obj_to_target"] <= self.success_tolerance)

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

    def _write_state(self, i: int, out: np.ndarray) -> None:
        env = self._envs[i]
        out[:OBS_DIM] = self._obs[i]
        mujoco.mj_getState(env.model, env.data, out[OBS_DIM:], _STATE_SPEC)

    def _set_env_state(self, i: int, sim: np.ndarray, t: int) -> None:
        """Meta-World's observation and MuJoCo state of env i (its instruction follows its restored seed)."""
        env = self._envs[i]
        self._instruction[i] = instruction_for(self.task, int(self._seed[i]))
        mj_state = sim[OBS_DIM:]
        mujoco.mj_setState(env.model, env.data, mj_state, _STATE_SPEC)
        mujoco.mj_forward(env.model, env.data)  # derived quantities (poses for rendering, contacts)
        # mj_forward's constraint solver rewrites the warm start, which the next step starts
        # from; set the state again so the continuation is bit-for-bit the original one.
        mujoco.mj_setState(env.model, env.data, mj_state, _STATE_SPEC)
        obs = sim[:OBS_DIM].copy()
        env.curr_path_length = t
        env._prev_obs = obs[:18].copy()  # Meta-World frame-stacks the previous step's first 18 entries
        env._last_stable_obs = obs.copy()
        env._did_see_sim_exception = False
        self._obs[i] = obs
        self._phases[i] = False  # (_obj_z0[i] is this variation's: set_state resets an env holding another one)

    # ------------------------------------------------------------------ rendering

    def _mj(self, i: int) -> tuple[Any, Any]:
        env = self._envs[i]
        return env.model, env.data

    def render_markers(self, i: int, points: np.ndarray, *, radius: float = 0.012,
                       rgba: Sequence[float] = (0.0, 1.0, 0.0, 1.0)) -> np.ndarray:
        """Image uint8 [H, W, 3] of env i with unlit spheres at world ``points`` [K, 3] (for checks and figures)."""
        if self._renderer is None:
            raise RuntimeError(f"{self.task}: rendering is off")
        env = self._envs[i]
        out = np.empty((self.image_size, self.image_size, 3), np.uint8)
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        return self._renderer.render(env.model, env.data, out, [(p, radius, rgba) for p in pts])

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        for env in self._envs:
            env.close()
        self._envs = []
