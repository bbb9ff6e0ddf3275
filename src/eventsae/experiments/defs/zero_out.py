"""Zero-out of each ranking's top-K features (tab:causal-results-summary) and per feature (tab:pi05-topk)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from eventsae import stats
from eventsae.experiments.db import TrialDB
from eventsae.experiments.registry import (
    ExperimentPlan,
    ExperimentSpec,
    RankingNames,
    Seed,
    TokenSet,
    register_experiment,
    study_default,
)
from eventsae.experiments.run import run_planned
from eventsae.experiments.tables import (
    finer_columns,
    paired_outcomes,
    power_columns,
    site_rankings,
    sr_columns,
    top_ranked,
    zero_condition,
)
from eventsae.experiments.trials import EngineConfig
from eventsae.ranking import RANKING_TITLES, RANKINGS
from eventsae.ranking.scoring import RankingResult


class ZeroOutConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    site: str
    k: int | None = Field(default=None, gt=0, description="top-K per ranking (default: the rankings' K)")
    token_kind: TokenSet = Field(default=None, description="edit only tokens of this kind (default: all)")
    rankings: RankingNames = Field(default_factory=lambda: list(RANKINGS), description="rankings whose top-K are zeroed")
    seed: Seed = Field(default=study_default("seed"), description="seed of the bootstrap and permutation tests")


def plan_zero_out(cfg: ZeroOutConfig, engine: EngineConfig, rankings: RankingResult) -> ExperimentPlan:
    ranked = top_ranked(rankings, cfg.rankings, cfg.k)
    reqs, layout = [], []
    for name, feats in ranked.items():
        for r, f in enumerate(feats, 1):
            c = zero_condition(cfg.site, f, cfg.token_kind)
            reqs.append(c)
            layout.append({"ranking": name, "rank": r, "feature": int(f), "condition": c.id})
    return ExperimentPlan("zero_out", reqs, layout, {"site": cfg.site})


def ranking_summary(trials: pd.DataFrame, trials_p: pd.DataFrame, layout: list[dict], seed: int,
                    group_keys: Sequence[str] = ("ranking",)) -> pd.DataFrame:
    """One row per group of the layout (a ranking): SR, paired ΔSR, power, finer measures, p vs random-alive."""
    lay = pd.DataFrame(layout)
    rows = []
    per_feature_delta: dict[tuple, np.ndarray] = {}
    per_seed_mean: dict[tuple, np.ndarray] = {}
    for key, g in lay.groupby(list(group_keys), sort=False):
        key = key if isinstance(key, tuple) else (key,)
        Y, base, _ = paired_outcomes(trials, list(g["condition"]))
        per_feature_delta[key] = Y.mean(axis=1) - base.mean()
        per_seed_mean[key] = Y.mean(axis=0)
        d = stats.paired_mean_delta_interval(Y, base, seed=seed)
        rows.append({**dict(zip(group_keys, key)), "K": len(g), **sr_columns("baseline_sr", base),
                     **sr_columns("sr", Y), **d.as_dict("delta_sr"), **power_columns(Y, base, seed),
                     **finer_columns(trials_p, list(g["condition"]))})
    out = pd.DataFrame(rows)
    # p-values against random-alive (at the same values of the other group keys)
    p_feat, p_seed = [], []
    for row in rows:
        key = tuple(row[k] for k in group_keys)
        rnd = ("random_alive",) + key[1:]
        if key[0] == "random_alive" or rnd not in per_feature_delta:
            p_feat.append(np.nan)
            p_seed.append(np.nan)
            continue
        p_feat.append(stats.feature_permutation_pvalue(per_feature_delta[key], per_feature_delta[rnd], seed=seed))
        p_seed.append(stats.paired_signflip_pvalue(per_seed_mean[key], per_seed_mean[rnd], seed=seed))
    out["p_vs_random_features"] = p_feat
    out["p_vs_random_seeds"] = p_seed
    if "ranking" in out:
        out.insert(0, "ranking_title", out["ranking"].map(RANKING_TITLES))  # pyright: ignore[reportArgumentType]
    return out


def tables_zero_out(db: TrialDB, plan: ExperimentPlan, seed: int = 0) -> dict[str, pd.DataFrame]:
    trials = db.trials()
    trials_p = db.trials(with_paths=True)
    summary = ranking_summary(trials, trials_p, plan.layout, seed)
    per = []
    for item in plan.layout:
        Y, base, _ = paired_outcomes(trials, [item["condition"]])
        per.append({"ranking": item["ranking"], "rank": item["rank"], "feature": item["feature"],
                    **sr_columns("sr", Y[0]),
                    **stats.paired_delta_interval(Y[0], base).as_dict("delta_sr"), **power_columns(Y[0], base, seed),
                    **finer_columns(trials_p, item["condition"])})
    return {"zero_out_summary": summary, "zero_out_per_feature": pd.DataFrame(per)}


def summary_line(summary: pd.DataFrame) -> str:
    """``<ranking> ΔSR <pp>, ...`` of a zero-out summary table."""
    t = summary.set_index("ranking")
    return ", ".join(f"{n} ΔSR {100 * t.loc[n, 'delta_sr']:+.1f} pp" for n in t.index)


def _study(ex) -> str:
    cfg = ZeroOutConfig(site=ex.main_site, k=ex.plan.k, token_kind=ex.plan.token_kind, seed=ex.x.seed)
    return summary_line(run_planned(SPEC, ex.trials, cfg)[1]["zero_out_summary"])


def _plan(run: Path, cfg: ZeroOutConfig, engine: EngineConfig) -> ExperimentPlan:
    return plan_zero_out(cfg, engine, site_rankings(run, cfg.site))


SPEC = register_experiment(ExperimentSpec(
    name="zero_out", title="Zero-out of each ranking's top-K features (tab:causal-results-summary, tab:pi05-topk).",
    Config=ZeroOutConfig, plan=_plan, tables=tables_zero_out, seeded_tables=True, study=_study,
    table_titles={"zero_out_summary": "Zero-out per ranking (tab:causal-results-summary)",
                  "zero_out_per_feature": "Per-feature top-K zero-out (tab:pi05-topk)"},
    enabled=lambda x, plan: x.zero_out))
