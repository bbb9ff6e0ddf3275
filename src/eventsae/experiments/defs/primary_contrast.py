"""The pre-registered primary contrast: one ranking's top-K zero-out against another's, at one declared site.

The study's config declares the contrast before any trial runs (``experiments.primary``: policy, site, ranking,
against, alpha); the paper's claim is that event-aligned features lower SR more than task-mean features at the
analogue of the paper's site (the last block of the token VLA). Its conditions are the zero-out experiment's own
(single-feature α = 0 edits of both rankings' top-K), so in the study it reuses those trials and runs none.

The test is two-sided, at the declared alpha and outside every Holm family: the sign-flip test over seeds of the
per-seed difference of the two rankings' K-feature mean success (:func:`eventsae.stats.paired_signflip_pvalue`),
with a paired Newcombe interval for the difference and its power under the stated model
(:func:`eventsae.stats.detectable_drop` with ``against_q``: the other ranking's observed loss rate).
"""

from __future__ import annotations

from pathlib import Path
from typing import cast

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, model_validator

from eventsae import stats
from eventsae.experiments.engine.db import TrialDB
from eventsae.experiments.engine.trials import EngineConfig
from eventsae.experiments.registry import (
    ExperimentPlan,
    ExperimentSkipped,
    ExperimentSpec,
    Seed,
    TokenSet,
    register_experiment,
    study_default,
)
from eventsae.experiments.run import run_planned
from eventsae.experiments.tables import (
    STATED_EFFECT,
    arm_phase_columns,
    condition_trials,
    edit_reach,
    paired_outcomes,
    reverse_flip_rate,
    site_rankings,
    top_ranked,
    zero_condition,
)
from eventsae.ranking import RANKING_TITLES, RANKINGS

VERDICTS = ("supported", "contradicted", "not detected", "no reach", "same features")


class PrimaryContrastConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    site: str
    ranking: str = Field(default="event_aligned", description="the ranking the claim is about")
    against: str = Field(default="task_mean", description="the ranking it is compared with")
    k: int | None = Field(default=None, gt=0, description="top-K per ranking (default: the rankings' K)")
    alpha: float = Field(default=0.05, gt=0, lt=1, description="two-sided level of the one pre-registered test")
    token_kind: TokenSet = Field(default=None, description="edit only tokens of this kind (default: all)")
    seed: Seed = Field(default=study_default("seed"), description="seed of the sign-flip test and the power simulation")

    @model_validator(mode="after")
    def _check(self):
        bad = [r for r in (self.ranking, self.against) if r not in RANKINGS]
        if bad:
            raise ValueError(f"{bad} are not rankings; rankings: {', '.join(RANKINGS)}")
        if self.ranking == self.against:
            raise ValueError(f"the contrast needs two different rankings, got {self.ranking!r} twice")
        return self


def plan_primary(cfg: PrimaryContrastConfig, engine: EngineConfig, rankings) -> ExperimentPlan:
    ranked = top_ranked(rankings, [cfg.ranking, cfg.against], cfg.k)
    reqs, layout = [], []
    for arm, name in (("ranking", cfg.ranking), ("against", cfg.against)):
        for f in ranked[name]:
            c = zero_condition(cfg.site, f, cfg.token_kind)
            reqs.append(c)
            layout.append({"arm": arm, "ranking": name, "feature": int(f), "condition": c.id})
    return ExperimentPlan("primary_contrast", reqs, layout,
                          {"site": cfg.site, "ranking": cfg.ranking, "against": cfg.against, "alpha": cfg.alpha})


def verdict(delta: float, p: float, alpha: float, reach: float, overlap: float = 0.0) -> str:
    """One of :data:`VERDICTS`: the claim (``ranking`` lowers SR more than ``against``) is supported when the
    two-sided test rejects with a negative difference, contradicted when it rejects with a positive one. When the two
    rankings' top-K are the same features (``overlap`` 1) both arms run the same edits, so the difference is zero by
    construction and the test is no test: "same features", whatever the trials gave."""
    if overlap >= 1:
        return "same features"
    if not reach > 0:
        return "no reach"
    if p <= alpha:
        return "supported" if delta < 0 else "contradicted"
    return "not detected"


