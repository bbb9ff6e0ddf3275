"""SAE fidelity (tab:setup): FVE, alive %, L0, raw SR and hooked SR (SR under the reconstruction hook) per site.

In the study the intervention site is then chosen by Hooked SR (:func:`~eventsae.experiments.study_runner.choose_site`)
and written to ``experiments/site_choice.json``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from pydantic import BaseModel, ConfigDict, Field

from eventsae import devices, rundir, stats
from eventsae.experiments.engine.db import TrialDB
from eventsae.experiments.engine.trials import BASELINE, Condition, EngineConfig
from eventsae.experiments.registry import (
    ExperimentPlan,
    ExperimentSpec,
    ReportSection,
    Seed,
    TokenSet,
    register_experiment,
    study_default,
)
from eventsae.experiments.run import TrialSetting, run_planned
from eventsae.experiments.tables import (
    arm_phase_columns,
    condition_trials,
    paired_outcomes,
    power_columns,
    sr_columns,
)
from eventsae.io import atomic_write_json
from eventsae.layout import RunLayout
from eventsae.rundir import RunDirError


class FidelityConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    sites: list[str]
    token_kind: TokenSet = Field(default=None, description="reconstruct only tokens of this kind (default: all)")
    offline_rows: int = Field(default=200_000, gt=0, description="activation rows sampled for FVE / L0 / alive")
    seed: Seed = Field(default=study_default("seed"), description="seed of the sampled activation rows")


def sae_offline_metrics(store, sae, *, max_rows: int = 200_000, seed: int = 0, batch: int = 8192,
                        device: str | None = "cpu") -> dict:
    """FVE, alive fraction and mean L0 of ``sae`` on (a seeded sample of) a store's rows.

    FVE = 1 - sum ||x - x_hat||^2 / sum ||x - mean(x)||^2; alive = fires on >= 1 sampled row. ``device``: where the
    SAE encodes and decodes (cuda | cpu | auto; off the CPU a copy of the SAE, :func:`eventsae.devices.module_on`,
    and each batch move there; the sums come back to the host).
    """
    n = store.n_rows
    if n == 0:
        raise RunDirError(f"{store.path}: no activation rows")
    dev = torch.device(devices.resolve_device(device))
    on_host = dev.type == "cpu" or not isinstance(sae, torch.nn.Module)
    here: Any = sae if on_host else devices.module_on(sae, dev)  # an SAELike: encode, decode
    rows = np.arange(n) if n <= max_rows else np.sort(np.random.default_rng(seed).choice(n, max_rows, replace=False))
    sse = 0.0
    s1 = np.zeros(store.dim)
    s2 = 0.0
    l0 = 0.0
    fired = np.zeros(int(here.d_sae), bool)
    with torch.inference_mode():
        for i in range(0, rows.size, batch):
            x = torch.from_numpy(store.read_rows(rows[i : i + batch]))
            xd = x if on_host else devices.to_device(x, dev)
            z = here.encode(xd)
            xh = here.decode(z)
            sse += float(((xd - xh) ** 2).sum())
            s1 += x.double().sum(0).numpy()
            s2 += float((x.double() ** 2).sum())
            nz = z > 0
            l0 += float(nz.sum())
            fired |= nz.any(0).cpu().numpy()
    sst = s2 - float((s1 ** 2).sum()) / rows.size
    return {"fve": 1.0 - sse / sst if sst > 0 else np.nan, "alive_frac": float(fired.mean()), "l0": l0 / rows.size,
            "n_rows": int(rows.size)}


def plan_fidelity(cfg: FidelityConfig, engine: EngineConfig) -> ExperimentPlan:
    reqs, layout = [], []
    for site in cfg.sites:
        c = Condition(kind="reconstruction", site=site, token_kind=cfg.token_kind)
        reqs.append(c)
        layout.append({"site": site, "condition": c.id})
    return ExperimentPlan("fidelity", reqs, layout)


def tables_fidelity(db: TrialDB, plan: ExperimentPlan, offline: dict[str, dict] | None = None
                    ) -> dict[str, pd.DataFrame]:
    """One row per site; ``offline``: site -> fve, alive_frac, l0 (NaN where missing); last, each phase's rate and
    mean step without hooks and under the reconstruction hook (``<phase>_rate_raw``, ``<phase>_rate_hooked``, ...)."""
    trials = db.trials()
    rows = []
    for item in plan.layout:
        Y, base, _ = paired_outcomes(trials, [item["condition"]])
        d = stats.paired_delta_interval(Y[0], base)
        off = (offline or {}).get(item["site"], {})
        rows.append({"site": item["site"], "fve": off.get("fve", np.nan),
                     "alive_pct": 100 * off.get("alive_frac", np.nan), "l0": off.get("l0", np.nan),
                     **sr_columns("raw_sr", base), **sr_columns("hooked_sr", Y[0]), **d.as_dict("delta_sr"),
                     "n": int(base.size), **power_columns(Y, base),
                     **arm_phase_columns(condition_trials(trials, BASELINE.id), "raw"),
                     **arm_phase_columns(condition_trials(trials, item["condition"]), "hooked")})
    return {"fidelity": pd.DataFrame(rows)}


class FidelitySettings(BaseModel):
    """The study's ``experiments.fidelity`` section."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    enabled: bool = True


