"""Soft sweep of α (fig:ae-libero10-alpha-sweep): each ranking's top-K features scaled by α (0 = zero-out,
1 = identity)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from eventsae import stats
from eventsae.experiments.defs.zero_out import TopKConfig
from eventsae.experiments.engine.db import TrialDB
from eventsae.experiments.engine.trials import BASELINE, EngineConfig
from eventsae.experiments.registry import (
    ExperimentPlan,
    ExperimentSpec,
    RankingNames,
    ReportSection,
    register_experiment,
    study_default,
)
from eventsae.experiments.run import run_planned
from eventsae.experiments.tables import (
    arm_phase_columns,
    condition_trials,
    paired_outcomes,
    save_figure,
    site_rankings,
    sr_columns,
    top_ranked,
    zero_condition,
)
from eventsae.ranking import RANKING_TITLES
from eventsae.ranking.scoring import RankingResult


class AlphaSweepSettings(BaseModel):
    """The study's ``experiments.alpha_sweep`` section."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    alphas: list[float] = Field(default_factory=lambda: [0.0, 0.25, 0.5, 0.75, 1.0], description="α sweep (empty: no sweep)")
    rankings: RankingNames = Field(default_factory=lambda: ["event_aligned", "window_mean", "task_mean", "random_alive"])


class AlphaSweepConfig(TopKConfig):
    rankings: RankingNames = Field(default_factory=lambda: study_default("rankings", AlphaSweepSettings),
                                   description="rankings swept")
    alphas: list[float] = Field(default_factory=lambda: study_default("alphas", AlphaSweepSettings),
                                description="values of α swept")


def plan_alpha_sweep(cfg: AlphaSweepConfig, engine: EngineConfig, rankings: RankingResult) -> ExperimentPlan:
    ranked = top_ranked(rankings, cfg.rankings, cfg.k)
    reqs, layout = [], []
    for a in cfg.alphas:
        for name, feats in ranked.items():
            for r, f in enumerate(feats, 1):
                # alpha = 1 is the identity edit: bit-identical to the baseline (short-circuit, tested), so read it.
                c = BASELINE if float(a) == 1.0 else zero_condition(cfg.site, f, cfg.token_kind, a)
                reqs.append(c)
                layout.append({"ranking": name, "alpha": float(a), "rank": r, "feature": int(f), "condition": c.id})
    return ExperimentPlan("alpha_sweep", reqs, layout, {"site": cfg.site})


def tables_alpha_sweep(db: TrialDB, plan: ExperimentPlan, seed: int = 0) -> dict[str, pd.DataFrame]:
    """One row per (ranking, α): SR and ΔSR over the K features, then each phase's rate and mean step over their
    trials."""
    trials = db.trials()
    lay = pd.DataFrame(plan.layout)
    rows = []
    for (name, a), g in lay.groupby(["ranking", "alpha"], sort=False):  # pyright: ignore[reportGeneralTypeIssues]
        Y, base, _ = paired_outcomes(trials, list(g["condition"]))
        rows.append({"ranking": name, "alpha": a, **sr_columns("sr", Y),
                     **stats.paired_mean_delta_interval(Y, base, seed=seed).as_dict("delta_sr"),
                     **arm_phase_columns(condition_trials(trials, list(g["condition"])))})
    return {"alpha_sweep": pd.DataFrame(rows).sort_values(["ranking", "alpha"]).reset_index(drop=True)}


def figure_alpha_sweep(table: pd.DataFrame, path: Path) -> None:
    """ΔSR against α per ranking, with its 95% band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    for name, g in table.groupby("ranking", sort=False):
        ax.plot(g["alpha"], 100 * g["delta_sr"], marker="o",
                label=RANKING_TITLES.get(name, name))  # pyright: ignore[reportCallIssue, reportArgumentType]
        ax.fill_between(g["alpha"], 100 * g["delta_sr_lo"], 100 * g["delta_sr_hi"], alpha=0.15)
    ax.axhline(0, color="gray", lw=0.8)
    ax.set_xlabel("alpha (0 = zero-out, 1 = identity)")
    ax.set_ylabel("ΔSR (pp), 95% CI")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


def _config(ex) -> AlphaSweepConfig:
    own = ex.x.section("alpha_sweep")
    return AlphaSweepConfig(site=ex.main_site, k=ex.plan.k, token_kind=ex.plan.token_kind, seed=ex.x.seed,
                            alphas=list(own.alphas), rankings=list(own.rankings))


def _study(ex) -> str:
    t = run_planned(SPEC, ex.trials, _config(ex))[1]["alpha_sweep"]
    return f"{t['alpha'].nunique()} α values × {t['ranking'].nunique()} rankings"


def _plan(run: Path, cfg: AlphaSweepConfig, engine: EngineConfig) -> ExperimentPlan:
    return plan_alpha_sweep(cfg, engine, site_rankings(run, cfg.site))


SPEC = register_experiment(ExperimentSpec(
    name="alpha_sweep", title="Soft sweep of α: top-K features scaled by α (fig:ae-libero10-alpha-sweep).",
    Config=AlphaSweepConfig, settings=AlphaSweepSettings, study_config=_config, plan=_plan, tables=tables_alpha_sweep, seeded_tables=True, study=_study,
    figure=lambda tables, out: figure_alpha_sweep(tables["alpha_sweep"], out / "alpha_sweep.png"),
    table_titles={"alpha_sweep": "Soft sweep of alpha"}, enabled=lambda x, plan: bool(x.section("alpha_sweep").alphas),
    report=[ReportSection("alpha", "Dose-response (α sweep)", 80, tables=[("alpha_sweep", "eventsae.report.tables:alpha_sweep_table")],
                          figures=["eventsae.report.figures:alpha_sweep_figure"],
                          not_run="no α sweep (eventsae evaluate alpha-sweep)")]))
