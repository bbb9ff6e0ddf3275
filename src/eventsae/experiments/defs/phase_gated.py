"""Phase-gated zero-out: each ranked phase's top-K features zeroed only in the steps of that phase, against the same
zero-out at every step.

For each ranked phase p of the phase-aware event-aligned ranking (``<run>/rankings/<site>/phase_rankings.json``,
:mod:`eventsae.ranking.phases`; the ``phases`` with the most clusters, of the labeller's vocabulary) every feature of
p's top-K is zeroed one at a time, as the zero-out experiment does, in two arms:

* ``always``: at every step (the zero-out experiment's own condition, so trials it ran are shared);
* ``gated``: only at the steps the online phase detector (:class:`eventsae.events.online_phase.OnlinePhaseDetector`,
  run by the trial worker from the end effector, the object and the gripper command) puts the row in phase p
  (``Condition.phase``); at the other steps the policy runs unedited.

The tables give each arm's ΔSR against the baseline (paired intervals over the shared seeds, p vs baseline, power:
the zero-out summary's columns, :func:`eventsae.experiments.defs.zero_out.ranking_summary`), the gated − always-on
paired contrast with its two-sided sign-flip p over seeds, the steps per trial the edit was on (gated: the steps the
gate was on; always: every step), and each arm's rate of and mean step to the env's phases (reached, grasped,
lifted, placed) beside the baseline's: where a gated edit leaves the phases outside its own intact that the
always-on edit breaks, its effect is confined to its phase. For a policy acting from an action chunk the gate is
read when the chunk's forward runs (:class:`eventsae.interventions.GatedIntervention`).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from eventsae import rundir, stats
from eventsae.events.vlm import PHASES as EVENT_PHASES
from eventsae.experiments.defs.zero_out import ranking_summary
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
    sr_columns,
    zero_condition,
)
from eventsae.layout import PHASE_RANKINGS_FILE, RunLayout

if TYPE_CHECKING:
    from eventsae.report.collect import RunData, SubRun
    from eventsae.report.tables import ReportTable

ARMS = ("always", "gated")


class PhaseGatedSettings(BaseModel):
    """The study's ``experiments.phase_gated`` section."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    enabled: bool = True
    phases: int = Field(default=2, gt=0, description=(
        "ranked phases whose top-K is zeroed always on and gated to the phase: those with the most clusters"))


class PhaseGatedConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    site: str
    k: int | None = Field(default=None, gt=0, description="top-K per phase (default: the phase rankings' K)")
    phases: int = Field(default=study_default("phases", PhaseGatedSettings), gt=0,
                        description="ranked phases gated, those with the most clusters")
    token_kind: TokenSet = Field(default=None, description="edit only tokens of this kind (default: all)")
    seed: Seed = Field(default=study_default("seed"), description="seed of the bootstrap and sign-flip tests")


def read_phase_rankings(run: Path, site: str) -> dict[str, Any]:
    """``<run>/rankings/<site>/phase_rankings.json`` (ExperimentSkipped when the rank stage wrote none)."""
    path = RunLayout(run).rankings(site) / PHASE_RANKINGS_FILE
    if not path.exists():
        raise ExperimentSkipped(f"{path} is missing: rank the site again (the rank stage writes the phase rankings)")
    return rundir.read_json(path)


def gated_phases(doc: dict[str, Any], n: int) -> list[str]:
    """The ``n`` ranked phases of a ``phase_rankings.json`` document with the most clusters (ties: the document's
    order), of the labeller's vocabulary (the only phases the online detector assigns)."""
    if doc.get("skipped"):
        raise ExperimentSkipped(f"no phase-aware ranking: {doc['skipped']}")
    phases = doc.get("phases") or {}
    order = [p for p in (doc.get("order") or list(phases)) if p in EVENT_PHASES and phases[p].get("top_k")]
    if not order:
        raise ExperimentSkipped(f"no ranked phase of the labeller's vocabulary ({', '.join(EVENT_PHASES)}) has a top-K")
    return sorted(order, key=lambda p: -int(phases[p]["n_clusters"]))[:n]