def contrast_numbers(y_r: np.ndarray, y_a: np.ndarray, base: np.ndarray, alpha: float, seed: int, reach: float,
                     overlap: float = 0.0) -> dict:
    """The contrast's statistics from the two arms' outcomes y_r, y_a [K, n] (or per-seed means [1, n]) and the
    paired baseline [n]: interval, two-sided sign-flip p, power under the stated model, verdict. ``overlap``: the
    share of the ranking's top-K that the against ranking's top-K holds too (1: the same features)."""
    d = stats.paired_contrast_interval(y_r, y_a)
    p = stats.paired_signflip_pvalue(y_r.mean(axis=0), y_a.mean(axis=0), alternative="two-sided", seed=seed)
    n, s = int(base.size), int(base.sum())
    r = reverse_flip_rate(np.vstack([y_r, y_a]), base)[0]
    q_against = float(1 - y_a[:, base == 1].mean()) if s else np.nan
    det = pow_ = np.nan
    if s:
        det = stats.detectable_drop(n, s, reverse_rate=r, against_q=q_against, alpha=alpha, seed=seed)
        pow_ = stats.power_at(STATED_EFFECT, n, s, reverse_rate=r, against_q=q_against, alpha=alpha, seed=seed)
    return {"n": n, "sr_ranking": float(y_r.mean()), "sr_against": float(y_a.mean()), "baseline_sr": float(base.mean()),
            **d.as_dict("delta_contrast"), "p_primary": p, "alpha": alpha, "detectable_difference": det,
            "power": pow_, "reverse_rate": r, "forward_reach": reach, "overlap": float(overlap),
            "verdict": verdict(d.estimate, p, alpha, reach, overlap)}


def contrast_tables(trials: pd.DataFrame, layout: list[dict], alpha: float, seed: int) -> tuple[dict, pd.DataFrame]:
    """The contrast's row (last, each arm's phase rates and mean steps over its K features' trials:
    ``<phase>_rate_ranking``, ``<phase>_rate_against``, ...) and its per-seed pairs (task, seed, variation; each
    arm's mean success over its K features; the baseline), from the trial table and the plan's layout (see the
    module docstring)."""
    lay = pd.DataFrame(layout)
    arms = {a: list(lay.loc[lay["arm"] == a, "condition"]) for a in ("ranking", "against")}
    y_r, base, keys = paired_outcomes(trials, arms["ranking"])
    y_a, _, _ = paired_outcomes(trials, arms["against"])
    reach = edit_reach(cast(pd.DataFrame, trials[trials["condition"].isin(arms["ranking"])]))["forward_reach"]
    ranking, against = str(lay.loc[lay["arm"] == "ranking", "ranking"].iloc[0]), str(
        lay.loc[lay["arm"] == "against", "ranking"].iloc[0])
    overlap = len(set(arms["ranking"]) & set(arms["against"])) / max(len(arms["ranking"]), 1)
    row = {"ranking": ranking, "against": against, "K": len(arms["ranking"]),
           **contrast_numbers(y_r, y_a, base, alpha, seed, reach, overlap),
           **arm_phase_columns(condition_trials(trials, arms["ranking"]), "ranking"),
           **arm_phase_columns(condition_trials(trials, arms["against"]), "against")}
    pairs = keys.to_frame(index=False).assign(y_ranking=y_r.mean(axis=0), y_against=y_a.mean(axis=0), base=base)
    return row, pairs


