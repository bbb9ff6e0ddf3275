"""Runs batches of trials: one policy instance, cached envs and SAEs (one per Ray actor); the envs live on one
env thread, so a group can step half its rows while the policy acts on the other half.

A phase-gated condition (``Condition.phase``) edits a row only at the steps the online phase detector puts it in
that phase: each env part of a group with such a condition runs an :class:`~eventsae.events.online_phase.
OnlinePhaseDetector` over its rows (new at each episode start), updated at every observation from the end effector,
the object and the gripper command last sent (the action's last column; none yet at step 0: read as open), and before
each policy forward the worker sets each gated edit's gate (:class:`~eventsae.interventions.GatedIntervention`) on
its rows in that phase. A trial's diagnostics then carry ``gate_steps``, the steps its gate was on. An injection
aligned by phase (:class:`~eventsae.interventions.InjectEdit` whose source has ``align == "phase"``) is told each
of its rows' phase from the same detector before each forward.
"""

from __future__ import annotations

import contextlib
import inspect
import logging
import os
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import Any, cast

import numpy as np
import torch

from eventsae import interventions as iv
from eventsae.envs.base import PHASES
from eventsae.events.online_phase import OnlinePhaseDetector
from eventsae.events.vlm import PHASES as EVENT_PHASES
from eventsae.experiments.engine.protocol import EnvFactory, EnvLike, PolicyFactory, SAEFactory
from eventsae.experiments.engine.trials import Batch, Condition, EngineConfig, TrialResult
from eventsae.interventions import SlotRouter
from eventsae.protocols import SAELike
from eventsae.rollout_loop import take_rows
from eventsae.sites import patch
from eventsae.stats import final_distance

log = logging.getLogger(__name__)


def condition_hook(cond: Condition, sae, policy, n_slots: int = 0) -> iv._Base | iv.GatedIntervention | None:
    """The intervention callable of a condition, validated against the policy (None for the baseline); a phase-gated
    condition's edit inside a :class:`~eventsae.interventions.GatedIntervention` of ``n_slots`` slots, all off until
    its caller switches them on."""
    spec = cond.edit()
    if spec is None:
        return None
    fn = iv.build_intervention(spec, sae, policy)
    return fn if cond.phase is None else iv.GatedIntervention(fn, n_slots)


def phase_gates(batches: list[Batch], starts, sizes, ivs) -> list[tuple[int, int, iv.GatedIntervention, int]]:
    """(first row, rows, gate, phase index into :data:`eventsae.events.vlm.PHASES`) of each phase-gated condition of
    a group."""
    return [(int(start), int(size), fn, EVENT_PHASES.index(str(b.condition.phase)))
            for b, start, size, fn in zip(batches, starts, sizes, ivs) if isinstance(fn, iv.GatedIntervention)]


def phase_injects(starts, sizes, ivs) -> list[tuple[int, int, iv.InjectEdit, int]]:
    """(first row, rows, injection, -1) of each injection of a group aligned by phase (its rows' phases are set like
    a gate's; the -1 stands where a gate has its phase)."""
    return [(int(start), int(size), fn, -1) for start, size, fn in zip(starts, sizes, ivs)
            if isinstance(fn, iv.InjectEdit) and fn.source.align == "phase"]


def trial_diagnostics(fn, n: int) -> dict[int, dict]:
    """Per trial (slot) of a batch of ``n``: its intervention's diagnostics (none for the baseline), with
    ``gate_steps`` (the steps its gate was on) for a phase-gated one."""
    diag = fn.diagnostics.summary() if fn is not None else {}
    if isinstance(fn, iv.GatedIntervention):
        diag = {j: {**diag.get(j, {}), "gate_steps": int(fn.steps_on[j]) if j < fn.steps_on.size else 0}
                for j in range(n)}
    return diag


def usable_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not on Linux
        return os.cpu_count() or 1


