"""The inference engine of ``eventsae serve``: batched forwards in a worker thread, under the governor.

Requests wait in a queue on the event loop. The batcher takes the first one and those queued behind it, waits up
to ``batch_window_ms`` for others until it has one from every open connection that sends observations (with one
such connection open it does not wait; connections that only send control messages are not waited for), and runs up to ``max_batch`` of them, whatever their steps, in one forward on a single worker thread,
so the event loop keeps answering metadata, pings and control messages while a forward runs; requests that
arrive during a forward form the next batch. A batch of rows at different steps carries each row's step
(:attr:`~eventsae.envs.base.Observation.steps`), which the policies pass on to their hooks
(:attr:`~eventsae.sites.ForwardInfo.row_steps`).

Each request names the intervention its chunk is computed under (its ``target``; the current one when it names
none) and, while a switch reaches its arm (:mod:`eventsae.serve.switch`), a ``source`` intervention whose live
chunk is computed beside it: a batch runs one forward per intervention its requests need (one, unless a switch is
under way). With a failure monitor (:mod:`eventsae.serve.monitor`), a hook at its site scores the live forward.

Each chunk is computed from ``policy.reset(B, seeds)`` with a seed per request (the episode's seed and t), so that
a sampling policy's chunk does not depend on the batch it ran in and the edited and unedited forwards of shadow
mode see the same noise. A :class:`~eventsae.protocols.ChunkSampler` (the flow VLA) gives its chunk's first
``action_horizon`` actions; any other :class:`~eventsae.protocols.PolicyLike` gives ``act(obs)`` as a chunk of one.

Per row the engine picks what to return (:class:`RowResult.status`):

* ``ok``: no edit is on; ``edited`` / ``edit_clipped``: the edit, within ``rho_max`` (clipped to it);
* ``edit_refused``: the edit exceeded ``rho_max`` somewhere (``refuse`` bound): the unedited chunk;
* ``fail_closed``: the edit met NaN/Inf in the activations or gave non-finite actions: the unedited chunk;
* ``shadow``: edited and unedited computed, the unedited returned; beside it the chunk live mode would have returned
  (the unedited one where live mode refuses the edit or fails closed) and that status;
* ``stop``: the chunk to return is itself non-finite: no actions at all.

The server then puts every chunk it sends, and shadow mode's live chunk, through the
:class:`~eventsae.serve.governor.ActionGovernor` from the arm's last sent action, just before sending (on the event
loop, one chunk per arm at a time), so the per-step change limit holds across batches, errors and connections.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from eventsae.envs.base import Observation
from eventsae.protocols import ChunkSampler, policy_action_horizon, supports
from eventsae.serve.config import GovernorConfig
from eventsae.serve.control import ActiveIntervention, ControlState
from eventsae.serve.governor import EditGovernor, RowEditReport
from eventsae.serve.protocol import ParsedRequest
from eventsae.sites import Intervention, capture, patch

log = logging.getLogger(__name__)


def action_horizon(policy: Any) -> int:
    """How many actions of a chunk the served policy means to execute open-loop (its declared ``action_horizon``,
    1 where it declares none)."""
    return policy_action_horizon(policy)


def policy_chunks(policy: Any, obs: Observation, seeds: list[int], horizon: int) -> np.ndarray:
    """float32 [B, horizon, action_dim]: one chunk per row of ``obs`` (see the module docstring)."""
    B = len(seeds)
    policy.reset(B, seeds=seeds)
    if supports(policy, ChunkSampler):
        return np.asarray(policy.sample_chunks(obs, np.arange(B)), np.float32)[:, :horizon]
    return np.asarray(policy.act(obs, slots=np.arange(B)), np.float32)[:, None, :]


def stack_observations(rows: list[Observation]) -> Observation:
    """One batched observation of observations (the first row's step and task; each row's step in ``steps`` when
    they differ, else ``steps`` None)."""
    per_row = np.concatenate([np.full(len(o.instruction), o.step, np.int64) if o.steps is None
                              else np.asarray(o.steps, np.int64) for o in rows])
    steps = None if (per_row == rows[0].step).all() else per_row
    return Observation(
        image=np.concatenate([o.image for o in rows]), proprio=np.concatenate([o.proprio for o in rows]),
        ee_pos=np.concatenate([o.ee_pos for o in rows]), gripper=np.concatenate([o.gripper for o in rows]),
        obj_pos=np.concatenate([o.obj_pos for o in rows]), goal_pos=np.concatenate([o.goal_pos for o in rows]),
        success=np.concatenate([o.success for o in rows]), step=rows[0].step,
        instruction=[i for o in rows for i in o.instruction], task=rows[0].task, steps=steps)


@dataclass
class Job:
    """One inference request waiting for the engine."""

    parsed: ParsedRequest
    seed: int
    received: float  # time.perf_counter() when the frame arrived
    future: asyncio.Future
    expired: bool = False
    target: ActiveIntervention | None = None  # the intervention to compute under (None: the current one)
    source: ActiveIntervention | None = None  # also compute under this one (a switch under way, eventsae.serve.switch)


@dataclass
class RowResult:
    status: str
    actions: np.ndarray | None  # float32 [H, A]; None for stop (and errors)
    intervention_id: int
    batch_size: int
    queue_ms: float
    infer_ms: float
    edit: RowEditReport | None = None
    shadow_status: str | None = None  # shadow mode: the status live mode would have had
    shadow_reasons: list[str] = field(default_factory=list)
    shadow_actions: np.ndarray | None = None  # shadow mode: the chunk live mode would have computed (before the
    # action governor, which the server applies to it as to the chunk it sends)
    error: str | None = None
    reasons: list[str] = field(default_factory=list)
    source_actions: np.ndarray | None = None  # the live chunk under the job's ``source`` (None: not asked, or failed)
    monitor_score: float | None = None  # the failure monitor's score of the live forward (eventsae.serve.monitor)


class Engine:
    """The batcher (a task on the event loop) and the forward pass (on one worker thread)."""

    def __init__(self, policy: Any, control: ControlState, governor: GovernorConfig,
                 *, max_batch: int, batch_window_s: float, threads: int, horizon: int, peers=lambda: 2,
                 monitor: Any = None):
        self.policy = policy
        self.monitor = monitor  # a ServedMonitor, or None
        self.control = control
        self.governor = governor
        self.max_batch = max_batch
        self.window = batch_window_s
        self.horizon = horizon
        self.peers = peers  # () -> open connections that send observations: with one, no other request can join
        # a batch, so none waits
        self.queue: asyncio.Queue[Job] = asyncio.Queue()
        self.pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="eventsae-serve-infer",
                                                          initializer=torch.set_num_threads, initargs=(threads,))
        self.batches = 0
        self._task: asyncio.Task | None = None

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="eventsae-serve-batcher")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
        self.pool.shutdown(wait=False, cancel_futures=True)

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = await self._gather(await self.queue.get())
            jobs = [j for j in batch if not (j.expired or j.future.done())]  # one forward, whatever the steps
            if not jobs:
                continue
            results = await self._compute(loop, jobs)
            self.batches += 1
            for j, r in zip(jobs, results):
                if not j.future.done():
                    j.future.set_result(r)

    async def _compute(self, loop: asyncio.AbstractEventLoop, jobs: list[Job]) -> list[RowResult]:
        """Each job's result under its target intervention, with the live chunk under its source where it has one:
        one forward per intervention the batch needs (one, unless a switch is under way)."""
        current = self.control.current
        groups: dict[int, tuple[ActiveIntervention, list[tuple[int, bool]]]] = {}
        for i, j in enumerate(jobs):
            target = j.target or current
            groups.setdefault(target.id, (target, []))[1].append((i, False))
            if j.source is not None and j.source.id != target.id:
                groups.setdefault(j.source.id, (j.source, []))[1].append((i, True))
        results: list[RowResult | None] = [None] * len(jobs)
        sources: dict[int, np.ndarray | None] = {}
        started = time.perf_counter()
        for active, members in groups.values():
            rows = [jobs[i] for i, _ in members]
            try:
                out = await loop.run_in_executor(self.pool, self.forward, rows, active, self.control.build(active),
                                                 started)
            except Exception as exc:  # a policy that raises: every request of the group gets an error frame
                log.exception("serve: the policy's forward failed")
                out = [RowResult("error", None, active.id, len(rows), 0.0, 0.0,
                                 error=f"policy forward failed: {type(exc).__name__}: {exc}"[:500]) for _ in rows]
            for (i, is_source), r in zip(members, out):
                if is_source:
                    sources[i] = r.actions
                else:
                    results[i] = r
        for i, src in sources.items():
            res = results[i]
            if res is not None:
                res.source_actions = src
        return [r for r in results if r is not None]

    async def _gather(self, first: Job) -> list[Job]:
        """``first`` and the requests that join it: those queued, then those that come within the window, until
        the batch has ``max_batch`` requests or one from every open connection that sends observations (with one
        such connection, none waits)."""
        loop = asyncio.get_running_loop()
        batch, until = [first], loop.time() + self.window
        while True:
            while len(batch) < self.max_batch and not self.queue.empty():
                batch.append(self.queue.get_nowait())
            left = until - loop.time()
            if len(batch) >= min(self.max_batch, self.peers()) or left <= 0:
                return batch
            try:
                async with asyncio.timeout(left):  # no task per wait, as wait_for makes
                    batch.append(await self.queue.get())
            except TimeoutError:
                return batch

    def forward(self, jobs: list[Job], active: ActiveIntervention, edit: Intervention | None,
                started: float) -> list[RowResult]:
        """The chunks of one batch (runs on the worker thread)."""
        t0 = time.perf_counter()
        obs = stack_observations([j.parsed.obs for j in jobs])
        seeds = [j.seed for j in jobs]
        B = len(jobs)
        reports: list[RowEditReport | None] = [None] * B
        edited = base = None
        spec = active.spec
        tap = None if self.monitor is None else self.monitor.tap()
        if edit is None or spec is None:
            with self._monitored(tap):
                base = policy_chunks(self.policy, obs, seeds, self.horizon)
        else:
            gov = EditGovernor(edit, self.governor.rho_max, self.governor.edit_bound)
            with patch(self.policy, spec.site, gov), self._monitored(None if spec.shadow else tap):
                edited = policy_chunks(self.policy, obs, seeds, self.horizon)
            reports = [gov.report(i) for i in range(B)]
            finite = np.isfinite(edited).reshape(B, -1).all(1)
            if spec.shadow or not finite.all() or any(r.refused or r.nonfinite for r in reports if r is not None):
                with self._monitored(tap if spec.shadow else None):
                    base = policy_chunks(self.policy, obs, seeds, self.horizon)
        infer_ms = 1000 * (time.perf_counter() - t0)
        queue_ms = [1000 * (started - j.received) for j in jobs]
        rows = [self._row(i, j, active, edited, base, reports[i], B, queue_ms[i], infer_ms) for i, j in enumerate(jobs)]
        if tap is not None:
            for r, score in zip(rows, tap.scores(B)):
                r.monitor_score = score
        return rows

    def _monitored(self, tap: Any) -> contextlib.AbstractContextManager:
        """The monitor's hook at its site during a forward (``tap`` None: none)."""
        if tap is None or self.monitor is None:
            return contextlib.nullcontext()
        return capture(self.policy, [self.monitor.site], tap)

    def _row(self, i: int, job: Job, active: ActiveIntervention, edited: np.ndarray | None, base: np.ndarray | None,
             rep: RowEditReport | None, B: int, queue_ms: float, infer_ms: float) -> RowResult:
        res = RowResult("ok", None, active.id, B, queue_ms, infer_ms, edit=rep)
        if edited is None:
            assert base is not None
            cand = base[i]
        else:
            live, status, reasons = self._live(i, edited, base, rep)
            if active.spec is not None and active.spec.shadow:
                # shadow: return the unedited chunk and report what live mode would have sent (its governor included)
                assert base is not None
                cand, res.status = base[i], "shadow"
                res.shadow_status, res.shadow_reasons = status, reasons
                res.shadow_actions = live if np.isfinite(live).all() else None
            else:
                cand, res.status = live, status
                res.reasons.extend(reasons)
        if not np.isfinite(cand).all():
            res.status, res.actions = "stop", None
            res.reasons.append("the policy's actions are NaN/Inf")
            return res
        res.actions = np.asarray(cand, np.float32)
        return res

    def _live(self, i: int, edited: np.ndarray, base: np.ndarray | None,
              rep: RowEditReport | None) -> tuple[np.ndarray, str, list[str]]:
        """The chunk live mode returns for row ``i`` of an edited forward, its status and the reasons."""
        if rep is not None and rep.refused:
            assert base is not None
            return base[i], "edit_refused", [f"edit exceeded rho_max={self.governor.rho_max} (max rho {rep.max_rho:.3g})"]
        if (rep is not None and rep.nonfinite) or not np.isfinite(edited[i]).all():
            assert base is not None
            return base[i], "fail_closed", ["NaN/Inf in the edited activations or actions: unedited chunk returned"]
        return edited[i], ("edit_clipped" if rep is not None and rep.clipped_tokens else "edited"), []


__all__ = ["Engine", "Job", "RowResult", "action_horizon", "policy_chunks", "stack_observations"]
