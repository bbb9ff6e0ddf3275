"""Decoder-vector steering against the random control (tab:dvec-random-control): x + α d_i vs x + α r (unit r)."""

from __future__ import annotations

from pathlib import Path
from typing import cast

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from eventsae import stats
from eventsae.experiments.engine.db import TrialDB
from eventsae.experiments.engine.trials import Condition, EngineConfig
from eventsae.experiments.registry import (
    ExperimentError,
    ExperimentPlan,
    ExperimentSpec,
    ReportSection,
    Seed,
    TokenSet,
    register_experiment,
    study_default,
)
from eventsae.experiments.run import run_planned
from eventsae.experiments.tables import finer_columns, paired_outcomes, site_rankings, sr_columns
from eventsae.layout import RunLayout
from eventsae.ranking.scoring import RankingResult
from eventsae.rundir import RunDirError


class SteeringSettings(BaseModel):
    """The study's ``experiments.steering`` section."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    enabled: bool = True
    rho: float = Field(default=1.54, gt=0, description=(
        "α = rho × mean ‖x‖ at the site, so that the update is rho times the typical hidden-state norm (the paper's "
        "α = 150 gave rho = 1.54 on OpenVLA)"))
    alpha: float | None = Field(default=None, description="a fixed α instead of rho")
    random_seeds: list[Seed] = Field(default_factory=lambda: [0])


class SteeringConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    site: str
    feature: int | None = Field(default=None, ge=0, description="default: the top event-aligned feature")
    alpha: float | None = Field(default=study_default("alpha", SteeringSettings),
                                description="a fixed α (default: rho × mean ‖x‖)")
    rho: float = Field(default=study_default("rho", SteeringSettings), gt=0, description=(
        "α = rho × mean ‖x‖ of the site's recorded activations (of the edited token kind), so that the update is "
        "rho times the typical hidden-state norm"))
    random_seeds: list[Seed] = Field(default_factory=lambda: study_default("random_seeds", SteeringSettings),
                                    description="seeds of the random unit vectors, one control each")
    token_kind: TokenSet = Field(default=None, description="edit only tokens of this kind (default: all)")
    seed: Seed = Field(default=study_default("seed"), description="seed of the norm sample and of the bootstrap")


def site_norm_alpha(run_dir: Path, site: str, token_kind: str | None, rho: float, seed: int) -> float:
    """α = ``rho`` × mean ‖x‖ over up to 20,000 seeded rows of the token kind in the site's recorded activations."""
    from eventsae.store import ActivationStore, token_set_columns, token_set_mask

    store = ActivationStore.open(RunLayout(run_dir).activations(site))
    idx = store.index(columns=["row", *token_set_columns(token_kind)])
    idx = cast(pd.DataFrame, idx[token_set_mask(idx, token_kind, where=str(store.path))])
    if idx.empty:
        raise RunDirError(f"{store.path}: no rows of token kind {token_kind!r} to scale the steering α by")
    pool = idx["row"].to_numpy()
    rows = np.sort(np.random.default_rng(seed).choice(pool, size=min(len(pool), 20_000), replace=False))
    x = store.read_rows(rows)
    return float(rho * np.linalg.norm(x, axis=1).mean())


def plan_steering(cfg: SteeringConfig, engine: EngineConfig, rankings: RankingResult | None = None) -> ExperimentPlan:
    """Needs ``cfg.alpha`` set (see :func:`site_norm_alpha`)."""
    if cfg.alpha is None:
        raise ExperimentError("plan_steering needs a fixed alpha (resolve rho with site_norm_alpha first)")
    f = cfg.feature
    if f is None:
        if rankings is None:
            raise ExperimentError("steering needs a feature or rankings to take the top event-aligned feature from")
        f = rankings.rankings["event_aligned"][0]
    reqs = [Condition(kind="steer", site=cfg.site, features=(int(f),), alpha=cfg.alpha, token_kind=cfg.token_kind)]
    layout = [{"intervention": "Decoder vector d_i", "feature": int(f), "condition": reqs[0].id}]
    for s in cfg.random_seeds:
        c = Condition(kind="steer_random", site=cfg.site, features=(int(f),), alpha=cfg.alpha,
                      token_kind=cfg.token_kind, seed=s)
        reqs.append(c)
        layout.append({"intervention": "Random unit vector r", "feature": int(f), "seed": s, "condition": c.id})
    return ExperimentPlan("steering", reqs, layout, {"site": cfg.site, "alpha": cfg.alpha})


def tables_steering(db: TrialDB, plan: ExperimentPlan, seed: int = 0) -> dict[str, pd.DataFrame]:
    trials = db.trials()
    trials_p = db.trials(with_paths=True)
    lay = pd.DataFrame(plan.layout)
    rows = []
    for name, g in lay.groupby("intervention", sort=False):
        conds = list(g["condition"])
        Y, base, _ = paired_outcomes(trials, conds)
        sub = trials[trials["condition"].isin(conds)]
        diag = pd.DataFrame(list(sub["diagnostics"]))

        def m(col, diag=diag):
            return float(diag[col].mean()) if col in diag else np.nan  # pyright: ignore[reportArgumentType]

        rows.append({"intervention": name, **sr_columns("sr", Y),
                     **stats.paired_mean_delta_interval(Y, base, seed=seed).as_dict("delta_sr"),
                     "rho": m("mean_rho"), "cos_before": m("mean_cos_before"), "cos_after": m("mean_cos_after"),
                     "norm_x": m("mean_norm_before"), "norm_x_after": m("mean_norm_after"),
                     **finer_columns(trials_p, conds)})
    return {"steering": pd.DataFrame(rows)}


def _config(ex) -> SteeringConfig:
    own = ex.x.section("steering")
    return SteeringConfig(site=ex.main_site, alpha=own.alpha, rho=own.rho, random_seeds=list(own.random_seeds),
                          token_kind=ex.plan.token_kind, seed=ex.x.seed)


def _study(ex) -> str:
    plan, tables = run_planned(SPEC, ex.trials, _config(ex))
    t = tables["steering"]
    return f"α = {plan.meta['alpha']:.3g}: " + ", ".join(f"{i} SR {100 * s:.0f}%"
                                                       for i, s in zip(t["intervention"], t["sr"]))


def _plan(run: Path, cfg: SteeringConfig, engine: EngineConfig) -> ExperimentPlan:
    """A fixed α, else ρ × the site's mean norm; the top event-aligned feature unless one is given."""
    if cfg.alpha is not None:
        alpha = float(cfg.alpha)
    else:
        alpha = site_norm_alpha(run, cfg.site, cfg.token_kind, cfg.rho, cfg.seed)
    rankings = site_rankings(run, cfg.site) if cfg.feature is None else None
    return plan_steering(cfg.model_copy(update={"alpha": alpha}), engine, rankings)


SPEC = register_experiment(ExperimentSpec(
    name="steering",
    title="Decoder-vector steering against a random unit vector of the same α (tab:dvec-random-control).",
    Config=SteeringConfig, settings=SteeringSettings, study_config=_config, plan=_plan, tables=tables_steering, seeded_tables=True, study=_study,
    table_titles={"steering": "Decoder-vector steering vs random control"}, enabled=lambda x, plan: x.section("steering").enabled,
    report=[ReportSection("steering", "Decoder steering vs random control", 110,
                          tables=[("steering", "eventsae.report.tables:steering_table")],
                          not_run="no steering experiment (eventsae evaluate steering)")]))
