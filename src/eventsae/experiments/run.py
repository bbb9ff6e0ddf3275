"""Running an experiment: first the parity check of every site it edits (:mod:`eventsae.experiments.parity`, cached
per site; a failed check refuses the sweep), then its plan's trials into ``<run>/experiments/trials.sqlite``
(resumably, on the given executor), then ``<run>/experiments/<name>/plan.json`` (with the parity results), its
tables as CSV (numbers) and Markdown (formatted) and its figure."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from eventsae.config import ParitySettings
from eventsae.experiments.engine.db import TrialDB
from eventsae.experiments.engine.executors import Executor
from eventsae.experiments.engine.runner import run_trials
from eventsae.experiments.engine.trials import EngineConfig
from eventsae.experiments.parity import check_parity
from eventsae.experiments.registry import (
    ExperimentError,
    ExperimentPlan,
    ExperimentSpec,
    experiment_kind,
    get_experiment,
)
from eventsae.experiments.tables import write_table
from eventsae.io import atomic_write_json
from eventsae.layout import PLAN_FILE, RunLayout


@dataclass
class TrialSetting:
    """Where and how an experiment's trials run: the (sub-)run directory, the engine config shared by every
    experiment of that trial database, the env / policy / SAE factories and the executor."""

    run: Path
    engine: EngineConfig | None
    factories: dict = field(default_factory=dict)  # env_factory, policy_factory, sae_factory
    executor: Executor | None = None
    progress: bool = True
    world: str = "metaworld"  # metaworld | toy (the engine's built-in test world: no recorded activations)
    device: str | None = None  # where the experiment's own SAE work runs (its codes, offline metrics): cuda | cpu | auto
    parity: ParitySettings = field(default_factory=ParitySettings)  # the parity check before the trials


def run_experiment(run_dir: Path, plan: ExperimentPlan, engine: EngineConfig, *, env_factory, policy_factory,
                   sae_factory=None, executor: Executor | None = None, progress: bool = True,
                   table_kwargs: dict | None = None, offline: dict | None = None,
                   parity: ParitySettings | None = None) -> dict[str, pd.DataFrame]:
    """Check parity at every site the plan edits (``parity``: its settings, default on), run the plan's trials into
    ``<run>/experiments/trials.sqlite`` and write its tables (and figure).

    ``offline``: the fidelity experiment's offline metrics per site (fve, alive_frac, l0). Raises
    :class:`~eventsae.experiments.parity.ParityError` before any trial when a site fails the parity check.
    """
    spec = get_experiment(experiment_kind(plan.name))
    if spec.tables is None:
        raise ExperimentError(f"experiment {spec.name} has no trial tables")
    layout = RunLayout(run_dir)
    out = layout.experiment(plan.name)
    checked = check_parity(run_dir, engine, plan.requests, env_factory=env_factory, policy_factory=policy_factory,
                           sae_factory=sae_factory, executor=executor, settings=parity)
    run_trials(layout.trials_db, engine, plan.requests, env_factory=env_factory, policy_factory=policy_factory,
               sae_factory=sae_factory, executor=executor, progress=progress)
    atomic_write_json(out / PLAN_FILE, {"name": plan.name, "layout": plan.layout, "meta": plan.meta,
                                          "parity": [r.row() for r in checked]})
    if checked:
        write_table(out, "parity", pd.DataFrame([r.row() for r in checked]), "Parity check of the hook (identity edit)")
    with TrialDB.open(layout.trials_db, engine) as db:
        kw = dict(table_kwargs or {})
        if offline is not None:
            kw["offline"] = offline
        tables = spec.tables(db, plan, **kw)
    for name, df in tables.items():
        write_table(out, name, df, spec.table_titles.get(name, name))
    if spec.figure is not None:
        spec.figure(tables, out)
    return tables


def run_planned(spec: ExperimentSpec, setting: TrialSetting, cfg: Any, *, offline: dict | None = None,
                name: str | None = None) -> tuple[ExperimentPlan, dict[str, pd.DataFrame]]:
    """Plan ``cfg`` (a ``spec.Config``) in the setting's run, run the trials and write the tables; ``name``: another
    instance folder (``zero_out__<stream>``)."""
    if spec.plan is None or setting.engine is None:
        raise ExperimentError(f"experiment {spec.name} plans no trials of its own (or no engine config was given)")
    plan = spec.plan(setting.run, cfg, setting.engine)
    if name is not None:
        plan.name = name
    tables = run_experiment(setting.run, plan, setting.engine, executor=setting.executor, progress=setting.progress,
                            offline=offline, table_kwargs={"seed": cfg.seed} if spec.seeded_tables else None,
                            parity=setting.parity, **setting.factories)
    return plan, tables


__all__ = ["TrialSetting", "run_experiment", "run_planned"]
