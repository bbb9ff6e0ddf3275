"""Joint dropout of random active features (tab:pg-active-drop16): N features drawn from the alive set, zeroed
together.

The paper's probe drops N = 16 features at every site. ``dose_fractions`` adds larger draws at one site (the
intervention site, in the study), each a fraction of that site's alive features, for a dose response. On a
dictionary whose usage is heavy-tailed a uniform draw of 16 (or 64) features mostly picks rare ones, and the code
mass it removes depends on whether it happens to hold one of the few high-mass features (on the token VLA's
``blocks.0``: 1.2% median, 10-90% range 0.3-3.1% for 16 features; 5.7%, 3.2-10.5% for 64), so one draw says little;
a quarter of the alive features removes 24.7% (19.0-31.0%) (docs/results.md, "Joint dropout").

Each dose draw has a random-direction control (``dose_controls``): the ``redirect`` condition of the same features,
which moves every token by as much as the dropout does (the same ‖Δx‖/‖x‖) but in a random direction; its row has
``intervention`` = ``random_direction`` beside the dose row's ``dropout``, and the dose row carries the seed-level
two-sided p of the dose against it (``p_vs_control_seeds``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from eventsae import stats
from eventsae.experiments.engine.db import TrialDB
from eventsae.experiments.engine.trials import Condition, EngineConfig
from eventsae.experiments.registry import (
    ExperimentPlan,
    ExperimentSpec,
    ReportSection,
    Seed,
    TokenSet,
    register_experiment,
    study_default,
)
from eventsae.experiments.run import run_planned
from eventsae.experiments.tables import finer_columns, paired_outcomes, power_columns, site_rankings, sr_columns

if TYPE_CHECKING:
    from eventsae.report.collect import RunData
    from eventsae.report.tables import ReportTable


class JointDropoutSettings(BaseModel):
    """The study's ``experiments.joint_dropout`` section."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    features: int = Field(default=16, gt=0, description="features dropped together at every site (the paper's 16)")
    sites: Literal["all", "intervention"] = Field(default="all", description=(
        "where the paper's 16-feature joint dropout runs: every recorded site (its depth trend) or the intervention "
        "site only"))
    dose_fractions: list[Annotated[float, Field(gt=0, le=1)]] = Field(default_factory=list, description=(
        "further joint-dropout draws at the intervention site only, each of this fraction of its alive features: a "
        "dose response beyond the paper's probe (empty: none)"))
    seeds: list[Seed] = Field(default_factory=lambda: [0, 1, 2], description="empty: no joint dropout")


class JointDropoutConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    sites: list[str]
    n_features: int = Field(default=study_default("features", JointDropoutSettings), gt=0,
                            description="features dropped together")
    dose_fractions: list[Annotated[float, Field(gt=0, le=1)]] = Field(
        default_factory=lambda: study_default("dose_fractions", JointDropoutSettings),
        description="further draws at dose_site only, each of this fraction of its alive features (a dose response; "
                    "empty: none)")
    dose_site: str | None = Field(default=None, description="site of the dose response (default: the first site)")
    seeds: list[Seed] = Field(default_factory=lambda: study_default("seeds", JointDropoutSettings),
                             description="seeds of the feature draws, one condition each")
    token_kind: TokenSet = Field(default=None, description="edit only tokens of this kind (default: all)")
    seed: Seed = Field(default=study_default("seed"), description="seed of the bootstrap and sign-flip tests")
    dose_controls: bool = Field(default=True, description=(
        "run each dose draw's features also as a random-direction edit of the same size (its control row)"))

    @field_validator("dose_site")
    @classmethod
    def _dose_site_is_a_site(cls, v: str | None, info: ValidationInfo) -> str | None:
        sites = info.data.get("sites", [])
        if v is not None and v not in sites:
            raise ValueError(f"dose_site {v!r} is not one of the sites {sites}")
        return v


def dose_count(fraction: float, n_alive: int) -> int:
    """Features in a dose draw: ``fraction`` of the ``n_alive`` alive features, rounded, at least one."""
    return max(1, int(round(fraction * n_alive)))


def plan_joint_dropout(cfg: JointDropoutConfig, engine: EngineConfig, active: dict[str, np.ndarray]) -> ExperimentPlan:
    """``active[site]``: bool [m], the features active in the recorded rollouts (the alive set)."""
    from eventsae.interventions import sample_active_features

    dose_site = cfg.dose_site or cfg.sites[0]
    if dose_site not in cfg.sites:
        raise ValueError(f"dose_site {dose_site!r} is not one of the sites {cfg.sites}")
    reqs, layout = [], []
    for site in cfg.sites:
        n_alive = int(np.asarray(active[site], dtype=bool).sum())
        doses = [dose_count(q, n_alive) for q in cfg.dose_fractions] if site == dose_site else []
        for n in dict.fromkeys([cfg.n_features] + doses):
            controls = []
            for s in cfg.seeds:
                feats = tuple(sample_active_features(active[site], n, s))
                c = Condition(kind="dropout", site=site, features=feats, alpha=0.0, token_kind=cfg.token_kind, seed=s)
                reqs.append(c)
                row = {"site": site, "n_features": n, "n_alive": n_alive, "seed": s, "features": list(feats)}
                layout.append({**row, "intervention": "dropout", "condition": c.id})
                if cfg.dose_controls and n in doses:
                    c = Condition(kind="redirect", site=site, features=feats, alpha=0.0, token_kind=cfg.token_kind, seed=s)
                    reqs.append(c)
                    controls.append({**row, "intervention": "random_direction", "condition": c.id})
            layout += controls
    return ExperimentPlan("joint_dropout", reqs, layout)


