"""Hook-site comparison (fig:hook-site-zeroout): reconstruction and event-aligned top-K zero-out at two sites of one
layer."""

from __future__ import annotations

from pathlib import Path
from typing import cast

import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from eventsae import stats
from eventsae.experiments.engine.db import TrialDB
from eventsae.experiments.engine.trials import BASELINE, Condition, EngineConfig
from eventsae.experiments.registry import ExperimentPlan, ExperimentSpec, ReportSection, TokenSet, register_experiment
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
from eventsae.ranking.scoring import RankingResult


class HookSitesConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    sites: list[str] = Field(description="e.g. backbone.blocks.L.hook_resid_post and backbone.blocks.L.hook_mlp_out")
    k: int | None = Field(default=5, gt=0, description="event-aligned top-K zeroed per site")
    token_kind: TokenSet = Field(default=None, description="edit only tokens of this kind (default: all)")


def plan_hook_sites(cfg: HookSitesConfig, engine: EngineConfig, rankings: dict[str, RankingResult]) -> ExperimentPlan:
    reqs, layout = [], []
    for site in cfg.sites:
        rec = Condition(kind="reconstruction", site=site, token_kind=cfg.token_kind)
        reqs.append(rec)
        layout.append({"site": site, "rank": 0, "feature": -1, "condition": rec.id})
        for r, f in enumerate(top_ranked(rankings[site], ["event_aligned"], cfg.k)["event_aligned"], 1):
            c = zero_condition(site, f, cfg.token_kind)
            reqs.append(c)
            layout.append({"site": site, "rank": r, "feature": int(f), "condition": c.id})
    return ExperimentPlan("hook_sites", reqs, layout)


def tables_hook_sites(db: TrialDB, plan: ExperimentPlan) -> dict[str, pd.DataFrame]:
    """Per site: baseline, hooked and top-K zero-out SR, then each phase's rate and mean step of each of the three
    (``<phase>_rate_baseline``, ``_hooked``, ``_topk``: the K zero-outs pooled); per rank: SR, ΔSR and the phases."""
    trials = db.trials()
    lay = pd.DataFrame(plan.layout)
    per, summ = [], []
    for site, g in lay.groupby("site", sort=False):
        rec = g[g["rank"] == 0]
        zo = cast(pd.DataFrame, g[g["rank"] > 0])
        Yr, base, _ = paired_outcomes(trials, list(rec["condition"]))
        Y, _, _ = paired_outcomes(trials, list(zo["condition"]))
        for (r, f, c), y in zip(zo[["rank", "feature", "condition"]].itertuples(index=False), Y):
            per.append({"site": site, "rank": r, "feature": f, **sr_columns("sr", y),
                        **stats.paired_delta_interval(y, base).as_dict("delta_sr"),
                        **arm_phase_columns(condition_trials(trials, c))})
        feat_sr = Y.mean(axis=1)
        summ.append({"site": site, **sr_columns("baseline_sr", base), **sr_columns("hooked_sr", Yr[0]),
                     "topk_sr_mean": float(feat_sr.mean()), "topk_sr_sd_features": float(feat_sr.std(ddof=0)),
                     **stats.paired_mean_delta_interval(Y, base).as_dict("delta_sr"),
                     **arm_phase_columns(condition_trials(trials, BASELINE.id), "baseline"),
                     **arm_phase_columns(condition_trials(trials, list(rec["condition"])), "hooked"),
                     **arm_phase_columns(condition_trials(trials, list(zo["condition"])), "topk")})
    return {"hook_sites": pd.DataFrame(summ), "hook_sites_per_rank": pd.DataFrame(per)}


def figure_hook_sites(per_rank: pd.DataFrame, summary: pd.DataFrame, path: Path) -> None:
    """SR under zero-out against event-aligned rank, one line per site, with the no-intervention SR."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    for site, g in per_rank.groupby("site", sort=False):
        ax.errorbar(g["rank"], 100 * g["sr"], yerr=[100 * (g["sr"] - g["sr_lo"]), 100 * (g["sr_hi"] - g["sr"])],
                    marker="o", capsize=3, label=site.split(".")[-1])  # pyright: ignore[reportAttributeAccessIssue]
    ax.axhline(100 * summary["baseline_sr"].iloc[0], color="gray", ls="--", lw=1, label="no intervention")
    ax.set_xlabel("event-aligned rank")
    ax.set_ylabel("SR under zero-out (%), 95% CI")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


class HookSitesSettings(BaseModel):
    """The study's ``experiments.hook_sites`` section (the two sites are each policy's ``hook_sites``)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    enabled: bool = False


def _config(ex) -> HookSitesConfig:
    return HookSitesConfig(sites=list(ex.plan.hook_sites), k=ex.plan.k, token_kind=ex.plan.token_kind)


def _study(ex) -> str:
    t = run_planned(SPEC, ex.trials, _config(ex))[1]["hook_sites"]
    return ", ".join(f"{s}: top-K SR {100 * v:.0f}%" for s, v in zip(t["site"], t["topk_sr_mean"]))


def _plan(run: Path, cfg: HookSitesConfig, engine: EngineConfig) -> ExperimentPlan:
    return plan_hook_sites(cfg, engine, {s: site_rankings(run, s) for s in cfg.sites})


SPEC = register_experiment(ExperimentSpec(
    name="hook_sites",
    title="Hook-site comparison: reconstruction and top-K zero-out at each site (fig:hook-site-zeroout).",
    Config=HookSitesConfig, settings=HookSitesSettings, study_config=_config, plan=_plan, tables=tables_hook_sites, study=_study,
    figure=lambda tables, out: figure_hook_sites(tables["hook_sites_per_rank"], tables["hook_sites"],
                                                 out / "hook_sites.png"),
    table_titles={"hook_sites": "Hook-site comparison", "hook_sites_per_rank": "Hook-site comparison per rank"},
    enabled=lambda x, plan: x.section("hook_sites").enabled and len(plan.hook_sites) == 2,
    report=[ReportSection("hook-sites", "Hook-site comparison", 130, tables=[("hook_sites", "eventsae.report.tables:hook_sites_table")],
                          figures=["eventsae.report.figures:hook_sites_figure"],
                          not_run="no hook-site comparison (eventsae evaluate hook-sites)")]))
