"""Zero-out at every other stream's best site: the paper reports each stream (pi0.5 PG and AE) at its own layer.

Reads the site choice of the fidelity experiment (``experiments/site_choice.json``, written by the study) and runs
the zero-out experiment at each other stream's best site by Hooked SR, into ``experiments/zero_out__<stream>/``.
"""

from __future__ import annotations

import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from eventsae import rundir
from eventsae.experiments.defs import zero_out
from eventsae.experiments.registry import (
    ExperimentSkipped,
    ExperimentSpec,
    InformedRankingNames,
    Seed,
    TokenSet,
    get_experiment,
    register_experiment,
    study_default,
)
from eventsae.experiments.run import TrialSetting, run_planned
from eventsae.layout import RunLayout
from eventsae.rundir import RunDirError


class ZeroOutStreamsConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    k: int | None = Field(default=None, gt=0, description="top-K per ranking (default: the rankings' K)")
    token_kind: TokenSet = Field(default=None, description="edit only tokens of this kind (default: all)")
    seed: Seed = Field(default=study_default("seed"), description="seed of the bootstrap and permutation tests")
    matched_controls: InformedRankingNames = Field(
        default_factory=lambda: study_default("matched_controls", zero_out.ZeroOutSettings),
        description="informed rankings with matched-random and random-direction rows (empty: none)")


class ZeroOutStreamsSettings(BaseModel):
    """The study's ``experiments.zero_out_streams`` section."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    matched_controls: InformedRankingNames | None = Field(default=None, description=(
        "informed rankings with matched-random and random-direction rows at the other streams' sites (None: the "
        "zero_out section's; empty: none)"))


def other_stream_sites(run_dir) -> dict[str, str]:
    """stream -> its site by the site rule (config order, Hooked SR gate), for every stream but the intervention site's (from the site choice)."""
    from eventsae.experiments.study_runner import site_stream

    path = RunLayout(run_dir).site_choice
    if not path.exists():
        raise RunDirError(f"{path}: no site choice; the study's fidelity experiment writes it")
    choice = rundir.read_json(path)
    if choice["site"] is None:
        raise ExperimentSkipped("every recorded site fails the Hooked SR gate (experiments/site_choice.json)")
    main_stream = site_stream(choice["site"])
    return {st: s for st, s in choice.get("per_stream", {}).items() if st != main_stream}


def run_streams(setting: TrialSetting, cfg: ZeroOutStreamsConfig) -> dict[str, dict[str, pd.DataFrame]]:
    """site -> the zero-out tables at that site, one zero-out per other stream."""
    others = other_stream_sites(setting.run)
    if not others:
        raise ExperimentSkipped("every recorded site is in one stream")
    spec = get_experiment("zero_out")
    out = {}
    for stream, s in sorted(others.items()):
        site_cfg = zero_out.ZeroOutConfig(site=s, k=cfg.k, token_kind=cfg.token_kind, seed=cfg.seed,
                                          matched_controls=list(cfg.matched_controls), control_seed=cfg.seed)
        out[s] = run_planned(spec, setting, site_cfg, name=f"zero_out__{stream}")[1]
    return out


def _config(ex) -> ZeroOutStreamsConfig:
    """The zero-out's settings at the other streams' sites: this section's matched controls, else the zero-out's."""
    own = ex.x.section("zero_out_streams").matched_controls
    controls = own if own is not None else ex.x.section("zero_out").matched_controls
    return ZeroOutStreamsConfig(k=ex.plan.k, token_kind=ex.plan.token_kind, seed=ex.x.seed,
                                matched_controls=list(controls))


def _study(ex) -> str:
    tables = run_streams(ex.trials, _config(ex))
    return "; ".join(f"{s}: " + zero_out.summary_line(t["zero_out_summary"]) for s, t in tables.items())


def _cli(setting: TrialSetting, cfg: ZeroOutStreamsConfig) -> dict[str, pd.DataFrame]:
    return {f"{name} at {s}": df for s, tables in run_streams(setting, cfg).items() for name, df in tables.items()}


def _enabled(x, plan) -> bool:
    from eventsae.experiments.study_runner import site_stream

    return (x.section("zero_out").enabled and x.section("fidelity").enabled
            and len({site_stream(s) for s in plan.sites}) > 1)


SPEC = register_experiment(ExperimentSpec(
    name="zero_out_streams",
    title="Zero-out at every other stream's best site by Hooked SR (needs the study's site choice).",
    Config=ZeroOutStreamsConfig, settings=ZeroOutStreamsSettings, study_config=_config, study=_study, cli=_cli,
    enabled=_enabled))