class EnvThread:
    """The one thread that builds, resets, steps and closes every env of a worker.

    MuJoCo's EGL context is current on the thread that created it (another thread gets
    EGL_BAD_ACCESS), so a worker's envs live their whole life on this thread; the policy
    acts on the caller's thread, which lets a pipelined group (:meth:`TrialWorker.run_group`)
    step one half of its rows while the policy computes the other half's actions.
    """

    def __init__(self) -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="eventsae-env")

    def submit(self, fn, *args, **kwargs) -> Future:
        return self._pool.submit(fn, *args, **kwargs)

    def call(self, fn, *args, **kwargs):
        return self._pool.submit(fn, *args, **kwargs).result()

    def close(self) -> None:
        self._pool.shutdown(wait=True)


@dataclass
class _Part:
    """Rows ``[start, start + n)`` of a group, run on their own env batch of ``env.n >= n`` rows; env rows
    past ``n`` are padding (reset with row 0's episode, never acted on or stepped). Recorded arrays are
    [steps + 1, env rows, 3]; :meth:`stacked` returns the part's own rows."""

    start: int
    n: int
    env: EnvLike
    obs: Any = None  # the part's latest ObservationLike
    ee: list = dc_field(default_factory=list)
    obj: list = dc_field(default_factory=list)
    goal: list = dc_field(default_factory=list)
    acts: list = dc_field(default_factory=list)  # [n, A] per step
    success: np.ndarray = dc_field(default_factory=lambda: np.zeros(0, bool))
    first: np.ndarray = dc_field(default_factory=lambda: np.zeros(0, np.int64))
    phase_first: np.ndarray | None = None  # int64 [env rows, len(PHASES)]: first step each phase was seen, -1 never; None unknown
    steps: int = 0
    pending: Future | None = None
    detector: OnlinePhaseDetector | None = None  # over the env rows, when a phase-gated condition runs in the group

    def observe(self, obs) -> None:
        self.obs = obs
        self.ee.append(np.asarray(obs.ee_pos, np.float64))
        self.obj.append(np.asarray(obs.obj_pos, np.float64))
        self.goal.append(np.asarray(obs.goal_pos, np.float64))

    def latch_phases(self, obs, rows: np.ndarray, reset: bool = False) -> None:
        """Latch this step's phase flags (``obs.phases``, bool [env rows, len(PHASES)]) on ``rows`` (bool [env rows])
        at step ``self.steps``; an env that reports none (at reset, or at any later step) leaves them unknown."""
        ph = getattr(obs, "phases", None)
        if ph is None or (self.phase_first is None and not reset):
            self.phase_first = None
            return
        ph = np.asarray(ph, bool)
        if ph.shape != (len(rows), len(PHASES)):
            raise ValueError(f"observation phases have shape {ph.shape}, expected ({len(rows)}, {len(PHASES)})")
        if self.phase_first is None:
            self.phase_first = np.full(ph.shape, -1, np.int64)
        new = ph & rows[:, None] & (self.phase_first < 0)
        self.phase_first[new] = self.steps

    def phase_steps(self, row: int) -> dict[str, int | None] | None:
        """Row ``row``'s first step of each phase (None never), or None when unknown."""
        if self.phase_first is None:
            return None
        return {ph: int(s) if s >= 0 else None for ph, s in zip(PHASES, self.phase_first[row])}

    def stacked(self, name: str, length: int) -> np.ndarray:
        """[length, n, ...]: the recorded rows, the last one repeated (a part that ended early keeps its state)."""
        a = np.stack(getattr(self, name))[:, : self.n]
        if a.shape[0] < length:
            a = np.concatenate([a, np.repeat(a[-1:], length - a.shape[0], axis=0)])
        return a


