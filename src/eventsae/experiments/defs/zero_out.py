"""Zero-out of each ranking's top-K features (tab:causal-results-summary) and per feature (tab:pi05-topk).

Beside random-alive (uniform over the alive features, mostly rare and small ones, so it barely edits), each
informed ranking R named in ``matched_controls`` gets two controls of its own, rows of the same summary:
``matched_random:R`` zeroes, one at a time, K alive features matched to R's top-K in code mass and firing rate
(:func:`eventsae.ranking.scoring.matched_random`), and ``random_direction:R`` applies each of R's zero-outs at its
own size, token by token, in a random direction (the ``redirect`` condition): the same tokens, the same
‖Δx‖/‖x‖, no feature. Each informed row carries a seed-level two-sided p against either control.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence, cast

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from eventsae import stats
from eventsae.experiments.engine.db import TrialDB
from eventsae.experiments.engine.trials import BASELINE, Condition, EngineConfig
from eventsae.experiments.registry import (
    ExperimentPlan,
    ExperimentSpec,
    InformedRankingNames,
    RankingNames,
    ReportSection,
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
    reverse_flip_rate,
    site_rankings,
    sr_columns,
    top_ranked,
    zero_condition,
)
from eventsae.ranking import INFORMED_RANKINGS, MATCHED_CONTROLS, RANKING_TITLES, RANKINGS, control_name, split_control
from eventsae.ranking.scoring import RankingResult, matched_random


class TopKConfig(BaseModel):
    """The fields of every experiment on each ranking's top-K features at one site."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    site: str
    k: int | None = Field(default=None, gt=0, description="top-K per ranking (default: the rankings' K)")
    token_kind: TokenSet = Field(default=None, description="edit only tokens of this kind (default: all)")
    rankings: RankingNames = Field(default_factory=lambda: list(RANKINGS), description="rankings whose top-K are zeroed")
    seed: Seed = Field(default=study_default("seed"), description="seed of the bootstrap and permutation tests")


