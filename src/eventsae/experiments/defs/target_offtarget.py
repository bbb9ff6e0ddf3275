"""Target / off-target zero-out (tab:target-offtarget-zeroout): the feature that scores highest for an event
cluster, zeroed on the cluster's own task and on another task."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from eventsae import stats
from eventsae.experiments.engine.db import TrialDB
from eventsae.experiments.engine.trials import EngineConfig
from eventsae.experiments.registry import (
    ExperimentError,
    ExperimentPlan,
    ExperimentSkipped,
    ExperimentSpec,
    ReportSection,
    Seed,
    TokenSet,
    register_experiment,
    study_default,
)
from eventsae.experiments.run import run_planned
from eventsae.experiments.tables import (
    arm_phase_columns,
    condition_trials,
    paired_outcomes,
    site_rankings,
    sr_columns,
    zero_condition,
)
from eventsae.ranking.scoring import RankingResult
from eventsae.rundir import RunDirError


class TargetOffTargetSettings(BaseModel):
    """The study's ``experiments.target_offtarget`` section."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    clusters_per_task: int = Field(default=3, ge=0, description="0: no target/off-target probe")


class TargetOffTargetConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    site: str
    clusters_per_task: int = Field(default=study_default("clusters_per_task", TargetOffTargetSettings), gt=0,
                                   description="event clusters drawn per task")
    token_kind: TokenSet = Field(default=None, description="edit only tokens of this kind (default: all)")
    seed: Seed = Field(default=study_default("seed"), description="seed of the cluster and off-task draws")


def plan_target_offtarget(cfg: TargetOffTargetConfig, engine: EngineConfig, rankings: RankingResult) -> ExperimentPlan:
    if len(engine.tasks) < 2:
        raise ExperimentError("the target/off-target probe needs at least two tasks")
    rng = np.random.default_rng(cfg.seed)
    cl = rankings.clusters.reset_index(drop=True)
    reqs, layout = [], []
    alive = np.flatnonzero(rankings.alive)
    for task in engine.tasks:
        rows = cl.index[cl["task"].astype(str) == task].to_numpy()  # pyright: ignore[reportCallIssue, reportArgumentType]
        if rows.size == 0:
            continue
        pick = np.sort(rng.choice(rows, size=min(cfg.clusters_per_task, rows.size), replace=False))
        for r in pick:
            f = int(alive[np.argmax(rankings.A[r, alive])])
            off = str(rng.choice([t for t in engine.tasks if t != task]))
            c = zero_condition(cfg.site, f, cfg.token_kind)
            reqs.append((c, [task, off]))
            layout.append({"cluster": str(cl.loc[r, "cluster"]), "task": task, "off_task": off, "feature": f,
                           "score": float(rankings.A[r, f]), "condition": c.id})
    if not layout:
        raise RunDirError(f"no ranked clusters belong to the engine's tasks {engine.tasks}")
    return ExperimentPlan("target_offtarget", reqs, layout, {"site": cfg.site})


def tables_target_offtarget(db: TrialDB, plan: ExperimentPlan) -> dict[str, pd.DataFrame]:
    """The pooled row and one per cluster: SR and ΔSR on the target and the off-target task, then each phase's rate
    and mean step on each (``<phase>_rate_target``, ``<phase>_rate_offtarget``, ...)."""
    trials = db.trials()
    per, tgt_y, tgt_b, off_y, off_b, tgt_t, off_t = [], [], [], [], [], [], []
    for item in plan.layout:
        Yt, bt, _ = paired_outcomes(trials, [item["condition"]], [item["task"]])
        Yo, bo, _ = paired_outcomes(trials, [item["condition"]], [item["off_task"]])
        tgt_y.append(Yt[0])
        tgt_b.append(bt)
        off_y.append(Yo[0])
        off_b.append(bo)
        tgt_t.append(condition_trials(trials, item["condition"], [item["task"]]))
        off_t.append(condition_trials(trials, item["condition"], [item["off_task"]]))
        per.append({k: item[k] for k in ("cluster", "task", "off_task", "feature", "score")}
                   | sr_columns("target_sr", Yt[0]) | sr_columns("offtarget_sr", Yo[0])
                   | stats.paired_delta_interval(Yt[0], bt).as_dict("delta_target")
                   | stats.paired_delta_interval(Yo[0], bo).as_dict("delta_offtarget")
                   | arm_phase_columns(tgt_t[-1], "target") | arm_phase_columns(off_t[-1], "offtarget"))
    yt, bt, yo, bo = map(np.concatenate, (tgt_y, tgt_b, off_y, off_b))
    summary = pd.DataFrame([{"event_clusters": len(plan.layout), **sr_columns("target_sr", yt),
                             **sr_columns("offtarget_sr", yo),
                             **stats.paired_delta_interval(yt, bt).as_dict("delta_target"),
                             **stats.paired_delta_interval(yo, bo).as_dict("delta_offtarget"),
                             # pooled as the outcomes are: every cluster's trials once
                             **arm_phase_columns(pd.concat(tgt_t, ignore_index=True), "target"),
                             **arm_phase_columns(pd.concat(off_t, ignore_index=True), "offtarget")}])
    return {"target_offtarget": summary, "target_offtarget_per_cluster": pd.DataFrame(per)}


def _config(ex) -> TargetOffTargetConfig:
    return TargetOffTargetConfig(site=ex.main_site, clusters_per_task=ex.x.section("target_offtarget").clusters_per_task,
                                 token_kind=ex.plan.token_kind, seed=ex.x.seed)


def _study(ex) -> str:
    if len(ex.engine.tasks) < 2:
        raise ExperimentSkipped("the target/off-target probe needs at least two tasks")
    t = run_planned(SPEC, ex.trials, _config(ex))[1]["target_offtarget"].iloc[0]
    return (f"{int(t['event_clusters'])} clusters: target SR {100 * t['target_sr']:.0f}%, "
            f"off-target {100 * t['offtarget_sr']:.0f}%")


def _plan(run: Path, cfg: TargetOffTargetConfig, engine: EngineConfig) -> ExperimentPlan:
    return plan_target_offtarget(cfg, engine, site_rankings(run, cfg.site))


SPEC = register_experiment(ExperimentSpec(
    name="target_offtarget",
    title="Target / off-target zero-out of event clusters' top features (tab:target-offtarget-zeroout).",
    Config=TargetOffTargetConfig, settings=TargetOffTargetSettings, study_config=_config, plan=_plan, tables=tables_target_offtarget, study=_study,
    table_titles={"target_offtarget": "Target / off-target zero-out",
                  "target_offtarget_per_cluster": "Target / off-target per cluster"},
    enabled=lambda x, plan: x.section("target_offtarget").clusters_per_task > 0,
    report=[ReportSection("target-offtarget", "Target / off-target", 90,
                          tables=[("target_offtarget", "eventsae.report.tables:target_offtarget_table")],
                          not_run="no target/off-target probe (eventsae evaluate target-offtarget)")]))