class TrialWorker:
    """Holds one policy; ``run_group`` rolls batches of one task out together on vectorised envs.

    ``pipeline`` (default: on when this worker has two or more cores): a group's rows are split in
    two halves on two env batches, and the env thread steps one half while the policy acts on the
    other; the policy then uses one core less. Off: one env batch, act and step in turn. A row's
    actions depend on its own observations only, so both give the same trials (up to the float
    rounding of batched forwards of other sizes).
    """

    def __init__(self, env_factory: EnvFactory, policy_factory: PolicyFactory, sae_factory: SAEFactory | None,
                 engine: EngineConfig, torch_threads: int | None = None, pipeline: bool | None = None):
        if torch_threads:
            torch.set_num_threads(int(torch_threads))
        self.env_factory, self.policy_factory, self.sae_factory = env_factory, policy_factory, sae_factory
        self.engine = engine
        cores = int(torch_threads) if torch_threads else usable_cores()
        self.pipeline = cores >= 2 if pipeline is None else bool(pipeline)
        self._policy = None
        self._saes: dict[str, SAELike] = {}
        self._envs: dict[tuple[str, int, int], EnvLike] = {}
        self._env_thread: EnvThread | None = None

    @property
    def policy(self):
        if self._policy is None:
            self._policy = self.policy_factory()
        return self._policy

    def sae(self, site: str):
        if site not in self._saes:
            if self.sae_factory is None:
                raise iv.InterventionError(f"a condition at {site!r} needs an SAE but no SAE factory was given")
            self._saes[site] = self.sae_factory(site)
        return self._saes[site]

    def validate(self, conditions: list[Condition]) -> int:
        """Build every condition's intervention once (raises on bad input); returns how many."""
        for c in conditions:
            condition_hook(c, self.sae(c.site) if c.site else None, self.policy)
        return len(conditions)

    @property
    def env_thread(self) -> EnvThread:
        if self._env_thread is None:
            self._env_thread = EnvThread()
        return self._env_thread

    def _env(self, task: str, n: int, part: int = 0):
        """The cached env batch of ``n`` rows of ``task`` (``part``: which of a pipelined group's two), built on the env thread."""
        key = (task, n, part)
        if key not in self._envs:
            while len(self._envs) >= self.MAX_CACHED_ENVS:  # groups of many sizes: keep memory bounded
                old = self._envs.pop(next(iter(self._envs)))
                if hasattr(old, "close"):
                    self.env_thread.call(old.close)
            self._envs[key] = self.env_thread.call(self.env_factory, task, n)
        return self._envs[key]

    # Enough for every task of the default suite at one batch size, two env batches each when pipelined
    # (a study reuses one worker across sweeps).
    MAX_CACHED_ENVS = 16

    def close(self) -> None:
        """Close the cached envs (on their thread) and stop the env thread."""
        if self._env_thread is not None:
            for env in self._envs.values():
                if hasattr(env, "close"):
                    self._env_thread.call(env.close)
            self._env_thread.close()
            self._env_thread = None
        self._envs.clear()

    @staticmethod
    def _takes(fn, name: str) -> bool:
        try:
            return name in inspect.signature(fn).parameters
        except (TypeError, ValueError):
            return False

    def _reset_policy(self, n: int, seeds: list[int]) -> None:
        reset = self.policy.reset
        reset(n, seeds=seeds) if self._takes(reset, "seeds") else reset(n)

    def run_batch(self, batch: Batch) -> list[TrialResult]:
        return self.run_group([batch])[0]

    def run_group(self, batches: list[Batch]) -> list[list[TrialResult]]:
        """Roll out batches of one task together (rows in order); returns each batch's results.

        Each step is one policy forward per part of the rows (one part, or two when pipelined),
        with each batch's intervention applied to its own rows at its site
        (:class:`~eventsae.interventions.SlotRouter`, rows chosen by env slot).
        """
        t0 = time.perf_counter()
        if not batches:
            return []
        task = batches[0].task
        if any(b.task != task for b in batches):
            raise ValueError(f"a group runs batches of one task; got {sorted({b.task for b in batches})}")
        sizes = [len(b.seeds) for b in batches]
        starts = np.cumsum([0] + sizes[:-1])
        n = int(sum(sizes))
        seeds = [int(s) for b in batches for s in b.seeds]
        variations = [int(v) for b in batches for v in b.variations]
        ivs = [condition_hook(b.condition, self.sae(b.condition.site) if b.condition.site else None, self.policy,
                              len(b.seeds)) for b in batches]
        routes: dict[str, list] = {}
        for b, start, size, fn in zip(batches, starts, sizes, ivs):
            if fn is not None:
                routes.setdefault(cast(str, b.condition.site), []).append((int(start), size, fn))  # not the baseline
        # Rows whose outcome is decided (success latched) leave the policy batch and the
        # simulation when the policy takes slots and the env an active mask; a pipelined
        # group needs slots (each half's forward names its rows).
        subset_policy = self._takes(self.policy.act, "slots")
        pipelined = self.pipeline and subset_policy and n >= 2
        parts = self._parts(task, n, pipelined)
        subset_env = self._takes(parts[0].env.step, "active")
        # the engine's max_steps caps the env's horizon (a task's own, e.g. 58 for pick-place), as record's does
        env_steps = int(parts[0].env.max_steps)
        max_steps = min(self.engine.max_steps, env_steps) if self.engine.max_steps else env_steps
        resets = []
        for p in parts:
            pad = int(p.env.n) - p.n
            resets.append(self.env_thread.submit(p.env.reset, variations[p.start : p.start + p.n] + [variations[p.start]] * pad,
                                                 seeds[p.start : p.start + p.n] + [seeds[p.start]] * pad))
        for p, f in zip(parts, resets):
            p.observe(f.result())
            p.success = np.asarray(p.obs.success, bool).copy()
            p.success[p.n :] = True  # padding rows: decided from the start
            p.first = np.where(p.success, 0, -1)
            p.latch_phases(p.obs, np.arange(len(p.success)) < p.n, reset=True)
        self._reset_policy(n, seeds)
        threads_before = torch.get_num_threads()
        if pipelined and threads_before > 1:
            torch.set_num_threads(threads_before - 1)  # the env thread takes a core
        try:
            with contextlib.ExitStack() as stack:
                for site, rs in routes.items():
                    stack.enter_context(patch(self.policy, site, rs[0][2] if len(rs) == 1 and n == rs[0][1] else SlotRouter(rs)))
                self._roll(parts, batches, starts, sizes, ivs, seeds, task, n, max_steps, subset_policy, subset_env)
        finally:
            for p in parts:  # an error mid-group: let the env thread finish its step before anything else
                if p.pending is not None:
                    with contextlib.suppress(Exception):
                        p.pending.result()
            torch.set_num_threads(threads_before)
        steps_run = max(p.steps for p in parts)
        ee_a, obj_a, goal_a = (np.concatenate([p.stacked(k, steps_run + 1) for p in parts], axis=1) for k in ("ee", "obj", "goal"))
        A = int(getattr(parts[0].env, "action_dim", 0) or 0)
        act_a = (np.concatenate([p.stacked("acts", steps_run) if p.acts else np.zeros((steps_run, p.n, A), np.float32)
                                 for p in parts], axis=1)
                 if steps_run else np.zeros((0, n, A), np.float32))  # [T, n, A]
        first = np.concatenate([p.first[: p.n] for p in parts])
        phase_steps = [p.phase_steps(r) for p in parts for r in range(p.n)]
        part_steps = np.concatenate([np.full(p.n, p.steps) for p in parts])
        elapsed = time.perf_counter() - t0
        out = []
        for b, start, fn in zip(batches, starts, ivs):
            diag = trial_diagnostics(fn, len(b.seeds))
            res = []
            for j, (seed, var) in enumerate(zip(b.seeds, b.variations)):
                i = int(start) + j
                end = int(first[i]) if first[i] >= 0 else int(part_steps[i])
                res.append(TrialResult(
                    condition=b.condition.id, task=task, seed=int(seed), variation=int(var), success=bool(first[i] >= 0),
                    steps=end, steps_to_success=int(first[i]) if first[i] >= 0 else None,
                    final_ee_goal_dist=final_distance(ee_a[end, i], goal_a[end, i]),
                    final_obj_goal_dist=final_distance(obj_a[end, i], goal_a[end, i]),
                    ee_path=ee_a[: end + 1, i].astype(np.float32), diagnostics=diag.get(j, {}), batch=b.key,
                    actions=act_a[:end, i].astype(np.float32),
                    elapsed_s=elapsed / n, phase_steps=phase_steps[i],
                ))
            out.append(res)
        return out

    def _parts(self, task: str, n: int, pipelined: bool) -> list[_Part]:
        """The group's rows on one env batch, or in two halves on two. Pipelined halves run on env batches of
        half the engine's group (padded when the group is smaller and the env steps a subset), so every group
        of a task reuses the same two batches instead of building one per group size."""
        if not pipelined:
            return [_Part(0, n, self._env(task, n, 0))]
        n0 = (n + 1) // 2
        cap = max(n0, ((self.engine.group_rows or self.engine.batch_size) + 1) // 2)
        first = self._env(task, cap, 0)
        if self._takes(first.step, "active"):
            return [_Part(0, n0, first), _Part(n0, n - n0, self._env(task, cap, 1))]
        return [_Part(0, n0, self._env(task, n0, 0)), _Part(n0, n - n0, self._env(task, n - n0, 1))]

    @staticmethod
    def _set_gates(p: _Part, gates: list) -> None:
        """Update ``p``'s phase detector (made at its first step: the episodes' start) with its latest observation
        and the gripper command last sent, then switch each gate on for its rows of ``p`` that are in its phase
        (``gates``: (first row, rows, gate, phase index), :func:`phase_gates`) and tell each phase-aligned injection
        (:func:`phase_injects`, phase index -1) its rows' phases."""
        if not gates:
            return
        if p.detector is None:
            p.detector = OnlinePhaseDetector(len(p.success))
        grip = p.acts[-1][:, -1] if p.acts else np.zeros(len(p.success))  # [env rows]; step 0: no command yet
        obj = getattr(p.obs, "obj_pos", None)
        phase = p.detector.update(np.asarray(p.obs.ee_pos), grip, None if obj is None else np.asarray(obj))
        for start, size, gate, ph in gates:
            lo, hi = max(start, p.start), min(start + size, p.start + p.n)
            if lo >= hi:
                continue
            rows = np.arange(lo, hi) - p.start  # the gate's rows in this part
            if isinstance(gate, iv.InjectEdit):
                gate.set_phases(rows + p.start - start, phase[rows])
                continue
            gate.set_gate(rows + p.start - start, phase[rows] == ph, running=~p.success[rows])

    def _roll(self, parts: list[_Part], batches, starts, sizes, ivs, seeds, task, n, max_steps, subset_policy,
              subset_env) -> None:
        """Step every part until all its rows succeed or ``max_steps``; with two parts, the env thread
        steps one while the policy acts on the other. Before each part's forward its phase gates are set."""
        gates = phase_gates(batches, starts, sizes, ivs) + phase_injects(starts, sizes, ivs)

        def finished(p: _Part) -> bool:
            return bool(p.success.all()) or p.steps >= max_steps

        while True:
            busy = False
            for p in parts:
                if p.pending is not None:
                    obs = p.pending.result()
                    p.pending = None
                    p.steps += 1
                    p.observe(obs)
                    now = np.asarray(obs.success, bool)
                    p.latch_phases(obs, ~p.success)  # rows still running (decided ones are not stepped)
                    p.first[now & ~p.success] = p.steps
                    p.success |= now
                if finished(p):
                    continue
                success = np.concatenate([q.success[: q.n] for q in parts])
                for start, size, fn in zip(starts, sizes, ivs):
                    if fn is not None:
                        fn.diagnostics.active_slots = {int(i) for i in np.flatnonzero(~success[start : start + size])}
                self._set_gates(p, gates)
                live = np.flatnonzero(~p.success)
                if subset_policy and (live.size < p.n or len(parts) > 1):
                    part = np.asarray(self.policy.act(take_rows(p.obs, live), slots=p.start + live))
                    actions = np.zeros((len(p.success), part.shape[1]), part.dtype)  # decided rows: not simulated
                    actions[live] = part
                else:
                    actions = np.asarray(self.policy.act(p.obs))
                if not np.all(np.isfinite(actions)):
                    bad = p.start + int(np.flatnonzero(~np.isfinite(actions).all(axis=1))[0])
                    b = int(np.searchsorted(starts, bad, side="right") - 1)
                    raise RuntimeError(f"policy returned non-finite actions under {batches[b].condition.id} on {task} "
                                       f"(seed {seeds[bad]}, step {p.steps})")
                p.acts.append(np.asarray(actions, np.float32))
                p.pending = (self.env_thread.submit(p.env.step, actions, active=~p.success) if subset_env
                             else self.env_thread.submit(p.env.step, actions))
                busy = True
            if not busy and all(p.pending is None for p in parts):
                return


__all__ = ["EnvThread", "TrialWorker", "condition_hook", "phase_gates", "phase_injects", "trial_diagnostics", "usable_cores"]