class ZeroOutSettings(BaseModel):
    """The study's ``experiments.zero_out`` section."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    enabled: bool = True
    matched_controls: InformedRankingNames = Field(
        default_factory=lambda: ["event_aligned", "window_mean", "task_mean", "attribution"], description=(
            "informed rankings whose zero-out gets two controls of its own: features matched in code mass and firing "
            "rate, and the same edits turned to a random direction (empty: none; a ranking the run lacks, such as the "
            "attribution without its rank-stage pass, is left out)"))


class ZeroOutConfig(TopKConfig):
    matched_controls: InformedRankingNames = Field(
        default_factory=lambda: study_default("matched_controls", ZeroOutSettings), description=(
            "informed rankings (of those zeroed) that get a matched-random row (features matched in code mass and "
            "firing rate) and a random-direction row (the same edits in a random direction); empty: none"))
    control_seed: Seed = Field(default=study_default("seed"), description=(
        "seed of the matched-random draws; feature f's random direction is drawn with control_seed + f"))


def control_plan(cfg: ZeroOutConfig, rk: RankingResult, ranked: dict[str, list[int]]
                 ) -> tuple[list[Condition], list[dict]]:
    """Conditions and layout of the matched controls of each ranking in both ``cfg.matched_controls`` and ``ranked``
    (its top-K features): ``matched_random:<R>`` (alive features matched to R's top-K, outside every informed
    top-K, zeroed one at a time) and ``random_direction:<R>`` (each of R's zero-outs redirected, alpha 0)."""
    names = [r for r in cfg.matched_controls if r in ranked]
    if not names:
        return [], []
    kk = len(ranked[names[0]])
    informed = set().union(*(rk.rankings[r][:kk] for r in INFORMED_RANKINGS if r in rk.rankings))
    rate = rk.firing_rate()
    reqs, layout = [], []
    for name in names:
        targets = ranked[name]
        picks = matched_random(rk.R_task, rate, rk.alive, targets, informed, cfg.control_seed)
        for r, (t, f) in enumerate(zip(targets, picks), 1):
            c = zero_condition(cfg.site, f, cfg.token_kind)
            reqs.append(c)
            layout.append({"ranking": control_name("matched_random", name), "rank": r, "feature": int(f),
                           "condition": c.id, "matched_to": name, "target_feature": int(t)})
        for r, f in enumerate(targets, 1):
            c = Condition(kind="redirect", site=cfg.site, features=(int(f),), alpha=0.0, token_kind=cfg.token_kind,
                          seed=cfg.control_seed + int(f))
            reqs.append(c)
            layout.append({"ranking": control_name("random_direction", name), "rank": r, "feature": int(f),
                           "condition": c.id, "matched_to": name, "target_feature": int(f)})
    return reqs, layout


def plan_zero_out(cfg: ZeroOutConfig, engine: EngineConfig, rankings: RankingResult) -> ExperimentPlan:
    ranked = top_ranked(rankings, cfg.rankings, cfg.k)
    reqs, layout = [], []
    for name, feats in ranked.items():
        for r, f in enumerate(feats, 1):
            c = zero_condition(cfg.site, f, cfg.token_kind)
            reqs.append(c)
            layout.append({"ranking": name, "rank": r, "feature": int(f), "condition": c.id})
    c_reqs, c_layout = control_plan(cfg, rankings, ranked)
    meta: dict = {"site": cfg.site}
    if rankings.attribution is not None:  # each zeroed feature's attribution score, for its rank correlation
        score = rankings.attribution.mean()
        for item in layout + c_layout:
            item["attribution"] = float(score[int(item["feature"])])
        meta["attribution"] = dict(rankings.attribution_info or {})
    return ExperimentPlan("zero_out", reqs + c_reqs, layout + c_layout, meta)


def ranking_summary(trials: pd.DataFrame, trials_p: pd.DataFrame, layout: list[dict], seed: int,
                    group_keys: Sequence[str] = ("ranking",)) -> pd.DataFrame:
    """One row per group of the layout (a ranking): SR, paired ΔSR, power, finer measures, p vs random-alive."""
    lay = pd.DataFrame(layout)
    rr = reverse_flip_rate(*paired_outcomes(trials, list(lay["condition"]))[:2])[0]  # the table's pooled rate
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
                     **sr_columns("sr", Y), **d.as_dict("delta_sr"), **power_columns(Y, base, seed, rr),
                     **finer_columns(trials_p, list(g["condition"]))})
    out = pd.DataFrame(rows)
    # p-values against random-alive (at the same values of the other group keys)
    p_feat, p_seed = [], []
    for row in rows:
        key = tuple(row[k] for k in group_keys)
        rnd = ("random_alive",) + key[1:]
        if key[0] == "random_alive" or split_control(key[0]) or rnd not in per_feature_delta:  # controls: none
            p_feat.append(np.nan)
            p_seed.append(np.nan)
            continue
        p_feat.append(stats.feature_permutation_pvalue(per_feature_delta[key], per_feature_delta[rnd], seed=seed))
        p_seed.append(stats.paired_signflip_pvalue(per_seed_mean[key], per_seed_mean[rnd], alternative="two-sided",
                                                   seed=seed))
    out["p_vs_random_features"] = p_feat
    out["p_vs_random_seeds"] = p_seed
    if group_keys[0] == "ranking":
        for col, vals in control_columns(rows, per_seed_mean, group_keys, seed).items():
            out[col] = vals
    if "ranking" in out:
        out.insert(0, "ranking_title", out["ranking"].map(RANKING_TITLES))  # pyright: ignore[reportArgumentType]
    return out


