"""Executors: where batches of trials run.

Executors take groups of batches (:func:`~eventsae.experiments.trials.plan_groups`;
a group's batches share one vectorised env) and call ``on_done(group, results per batch)``
as each group finishes.

``LocalExecutor`` runs groups in this process on one worker (the default).
``RayExecutor`` runs the same groups on a Ray cluster (``pip install eventsae[ray]``):
one :class:`~eventsae.experiments.worker.TrialWorker` actor per worker, each with its
own policy instance, kept busy with up to ``inflight`` groups; results come back to
the driver, which alone writes the database, group by group as they finish.

Both validate every condition on a worker (building each intervention against the
real policy and SAEs) before the first rollout, so bad input fails fast.
"""

from __future__ import annotations

import logging
from typing import Callable, Protocol, Sequence

from eventsae.experiments.protocol import EnvFactory, PolicyFactory, SAEFactory
from eventsae.experiments.trials import Batch, Condition, EngineConfig, TrialResult
from eventsae.experiments.worker import TrialWorker

log = logging.getLogger(__name__)

OnDone = Callable[[list[Batch], list[list[TrialResult]]], None]


class Executor(Protocol):
    def run(self, groups: Sequence[list[Batch]], conditions: Sequence[Condition], on_done: OnDone, *,
            env_factory: EnvFactory, policy_factory: PolicyFactory, sae_factory: SAEFactory | None,
            engine: EngineConfig) -> None: ...


class LocalExecutor:
    """In-process, one group at a time."""

    def __init__(self, torch_threads: int | None = None):
        self.torch_threads = torch_threads

    def run(self, groups, conditions, on_done, *, env_factory, policy_factory, sae_factory, engine) -> None:
        worker = TrialWorker(env_factory, policy_factory, sae_factory, engine, self.torch_threads)
        worker.validate(list(conditions))
        for g in groups:
            on_done(g, worker.run_group(g))


class RayExecutor:
    """Ray actors, one policy per actor.

    ``address``: an existing cluster (``"auto"`` or ``"ray://host:port"``); when Ray is not
    initialised and no address is given, a local instance is started with
    ``init_kwargs`` and shut down afterwards. ``torch_threads`` per actor defaults to
    ``num_cpus_per_worker`` so actors do not oversubscribe their cores.
    """

    def __init__(self, num_workers: int = 2, *, address: str | None = None, num_cpus_per_worker: float = 1.0,
                 inflight: int = 2, torch_threads: int | None = None, init_kwargs: dict | None = None):
        if num_workers < 1:
            raise ValueError("RayExecutor needs at least one worker")
        self.num_workers, self.address, self.cpus = num_workers, address, num_cpus_per_worker
        self.inflight = max(1, inflight)
        self.torch_threads = torch_threads or max(1, int(num_cpus_per_worker))
        self.init_kwargs = init_kwargs or {}

    @staticmethod
    def _ray():
        try:
            import ray
        except ImportError as exc:  # pragma: no cover - exercised only without ray
            raise RuntimeError("the ray executor needs Ray: pip install 'eventsae[ray]'") from exc
        return ray

    def run(self, groups, conditions, on_done, *, env_factory, policy_factory, sae_factory, engine) -> None:
        ray = self._ray()
        started = False
        if not ray.is_initialized():
            ray.init(address=self.address, **self.init_kwargs)
            started = True
        actor_cls = ray.remote(num_cpus=self.cpus)(TrialWorker)
        actors = [actor_cls.remote(env_factory, policy_factory, sae_factory, engine, self.torch_threads)
                  for _ in range(min(self.num_workers, max(1, len(groups))))]
        try:
            try:
                ray.get(actors[0].validate.remote(list(conditions)))
            except ray.exceptions.RayTaskError as err:
                raise err.as_instanceof_cause() from None
            queue = list(groups)
            pending: dict = {}
            free = {i: self.inflight for i in range(len(actors))}

            def submit() -> None:
                for i in free:
                    while free[i] > 0 and queue:
                        b = queue.pop(0)
                        pending[actors[i].run_group.remote(b)] = (i, b)
                        free[i] -= 1

            submit()
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                ref = ready[0]
                i, b = pending.pop(ref)
                free[i] += 1
                try:
                    results = ray.get(ref)
                except ray.exceptions.RayTaskError as err:
                    raise err.as_instanceof_cause() from None
                on_done(b, results)
                submit()
        finally:
            for a in actors:
                ray.kill(a)
            if started:
                ray.shutdown()


__all__ = ["Executor", "LocalExecutor", "RayExecutor"]
