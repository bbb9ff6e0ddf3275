"""Run a sweep of trials into the trial database, resumably.

    summary = run_trials(db_path(run), engine, requests, env_factory=..., policy_factory=...,
                         sae_factory=..., executor=LocalExecutor())

``requests`` are conditions (run on every task of the engine) or (condition, tasks)
pairs; the baseline is added on every task used. Batches whose trials are all in the
database are skipped; the rest run (locally or on Ray) in groups
(:func:`~eventsae.experiments.engine.trials.plan_groups`), each group committed in one
transaction, so killing the sweep at any moment and running it again loses no finished
group, repeats none, and ends with the same table as an uninterrupted sweep.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from eventsae.experiments.engine.db import TrialDB
from eventsae.experiments.engine.executors import Executor, LocalExecutor
from eventsae.experiments.engine.protocol import EnvFactory, PolicyFactory, SAEFactory
from eventsae.experiments.engine.trials import (
    Batch,
    Condition,
    EngineConfig,
    Request,
    TrialResult,
    normalise_requests,
    plan_batches,
    plan_groups,
)
from eventsae.rundir import RunDirError, stage_lock

log = logging.getLogger(__name__)


@dataclass
class SweepSummary:
    n_trials: int  # trials the requests ask for
    n_done_before: int  # of those, already in the database
    n_run: int  # run now
    n_batches_run: int


def run_trials(path: Path, engine: EngineConfig, requests: Sequence[Condition | Request], *, env_factory: EnvFactory,
               policy_factory: PolicyFactory, sae_factory: SAEFactory | None = None, executor: Executor | None = None,
               progress: bool = True) -> SweepSummary:
    conds = [c for c, _ in normalise_requests(requests, engine)]
    batches = plan_batches(engine, requests)
    # one writer per trial database: a second process is refused naming the first (sqlite alone would let both
    # run the same trials and fail on the second insert)
    with stage_lock(Path(path).parent), TrialDB.open(path, engine) as db:
        db.register(conds)
        done = db.done_keys()
        todo: list[list[Batch]] = []
        n_before = 0
        for group in plan_groups(engine, batches):
            run = []
            for b in group:
                keys = b.trial_keys()
                have = sum(k in done for k in keys)
                n_before += have
                if have == 0:
                    run.append(b)
                elif have != len(keys):
                    raise RunDirError(f"{path}: batch {b.key} is partly recorded ({have}/{len(keys)} trials); "
                                      "the database was written with other batches - use a new run directory")
            if run:
                todo.append(run)
        n_total = sum(len(b.seeds) for b in batches)
        n_todo = sum(len(b.seeds) for g in todo for b in g)
        log.info("sweep: %d trials requested, %d already recorded, %d to run in %d groups", n_total, n_before, n_todo,
                 len(todo))
        if not todo:
            return SweepSummary(n_total, n_before, 0, 0)
        from rich.progress import Progress

        n_run = 0
        with Progress(disable=not progress, transient=True) as bar:
            task = bar.add_task("trials", total=n_todo)

            def on_done(group: list[Batch], results: list[list[TrialResult]]) -> None:
                nonlocal n_run
                flat = [r for rs in results for r in rs]
                db.write(flat)  # one transaction per group
                n_run += len(flat)
                bar.advance(task, len(flat))

            (executor or LocalExecutor()).run(todo, conds, on_done, env_factory=env_factory, policy_factory=policy_factory,
                                              sae_factory=sae_factory, engine=engine)
        return SweepSummary(n_total, n_before, n_run, sum(len(g) for g in todo))


__all__ = ["run_trials", "SweepSummary"]