def control_columns(rows: list[dict], per_seed_mean: dict[tuple, np.ndarray], group_keys: Sequence[str], seed: int
                    ) -> dict[str, list]:
    """``matched_to`` (the informed ranking a control row is matched to, "" for the rankings' own rows) and, on each
    informed ranking's row, ``p_vs_<control>_seeds``: the seed-level two-sided sign-flip p of its per-seed mean
    outcomes against those of its matched-random and random-direction rows (NaN where the control was not run)."""
    cols: dict[str, list] = {"matched_to": [], **{f"p_vs_{c}_seeds": [] for c in MATCHED_CONTROLS}}
    for row in rows:
        key = tuple(row[k] for k in group_keys)
        ctl = split_control(key[0])
        cols["matched_to"].append(ctl[1] if ctl else "")
        for c in MATCHED_CONTROLS:
            other = (control_name(c, key[0]),) + key[1:] if key[0] in INFORMED_RANKINGS else None
            cols[f"p_vs_{c}_seeds"].append(
                stats.paired_signflip_pvalue(per_seed_mean[key], per_seed_mean[other], alternative="two-sided", seed=seed)
                if other in per_seed_mean else np.nan)
    return cols


def tables_zero_out(db: TrialDB, plan: ExperimentPlan, seed: int = 0) -> dict[str, pd.DataFrame]:
    trials = db.trials()
    trials_p = db.trials(with_paths=True)
    summary = ranking_summary(trials, trials_p, plan.layout, seed)
    rr = reverse_flip_rate(*paired_outcomes(trials, [it["condition"] for it in plan.layout])[:2])[0]
    per = []
    for item in plan.layout:
        Y, base, _ = paired_outcomes(trials, [item["condition"]])
        per.append({"ranking": item["ranking"], "rank": item["rank"], "feature": item["feature"],
                    **({"attribution": item["attribution"]} if "attribution" in item else {}),
                    **sr_columns("sr", Y[0]),
                    **stats.paired_delta_interval(Y[0], base).as_dict("delta_sr"), **power_columns(Y[0], base, seed, rr),
                    **finer_columns(trials_p, item["condition"])})
    out = {"zero_out_summary": summary, **per_feature_tables(pd.DataFrame(per), plan.layout)}
    if "attribution" in plan.meta:
        conds = [BASELINE.id] + [it["condition"] for it in plan.layout]
        out["zero_out_attribution"] = attribution_screen(out["zero_out_per_feature"], plan.meta["attribution"],
                                                         db.mean_elapsed(conds))
    return out


def attribution_screen(per: pd.DataFrame, info: dict, rollout_s: float) -> pd.DataFrame:
    """One row: the action-space attribution as a screen for the closed-loop zero-out. ``spearman_rho`` (and its
    two-sided ``spearman_p``) is the rank correlation between each zeroed feature's attribution score and its
    closed-loop ΔSR over the ``n_features_zeroed`` distinct features of the rankings' own rows (``per``:
    zero_out_per_feature; a good screen has rho < 0: the larger the action change, the more SR falls), NaN under 3
    features or when either side is constant. Beside it the attribution's wall time (``attribution_s``, over
    ``n_rows`` recorded rows and ``n_features_scored`` alive features), ``rollout_s`` (the measured wall time of one
    closed-loop rollout of this experiment: its trials' mean, batched as the engine runs them) and
    ``one_rollout_per_feature_s`` (one rollout per scored feature: the cheapest closed-loop screen)."""
    from scipy.stats import spearmanr

    own = per.drop_duplicates("feature")
    x, y = own["attribution"].to_numpy(np.float64), own["delta_sr"].to_numpy(np.float64)
    ok = np.isfinite(x) & np.isfinite(y)
    n = int(ok.sum())
    rho = p = np.nan
    if n >= 3 and np.ptp(x[ok]) > 0 and np.ptp(y[ok]) > 0:
        res = spearmanr(x[ok], y[ok])
        rho, p = float(res[0]), float(res[1])  # pyright: ignore[reportArgumentType]
    n_scored = int(info.get("n_features", 0))
    return pd.DataFrame([{
        "measure": str(info.get("measure", "")), "n_rows": int(info.get("n_rows", 0)), "n_features_scored": n_scored,
        "n_features_zeroed": n, "spearman_rho": rho, "spearman_p": p, "attribution_s": float(info.get("seconds", np.nan)),
        "rollout_s": rollout_s, "one_rollout_per_feature_s": rollout_s * n_scored}])