def _config(ex) -> FidelityConfig:
    return FidelityConfig(sites=list(ex.plan.sites), token_kind=ex.plan.token_kind, seed=ex.x.seed)


def _study(ex) -> str:
    from eventsae.experiments.study_runner import choose_site, site_stream

    sites = list(ex.plan.sites)
    layout = RunLayout(ex.sub)
    # offline metrics from the SAE stage's diagnostics: held-out episodes, the SAE's own token kind
    offline = {}
    for s in sites:
        d = rundir.read_json(layout.sae_diagnostics(s))
        offline[s] = {"fve": d["fve"], "alive_frac": d["alive_fraction"], "l0": d["l0_inference"]}
    cfg = _config(ex)
    t = run_planned(SPEC, ex.trials, cfg, offline=offline)[1]["fidelity"]
    choice = choose_site(t, sites)
    streams = sorted({site_stream(s) for s in sites})
    per = {st: choose_site(t, [s for s in sites if site_stream(s) == st])["site"] for st in streams}
    choice["per_stream"] = {st: s for st, s in per.items() if s is not None}
    atomic_write_json(layout.site_choice, choice)
    r = t.iloc[0]
    return (f"raw SR {100 * r['raw_sr']:.0f}%; hooked SR " +
            ", ".join(f"{s.split('.blocks.')[0]}.{s.split('.blocks.')[1].split('.')[0]} {100 * h:.0f}%"
                      for s, h in zip(t["site"], t["hooked_sr"])) + f"; intervention site {choice['site'] or 'none (every site refused by the Hooked SR gate)'}")


def _cli(setting: TrialSetting, cfg: FidelityConfig) -> dict[str, pd.DataFrame]:
    """Offline metrics recomputed on the recorded activations (where the run has them), then the trials."""
    offline = None
    if setting.world != "toy":
        from eventsae.store import ActivationStore

        layout = RunLayout(setting.run)
        sae_factory = setting.factories["sae_factory"]
        offline = {s: sae_offline_metrics(ActivationStore.open(layout.activations(s)), sae_factory(s),
                                          max_rows=cfg.offline_rows, seed=cfg.seed, device=setting.device)
                   for s in cfg.sites if (layout.activations(s) / "meta.json").exists()}
    return run_planned(SPEC, setting, cfg, offline=offline)[1]


def _plan(run: Path, cfg: FidelityConfig, engine: EngineConfig) -> ExperimentPlan:
    return plan_fidelity(cfg, engine)


SPEC = register_experiment(ExperimentSpec(
    name="fidelity", title="SAE fidelity: FVE, alive %, L0, raw and hooked SR per site (tab:setup).",
    Config=FidelityConfig, settings=FidelitySettings, study_config=_config, plan=_plan, tables=tables_fidelity, table_titles={"fidelity": "SAE fidelity (tab:setup)"},
    study=_study, cli=_cli, enabled=lambda x, plan: x.section("fidelity").enabled,
    report=[ReportSection("fidelity", "SAE fidelity", 20, tables=[("sae_fidelity", "eventsae.report.tables:fidelity_table")],
                          notes="eventsae.report.tables:site_choice_notes", not_run="no SAEs trained (eventsae sae train)")]))