def pooled_contrast(pairs: list[pd.DataFrame], rows: list[dict], alpha: float, seed: int = 0) -> dict:
    """The contrast pooled over replicates (policy training seeds), the replicate as a block: every pair of every
    replicate enters the sign-flip test and the interval once (under the null each pair's sign flips on its own, so
    the blocks need no further care); ``pairs`` are the replicates' per-seed tables, ``rows`` their contrast rows
    (reach: the smallest replicate's)."""
    if len(pairs) < 2:
        raise ValueError(f"pooling needs at least two replicates, got {len(pairs)}")
    allp = pd.concat(pairs, ignore_index=True)
    y_r = allp["y_ranking"].to_numpy(float)[None, :]
    y_a = allp["y_against"].to_numpy(float)[None, :]
    base = allp["base"].to_numpy().astype(int)
    reach = float(min(float(r["forward_reach"]) for r in rows))
    # pairs of replicates whose rankings pick the same features are zero by construction: the pooled test is a test
    # only through the others, so it is "same features" only when every replicate's are
    overlap = float(min(float(r.get("overlap", 0.0)) for r in rows))
    return {"ranking": rows[0]["ranking"], "against": rows[0]["against"], "K": rows[0]["K"],
            **contrast_numbers(y_r, y_a, base, alpha, seed, reach, overlap), "replicates": len(pairs)}


def tables_primary(db: TrialDB, plan: ExperimentPlan, seed: int = 0) -> dict[str, pd.DataFrame]:
    row, pairs = contrast_tables(db.trials(), plan.layout, float(plan.meta.get("alpha", 0.05)), seed)
    return {"primary_contrast": pd.DataFrame([{"site": plan.meta.get("site", ""), **row}]),
            "primary_contrast_pairs": pairs}


def describe(row) -> str:
    """One sentence: the contrast, its estimate, p and verdict (what a reader needs to know of a null)."""
    title = lambda r: RANKING_TITLES.get(r, r)  # noqa: E731
    head = (f"{title(row['ranking'])} − {title(row['against'])} ΔSR {100 * row['delta_contrast']:+.1f} pp "
            f"[{100 * row['delta_contrast_lo']:+.1f}, {100 * row['delta_contrast_hi']:+.1f}], two-sided p "
            f"{row['p_primary']:.3g} (α {row['alpha']:g}): {row['verdict']}")
    if row["verdict"] == "same features":
        head += ("; the two rankings' top-K are the same features, so both arms ran the same edits and the contrast "
                 "cannot test the claim at this site")
    elif row["verdict"] == "not detected":
        det = row["detectable_difference"]
        head += (f"; the test detects a difference of {100 * det:.1f} pp with 80% power" if np.isfinite(det)
                 else "; too few baseline successes for 80% power at any difference")
    return head


def _config(ex) -> PrimaryContrastConfig:
    """The contrast the study's shared ``primary`` declares (its section has no fields)."""
    prim = ex.x.primary
    return PrimaryContrastConfig(site=prim.site, ranking=prim.ranking, against=prim.against, alpha=prim.alpha,
                                 k=ex.plan.k, token_kind=ex.plan.token_kind, seed=ex.x.seed)


def _study(ex) -> str:
    prim = ex.x.primary
    if ex.main_site != prim.site:
        raise ExperimentSkipped(f"the pre-registered site {prim.site} is not the intervention site ({ex.main_site}): "
                                "it was refused by the Hooked SR gate (experiments/site_choice.json)")
    row = run_planned(SPEC, ex.trials, _config(ex))[1]["primary_contrast"].iloc[0]
    return describe(row)


def _plan(run: Path, cfg: PrimaryContrastConfig, engine: EngineConfig) -> ExperimentPlan:
    return plan_primary(cfg, engine, site_rankings(run, cfg.site))


SPEC = register_experiment(ExperimentSpec(
    name="primary_contrast", title="The pre-registered primary contrast: one ranking's zero-out against another's.",
    Config=PrimaryContrastConfig, study_config=_config, plan=_plan, tables=tables_primary, seeded_tables=True, study=_study,
    table_titles={"primary_contrast": "Primary contrast (pre-registered, two-sided, outside the Holm families)",
                  "primary_contrast_pairs": "Primary contrast: each arm's mean success per episode seed"},
    enabled=lambda x, plan: x.primary is not None and plan.name in (x.primary.policy, *x.primary.replicates)))