def per_feature_tables(per: pd.DataFrame, layout: list[dict]) -> dict[str, pd.DataFrame]:
    """``per`` (one row per layout entry, in its order) split into ``zero_out_per_feature`` (the rankings' own rows)
    and, when the plan has controls, ``zero_out_controls_per_feature`` (their rows, with the informed ranking and the
    feature each is matched to)."""
    lay = pd.DataFrame(layout)
    ctl = lay["ranking"].map(lambda r: split_control(r) is not None).to_numpy(bool)
    # a boolean row selection of a frame is a frame (pandas' annotations leave it open)
    out = {"zero_out_per_feature": cast(pd.DataFrame, per[~ctl]).reset_index(drop=True)}
    if ctl.any():
        c = cast(pd.DataFrame, per[ctl]).copy()
        c.insert(1, "matched_to", lay.loc[ctl, "matched_to"].to_numpy())
        c.insert(4, "target_feature", lay.loc[ctl, "target_feature"].to_numpy().astype(int))
        out["zero_out_controls_per_feature"] = c.reset_index(drop=True)
    return out


def summary_line(summary: pd.DataFrame) -> str:
    """``<ranking> ΔSR <pp>, ...`` of a zero-out summary table."""
    t = summary.set_index("ranking")
    return ", ".join(f"{n} ΔSR {100 * t.loc[n, 'delta_sr']:+.1f} pp" for n in t.index)


def _config(ex) -> ZeroOutConfig:
    own = ex.x.section("zero_out")
    return ZeroOutConfig(site=ex.main_site, k=ex.plan.k, token_kind=ex.plan.token_kind, seed=ex.x.seed,
                         matched_controls=list(own.matched_controls), control_seed=ex.x.seed)


def _study(ex) -> str:
    return summary_line(run_planned(SPEC, ex.trials, _config(ex))[1]["zero_out_summary"])


def _plan(run: Path, cfg: ZeroOutConfig, engine: EngineConfig) -> ExperimentPlan:
    return plan_zero_out(cfg, engine, site_rankings(run, cfg.site))


SPEC = register_experiment(ExperimentSpec(
    name="zero_out", title="Zero-out of each ranking's top-K features (tab:causal-results-summary, tab:pi05-topk).",
    Config=ZeroOutConfig, settings=ZeroOutSettings, study_config=_config, plan=_plan, tables=tables_zero_out,
    seeded_tables=True, study=_study,
    table_titles={"zero_out_summary": "Zero-out per ranking (tab:causal-results-summary)",
                  "zero_out_per_feature": "Per-feature top-K zero-out (tab:pi05-topk)",
                  "zero_out_controls_per_feature": "Per-feature matched controls of the zero-out",
                  "zero_out_attribution": "Action-space attribution as a screen: its rank correlation with ΔSR, its cost"},
    enabled=lambda x, plan: x.section("zero_out").enabled,
    report=[ReportSection("zero-out", "Zero-out per ranking", 60, tables=[("zero_out", "eventsae.report.tables:zero_out_table"),
                                                                          ("zero_out_attribution",
                                                                           "eventsae.report.tables:attribution_screen_table")],
                          figures=["eventsae.report.figures:delta_vs_size_figure"],
                          not_run="no zero-out experiment (eventsae evaluate zero-out)"),
            ReportSection("topk", "Per-feature top-K", 70, tables=[("topk", "eventsae.report.tables:topk_table")],
                          figures=["eventsae.report.figures:topk_bars_figure"],
                          not_run="no zero-out experiment (eventsae evaluate zero-out)")]))
