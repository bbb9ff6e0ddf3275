"""Success-prediction probes (tab:predictive-fidelity): no trials; SAE codes vs raw hidden states of the recorded
rollouts (see :mod:`eventsae.experiments.probes`), into ``experiments/probes/<site>.{csv,md}``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, field_validator

from eventsae.experiments.context import ensure_codes, ensure_raw_codes
from eventsae.experiments.registry import (
    ExperimentError,
    ExperimentSkipped,
    ExperimentSpec,
    ReportSection,
    Seed,
    register_experiment,
    study_default,
)
from eventsae.experiments.run import TrialSetting
from eventsae.experiments.tables import write_table
from eventsae.layout import RunLayout
from eventsae.rundir import RunDirError


class ProbesSettings(BaseModel):
    """The study's ``experiments.probes`` section."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    enabled: bool = True
    folds: int = Field(default=5, ge=2)


class ProbesConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    sites: list[str] = Field(default_factory=list, description="sites whose codes are probed")
    folds: int = Field(default=study_default("folds", ProbesSettings), ge=2, description="stratified cross-validation folds")
    C: float = Field(default=1.0, gt=0, description="inverse L2 strength of the logistic regression")
    seed: Seed = Field(default=study_default("seed"), description="seed of the folds and of the shuffled-label reference")
    aggregation: str = Field(default="kind_mean:action", description=(
        "token aggregation of the codes (see `eventsae codes`); the study uses each site's aggregation of its rank "
        "stage"))

    @field_validator("aggregation")
    @classmethod
    def _parses(cls, v: str) -> str:
        from pydantic import ValidationError

        from eventsae.ranking.codes import AggregationConfig

        try:
            AggregationConfig.parse(v)
        except ValidationError as exc:  # one line naming the parts of the text that are wrong
            raise ValueError("; ".join(f"{'.'.join(map(str, e['loc'])) or 'aggregation'}: {e['msg']}"
                                       for e in exc.errors())) from None
        return v


def run_probes(run_dir: Path, name: str, sae_codes, raw_codes, episodes: pd.DataFrame, cfg: ProbesConfig
               ) -> pd.DataFrame:
    """Probe table from two :class:`~eventsae.ranking.codes.CodesStore` (SAE codes, raw hidden) and an episode table
    (episode, task, success), written to ``<run>/experiments/probes/<name>.{csv,md}``."""
    from eventsae.experiments.probes import success_probes

    eps_s, Xs = sae_codes.episode_means()
    eps_r, Xr = (None, None) if raw_codes is None else raw_codes.episode_means()
    ep = episodes.set_index("episode").loc[eps_s]
    if eps_r is not None:
        if not np.array_equal(eps_r, eps_s):
            raise RunDirError("SAE codes and raw hidden codes cover different episodes")
    df = success_probes(Xs, Xr, ep["task"].to_numpy(), ep["success"].to_numpy(), folds=cfg.folds, C=cfg.C,
                        seed=cfg.seed)
    write_table(RunLayout(run_dir).experiment("probes"), name, df, "Success-prediction probes (balanced accuracy)")
    return df


def probe_site(run_dir: Path, site: str, agg, episodes: pd.DataFrame, cfg: ProbesConfig,
               progress: bool = True, device: str | None = None) -> pd.DataFrame:
    """The probes of one site on its codes under aggregation ``agg`` (computed once, on ``device``, then read)."""
    codes = ensure_codes(run_dir, site, agg, progress=progress, device=device)
    raw = ensure_raw_codes(run_dir, site, agg, progress=progress)
    return run_probes(run_dir, site, codes, raw, episodes, cfg)


def _config(ex) -> ProbesConfig:
    return ProbesConfig(sites=list(ex.plan.sites), folds=ex.x.section("probes").folds, seed=ex.x.seed)


def _study(ex) -> str:
    from eventsae.pipeline import site_aggregation
    from eventsae.rollouts import Rollouts

    episodes = Rollouts.open(ex.sub).episode_table()
    n_ok, n_fail = int(episodes["success"].sum()), int((~episodes["success"].astype(bool)).sum())  # pyright: ignore[reportArgumentType]
    cfg = _config(ex)
    folds = cfg.folds
    if min(n_ok, n_fail) < folds:
        raise ExperimentSkipped(f"{n_ok} successful and {n_fail} failed recorded rollouts; {folds}-fold stratified "
                                f"probes need at least {folds} of each (record more episodes)")
    out = []
    for site in cfg.sites:
        agg = site_aggregation(RunLayout(ex.sub), site, ex.plan.aggregation, ex.plan.token_kind)
        df = probe_site(ex.sub, site, agg, episodes, cfg, device=ex.trials.device).set_index("input")
        sae, raw = df.loc["SAE", "balanced_accuracy"], df.loc["Raw hidden", "balanced_accuracy"]
        out.append(f"{site}: SAE {sae:.2f} vs raw {raw:.2f}")
    return "; ".join(out)


def _cli(setting: TrialSetting, cfg: ProbesConfig) -> dict[str, pd.DataFrame]:
    from eventsae.ranking.codes import AggregationConfig
    from eventsae.rollouts import Rollouts

    try:
        agg = AggregationConfig.parse(cfg.aggregation)
    except ValueError as exc:
        raise ExperimentError(f"aggregation {cfg.aggregation!r}: {exc}") from exc
    episodes = Rollouts.open(setting.run).episode_table()
    return {f"Success probes at {s}": probe_site(setting.run, s, agg, episodes, cfg, setting.progress,
                                                         device=setting.device)
            for s in cfg.sites}


SPEC = register_experiment(ExperimentSpec(
    name="probes",
    title="Success-prediction probes: SAE codes vs raw hidden states, no trials (tab:predictive-fidelity).",
    Config=ProbesConfig, settings=ProbesSettings, study_config=_config, study=_study, cli=_cli, needs_engine=False,
    enabled=lambda x, plan: x.section("probes").enabled,
    report=[ReportSection("probes", "Success-prediction probes", 120, tables=[("probes", "eventsae.report.tables:probes_table")],
                          not_run="no probes (eventsae evaluate probes)")]))