def plan_phase_gated(cfg: PhaseGatedConfig, engine: EngineConfig, doc: dict[str, Any]) -> ExperimentPlan:
    """The conditions of every gated phase of ``doc`` (a ``phase_rankings.json`` document): per phase and feature of
    its top-K, the zero-out at every step and gated to the phase."""
    kk = cfg.k or int(doc["k"])
    if kk > int(doc["k"]):
        raise ExperimentError(f"asked for top-{kk} but the phase rankings hold top-{doc['k']}")
    reqs, layout = [], []
    chosen = gated_phases(doc, cfg.phases)
    for p in chosen:
        entry = doc["phases"][p]
        for r, f in enumerate(entry["top_k"][:kk], 1):
            for arm in ARMS:
                c = zero_condition(cfg.site, int(f), cfg.token_kind, phase=p if arm == "gated" else None)
                reqs.append(c)
                layout.append({"phase": p, "gate": arm, "n_clusters": int(entry["n_clusters"]), "rank": r,
                               "feature": int(f), "condition": c.id})
    return ExperimentPlan("phase_gated", reqs, layout, {"site": cfg.site, "phases": chosen})


def edit_steps(trials: pd.DataFrame) -> dict:
    """``edit_steps``: the mean steps per trial at which the edit was on (a gated trial's ``gate_steps``, else every
    step it ran), ``edit_share`` the mean share of the trial's steps."""
    if not len(trials):
        return {"edit_steps": np.nan, "edit_share": np.nan}
    steps = trials["steps"].to_numpy(np.float64)
    on = np.array([float(d.get("gate_steps", s)) if isinstance(d, dict) else s
                   for d, s in zip(trials["diagnostics"], steps)])
    share = np.where(steps > 0, on / np.maximum(steps, 1), np.nan)
    return {"edit_steps": float(on.mean()), "edit_share": float(np.nanmean(share)) if np.isfinite(share).any() else np.nan}


def contrast_rows(trials: pd.DataFrame, layout: list[dict], seed: int) -> pd.DataFrame:
    """One row per gated phase: each arm's SR and paired ΔSR, the gated − always-on contrast (paired interval and
    two-sided sign-flip p over seeds of the per-seed K-means), each arm's edit steps and env phase rates."""
    lay = pd.DataFrame(layout)
    rows = []
    for p, g in lay.groupby("phase", sort=False):
        conds = {a: list(g.loc[g["gate"] == a, "condition"]) for a in ARMS}
        Y = {a: paired_outcomes(trials, conds[a])[0] for a in ARMS}
        base = paired_outcomes(trials, conds["always"])[1]
        arm_trials = {a: condition_trials(trials, conds[a]) for a in ARMS}
        row: dict = {"phase": p, "n_clusters": int(g["n_clusters"].iloc[0]), "K": len(conds["gated"]),
                     **sr_columns("baseline_sr", base)}
        for a in ARMS:
            row |= sr_columns(f"sr_{a}", Y[a]) | stats.paired_mean_delta_interval(Y[a], base, seed=seed).as_dict(
                f"delta_{a}")
        row |= stats.paired_contrast_interval(Y["gated"], Y["always"]).as_dict("delta_gated_vs_always")
        row["p_gated_vs_always"] = stats.paired_change_pvalue(Y["gated"], Y["always"].mean(axis=0),
                                                              alternative="two-sided", seed=seed)
        for a in ARMS:
            row |= {f"{k}_{a}": v for k, v in edit_steps(arm_trials[a]).items()}
        for a in ARMS:
            row |= arm_phase_columns(arm_trials[a], a)
        row |= arm_phase_columns(condition_trials(trials, "baseline"), "baseline")
        rows.append(row)
    return pd.DataFrame(rows)