def tables_joint_dropout(db: TrialDB, plan: ExperimentPlan, seed: int = 0) -> dict[str, pd.DataFrame]:
    trials = db.trials()
    trials_p = db.trials(with_paths=True)
    lay = pd.DataFrame(plan.layout)
    if "n_features" not in lay.columns:  # plans written before dose responses
        lay["n_features"] = [len(f) for f in lay["features"]]
    if "intervention" not in lay.columns:  # plans written before the dose controls
        lay["intervention"] = "dropout"
    rows = []
    per_episode: dict[tuple, np.ndarray] = {}  # (site, n, intervention) -> [n_episodes] mean over draws
    for (site, n, kind), g in lay.groupby(["site", "n_features", "intervention"], sort=False):  # pyright: ignore[reportGeneralTypeIssues]
        Y, base, _ = paired_outcomes(trials, list(g["condition"]))
        per_seed = Y.mean(axis=1)
        per_episode[(site, n, kind)] = Y.mean(axis=0)
        n_alive = int(g["n_alive"].iloc[0]) if "n_alive" in g else None
        rows.append({"site": site, "n_features": int(n), "intervention": kind,
                     "fraction_of_alive": n / n_alive if n_alive else np.nan,
                     "n_seeds": len(g),
                     **sr_columns("baseline_sr", base), "dropout_sr_mean": float(per_seed.mean()),
                     "dropout_sr_sd": float(per_seed.std(ddof=1)) if len(g) > 1 else np.nan,
                     **sr_columns("dropout_sr_pooled", Y),
                     **stats.paired_mean_delta_interval(Y, base, seed=seed).as_dict("delta_sr"),
                     **power_columns(Y, base, seed), "per_seed_sr": json.dumps([round(float(v), 4) for v in per_seed]),
                     **finer_columns(trials_p, list(g["condition"]))})
    for row in rows:
        ctl = per_episode.get((row["site"], row["n_features"], "random_direction"))
        row["p_vs_control_seeds"] = (stats.paired_signflip_pvalue(per_episode[(row["site"], row["n_features"], "dropout")],
                                                                  ctl, alternative="two-sided", seed=seed)
                                     if row["intervention"] == "dropout" and ctl is not None else np.nan)
    return {"joint_dropout": pd.DataFrame(rows)}


def study_config(x, sites: list[str], main_site: str, token_kind: str | None) -> JointDropoutConfig:
    """The study's joint dropout: ``x`` its ExperimentSettings, ``sites`` the recorded ones, ``main_site`` the
    intervention site (where the dose response runs, and the only site when the section's ``sites`` says so)."""
    own = x.section("joint_dropout")
    return JointDropoutConfig(sites=list(sites) if own.sites == "all" else [main_site],
                              n_features=own.features, dose_fractions=list(own.dose_fractions),
                              dose_site=main_site, seeds=list(own.seeds), token_kind=token_kind, seed=x.seed)


def _config(ex) -> JointDropoutConfig:
    return study_config(ex.x, list(ex.plan.sites), ex.main_site, ex.plan.token_kind)


def _study(ex) -> str:
    t = run_planned(SPEC, ex.trials, _config(ex))[1]["joint_dropout"]
    return ", ".join(f"{s} ({n} features{', random direction' if k == 'random_direction' else ''}): ΔSR {100 * d:+.1f} pp"
                     for s, n, k, d in zip(t["site"], t["n_features"], t["intervention"], t["delta_sr"]))


def _plan(run: Path, cfg: JointDropoutConfig, engine: EngineConfig) -> ExperimentPlan:
    return plan_joint_dropout(cfg, engine, {s: site_rankings(run, s).alive for s in cfg.sites})


def joint_dropout_table(run: RunData) -> ReportTable | None:
    """The report's joint-dropout table: every sub-run's rows (the pooled dropout SR columns left out)."""
    from eventsae.report.tables import phase_table, subrun_rows

    # the rows hold their own site; no site key
    data, missing = subrun_rows(run, "joint_dropout", site_of=None,
                                columns=lambda df: [c for c in df.columns if not c.startswith("dropout_sr_pooled")])
    return phase_table("joint_dropout", "Joint dropout of random active features", data, missing, caption=(
        "All of N randomly drawn active features zeroed at once, for several draws (seeds); the paper's probe is N = 16 "
        "at every site, and rows with a larger N at the intervention site are a dose response. Dropout SR is the mean "
        "over draws with its SD; ΔSR carries a paired interval over the shared episode seeds. A dose row's control "
        "(intervention random_direction) moves every token the dose edits by as much (the same ‖Δx‖/‖x‖) in a random "
        "direction; p vs random direction is the seed-level two-sided sign-flip test of the dose against it."))


SPEC = register_experiment(ExperimentSpec(
    name="joint_dropout", title="Joint dropout of random active features (tab:pg-active-drop16).",
    Config=JointDropoutConfig, settings=JointDropoutSettings, study_config=_config, plan=_plan, tables=tables_joint_dropout, seeded_tables=True, study=_study,
    table_titles={"joint_dropout": "Joint dropout of random active features"},
    cli_aliases={"n_features": ("--n-drop",), "seeds": ("--dropout-seeds",), "dose_fractions": ("--dose",)},
    enabled=lambda x, plan: bool(x.section("joint_dropout").seeds),
    report=[ReportSection("joint-dropout", "Joint dropout", 100, tables=[("joint_dropout", joint_dropout_table)],
                          not_run="no joint dropout (eventsae evaluate joint-dropout)")]))
