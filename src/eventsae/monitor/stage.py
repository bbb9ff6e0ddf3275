"""``eventsae monitor train``: fit a site's failure monitor on a run's recorded rollouts, into ``<run>/monitor/<site>/``.

Reads the run's per-step SAE codes of the site (``eventsae codes``; computed here from the SAE and the activations
when missing) and the raw activations aggregated the same way, labels every step of an episode that did not succeed
as failing, and fits the three probes of :mod:`eventsae.monitor.probe` on one split. Writes::

    monitor.json    site, aggregation, false-alarm rate, the SAE probe's threshold, the SAE's fingerprint, the split,
                    every probe's threshold and test metrics
    probe.npz       the SAE-code probe (what ``eventsae serve --monitor`` scores with); probe_raw.npz, probe_app_l.npz
    metrics.csv/md  one row per probe: its test metrics
    scores.parquet  episode, t, probe, score, failed: the test episodes' per-step scores
    COMPLETE.json
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from eventsae.layout import RunLayout
from eventsae.monitor.probe import PROBES, FittedMonitor, fit_probe, split_episodes
from eventsae.rundir import RunDirError

log = logging.getLogger(__name__)

MONITOR_FILE = "monitor.json"
PROBE_FILE = "probe.npz"


class MonitorConfig(BaseModel):
    """What ``eventsae monitor train`` fits (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    site: str
    false_alarm: float = Field(default=0.05, gt=0, lt=1, description=(
        "target false-alarm rate (split conformal): of successful episodes in which the monitor fires at some step "
        "(calibrate: episode), or of their steps (calibrate: step)"))
    calibrate: Literal["episode", "step"] = Field(default="episode", description=(
        "what the false-alarm rate counts: successful episodes with an alarm, or successful steps with one"))
    aggregation: str = Field(default="kind_mean:action", description="token aggregation of the codes (`eventsae codes`)")
    C: float = Field(default=1.0, gt=0, description="inverse L2 strength of the logistic regressions")
    seed: int = 0
    calibration: float = Field(default=0.25, gt=0, lt=1, description="share of each task's episodes of each outcome "
                                                                     "that calibrates the threshold")
    test: float = Field(default=0.25, gt=0, lt=1, description="share held out for the metrics")
    max_train_steps: int = Field(default=20000, gt=0, description="training steps per probe at most (drawn evenly)")
    tasks: list[str] | None = Field(default=None, description="only the episodes of these tasks (default: all)")


def monitor_dir(run: Path, site: str) -> Path:
    return RunLayout(run).monitor(site)


def _inputs(run: Path, cfg: MonitorConfig, device: str | None = None
            ) -> tuple[dict[str, dict[int, np.ndarray]], pd.DataFrame, str]:
    """({probe input: {episode: codes [T, m]}}, the episode table, the SAE's fingerprint); SAE codes not yet computed
    are encoded on ``device``."""
    from eventsae.experiments.context import ensure_codes, ensure_raw_codes, load_site_sae
    from eventsae.ranking.codes import AggregationConfig, sae_fingerprint
    from eventsae.rollouts import Rollouts

    agg = AggregationConfig.parse(cfg.aggregation)
    episodes = Rollouts.open(run).episode_table()
    stores = {"sae": ensure_codes(run, cfg.site, agg, progress=False, device=device),
              "raw": ensure_raw_codes(run, cfg.site, agg, progress=False)}
    codes = {name: {int(e): s.episode_codes(int(e)) for e in s.episodes["episode"]} for name, s in stores.items()}
    if set(codes["sae"]) != set(codes["raw"]):
        raise RunDirError(f"{run}: the SAE codes and the raw activations of {cfg.site} cover different episodes")
    keep = episodes["episode"].isin(list(codes["sae"]))
    if cfg.tasks is not None:
        unknown = sorted(set(cfg.tasks) - set(episodes["task"]))
        if unknown:
            raise RunDirError(f"{run}: no episodes of tasks {unknown}; recorded: {sorted(set(episodes['task']))}")
        keep &= episodes["task"].isin(cfg.tasks)
    kept = pd.DataFrame(episodes[keep]).reset_index(drop=True)
    sae: Any = load_site_sae(str(run), cfg.site)  # a BatchTopKSAE, the SAELike it is (its weights are Parameters)
    return codes, kept, sae_fingerprint(sae)


def fit_monitors(codes: dict[str, dict[int, np.ndarray]], episodes: pd.DataFrame, cfg: MonitorConfig
                 ) -> tuple[dict[str, FittedMonitor], dict[str, np.ndarray]]:
    """The probes (``sae``, ``raw``, ``app_l`` where their input is given) fitted on one split of ``episodes``
    (episode, task, success), and the split."""
    failed = {int(e): not bool(s) for e, s in zip(episodes["episode"], episodes["success"])}
    n_ok = int(np.asarray(episodes["success"], bool).sum())
    n_failed = len(episodes) - n_ok
    if n_ok < 3 or n_failed < 3:
        raise RunDirError(f"a monitor needs at least 3 successful and 3 failed episodes; got {n_ok} and {n_failed} "
                          "(record more episodes, or cap their length with --max-steps)")
    split = split_episodes(episodes, calibration=cfg.calibration, test=cfg.test, seed=cfg.seed)
    out = {}
    for name in PROBES:
        source = codes.get("raw" if name == "raw" else "sae")
        if source is None:
            continue
        out[name] = fit_probe(name, source, failed, split, alpha=cfg.false_alarm, C=cfg.C, seed=cfg.seed,
                              max_rows=cfg.max_train_steps, calibrate=cfg.calibrate)
    return out, split


def _finite(v: float) -> float | None:
    return None if not math.isfinite(v) else float(v)


def write_monitor(out: Path, cfg: MonitorConfig, fitted: dict[str, FittedMonitor], split: dict[str, np.ndarray],
                  episodes: pd.DataFrame, fingerprint: str) -> Path:
    from eventsae import rundir
    from eventsae.experiments.tables import write_table
    from eventsae.io import atomic_write_json, atomic_write_parquet

    out.mkdir(parents=True, exist_ok=True)
    for name, fm in fitted.items():
        fm.probe.save(out / (PROBE_FILE if name == "sae" else f"probe_{name}.npz"))
    failed = {int(e): not bool(s) for e, s in zip(episodes["episode"], episodes["success"])}
    rows = [{"probe": name, "threshold": fm.threshold, **fm.metrics} for name, fm in fitted.items()]
    write_table(out, "metrics", pd.DataFrame(rows), f"Failure monitor of {cfg.site} (false-alarm target "
                                                   f"{cfg.false_alarm:g}), test episodes")
    scores = [pd.DataFrame({"episode": e, "t": np.arange(len(s)), "probe": name, "score": s, "failed": failed[e]})
              for name, fm in fitted.items() for e, s in fm.test_scores.items()]
    atomic_write_parquet(out / "scores.parquet", pd.concat(scores, ignore_index=True) if scores else pd.DataFrame(
        {"episode": np.zeros(0, np.int64), "t": np.zeros(0, np.int64), "probe": np.zeros(0, str),
         "score": np.zeros(0), "failed": np.zeros(0, bool)}))
    sae = fitted["sae"]
    atomic_write_json(out / MONITOR_FILE, {
        "site": cfg.site, "aggregation": cfg.aggregation, "false_alarm": cfg.false_alarm, "calibrate": cfg.calibrate,
        "threshold": _finite(sae.threshold), "label": "the episode does not succeed", "score": "log-odds of failure",
        "n_features": int(len(sae.probe.coef)), "sae_fingerprint": fingerprint, "config": cfg.model_dump(),
        "split": {k: v.tolist() for k, v in split.items()},
        "probes": {name: {"threshold": _finite(fm.threshold), **{k: _finite(float(v)) for k, v in fm.metrics.items()}}
                   for name, fm in fitted.items()}})
    rundir.mark_complete(out, {"site": cfg.site, "false_alarm": cfg.false_alarm})
    return out


def train_monitor(run: Path, cfg: MonitorConfig, device: str | None = None) -> Path:
    """Fit and write the monitor of ``cfg.site`` in ``run`` (see the module docstring); returns its folder. SAE codes
    not yet computed are encoded on ``device`` (cuda | cpu | auto; not part of the monitor's config)."""
    codes, episodes, fingerprint = _inputs(Path(run), cfg, device)
    fitted, split = fit_monitors(codes, episodes, cfg)
    for name, fm in fitted.items():
        log.info("monitor %s: %s", name, {k: round(v, 3) for k, v in fm.metrics.items()})
    return write_monitor(monitor_dir(Path(run), cfg.site), cfg, fitted, split, episodes, fingerprint)


def split_seed_metrics(run: Path, cfg: MonitorConfig, seeds: list[int], device: str | None = None) -> pd.DataFrame:
    """Every probe's test metrics on each split seed (one row per seed and probe; ``cfg`` with its ``seed`` replaced),
    the inputs read once and nothing written: how much a small recording's figures move with the split."""
    codes, episodes, _ = _inputs(Path(run), cfg, device)
    rows = []
    for seed in seeds:
        fitted, _ = fit_monitors(codes, episodes, cfg.model_copy(update={"seed": int(seed)}))
        rows += [{"seed": int(seed), "probe": name, "threshold": fm.threshold, **fm.metrics} for name, fm in fitted.items()]
    return pd.DataFrame(rows)


__all__ = ["MonitorConfig", "fit_monitors", "write_monitor", "train_monitor", "split_seed_metrics", "monitor_dir",
           "MONITOR_FILE", "PROBE_FILE"]