def tables_phase_gated(db: TrialDB, plan: ExperimentPlan, seed: int = 0) -> dict[str, pd.DataFrame]:
    """``phase_gated``: one row per gated phase (:func:`contrast_rows`); ``phase_gated_arms``: one row per (phase,
    arm), the zero-out summary's columns over the arm's K features; ``phase_gated_per_feature``: one row per
    condition."""
    trials = db.trials()
    trials_p = db.trials(with_paths=True)
    arms = ranking_summary(trials, trials_p, plan.layout, seed, group_keys=("phase", "gate"))
    arms = arms.drop(columns=[c for c in ("p_vs_random_features", "p_vs_random_seeds") if c in arms.columns])
    steps = [edit_steps(condition_trials(trials, list(g["condition"])))
             for _, g in pd.DataFrame(plan.layout).groupby(["phase", "gate"], sort=False)]
    arms = pd.concat([arms, pd.DataFrame(steps)], axis=1)
    per = []
    for item in plan.layout:
        Y, base, _ = paired_outcomes(trials, [item["condition"]])
        per.append({k: item[k] for k in ("phase", "gate", "rank", "feature")} | sr_columns("sr", Y[0])
                   | stats.paired_delta_interval(Y[0], base).as_dict("delta_sr")
                   | edit_steps(condition_trials(trials, item["condition"])))
    return {"phase_gated": contrast_rows(trials, plan.layout, seed), "phase_gated_arms": arms,
            "phase_gated_per_feature": pd.DataFrame(per)}


def _config(ex) -> PhaseGatedConfig:
    return PhaseGatedConfig(site=ex.main_site, k=ex.plan.k, phases=ex.x.section("phase_gated").phases,
                            token_kind=ex.plan.token_kind, seed=ex.x.seed)


def _study(ex) -> str:
    t = run_planned(SPEC, ex.trials, _config(ex))[1]["phase_gated"]
    return ", ".join(f"{p}: ΔSR always {100 * a:+.1f} pp, gated {100 * g:+.1f} pp"
                     for p, a, g in zip(t["phase"], t["delta_always"], t["delta_gated"]))


def _plan(run: Path, cfg: PhaseGatedConfig, engine: EngineConfig) -> ExperimentPlan:
    return plan_phase_gated(cfg, engine, read_phase_rankings(run, cfg.site))


def _plan_meta_site(sub: SubRun, experiment: str) -> Any:
    """The site in ``experiment``'s plan.json meta as written there (a null meta reads as none: "")."""
    return ((sub.plan(experiment) or {}).get("meta") or {}).get("site", "")


def phase_gated_table(run: RunData) -> ReportTable | None:
    """The report's phase-gated table: every sub-run's rows of ``phase_gated``."""
    from eventsae.report.tables import phase_table, subrun_rows

    data, missing = subrun_rows(run, "phase_gated", site_of=_plan_meta_site)
    return phase_table("phase_gated", "Phase-gated zero-out", data, missing, caption=(
        "For each ranked phase (those with the most clusters), its phase-aware top-K features zeroed one at a time "
        "(α = 0) at every step (always) and only at the steps the online phase detector puts the row in that phase "
        "(gated; from the end effector, the object and the gripper command, causally; a chunked policy's gate is read "
        "when its chunk is computed). ΔSR per arm: the mean over the K features against the baseline, paired 95% "
        "interval; gated − always: the paired contrast of the two arms, p its two-sided sign-flip test over seeds. "
        "Edit steps: the mean steps per trial at which the edit acted (edit share: of the trial's steps). Each arm's "
        "phase columns beside the baseline's show the off-target effects: the phases outside the gated one that an "
        "arm changes."))


SPEC = register_experiment(ExperimentSpec(
    name="phase_gated",
    title="Phase-gated zero-out: each phase's top-K zeroed only in that phase's steps, against always on.",
    Config=PhaseGatedConfig, settings=PhaseGatedSettings, study_config=_config, plan=_plan, tables=tables_phase_gated,
    seeded_tables=True, study=_study,
    table_titles={"phase_gated": "Phase-gated against always-on zero-out, per phase",
                  "phase_gated_arms": "Phase-gated and always-on zero-out, per arm",
                  "phase_gated_per_feature": "Phase-gated and always-on zero-out, per feature"},
    enabled=lambda x, plan: x.section("phase_gated").enabled,
    report=[ReportSection("phase-gated", "Phase-gated zero-out", 95, tables=[("phase_gated", phase_gated_table)],
                          not_run="no phase-gated zero-out (eventsae evaluate phase-gated)")]))
