"""Cross-task activation injection: task A's recorded activations written into task B's rollouts, at the matching
phase, and how often B's rollout then follows A.

For each (A, B) pair and mode, task B's trials run with an :class:`eventsae.interventions.InjectEdit` at the site:

* ``all``: every edited token's hidden state (the token set; all tokens by default) replaced by task A's mean
  recorded hidden state at the row's phase (per position within the token set);
* ``features``: only the SAE codes of one event's top features swapped for those of A's state at that phase
  (x' = x + (Enc(v_A)_S - Enc(x)_S) W_dec[S]: B's other codes and the SAE error term stay B's). S is the event-aligned
  top-K of task A's event (the cluster of A whose top-K scores sum highest in ``rankings/<site>/scores.npz``),
  or the ``features`` given.

The source (:class:`eventsae.interventions.InjectionSource`, ``experiments/inject/sources/<A>__<B>__<hash>.npz``) is
the mean over A's recorded rows (``activations/<site>``, A's episodes by the episode table's task) per phase bin:
``align = phase`` bins A's steps by the online phase detector (:class:`eventsae.events.online_phase.
OnlinePhaseDetector`, run over A's step tables with the gripper command of the step before, as the trial worker
runs it) and the worker gives each B row its online phase; ``progress`` bins by the time-normalised step (A: t / T
of its episode; B: t over the median recorded length of B's episodes) in ``bins`` equal parts; ``auto``
(default) takes ``phase`` where A's recorded steps pass through two phases or more, else ``progress``. The codes of
A's state in features mode are those of A's mean vector of the bin (not the mean of A's codes).

Outcomes per B trial, against the baseline trials of both tasks on the same seeds: ``follows A`` (final position):
the trial's end-effector displacement (final minus start) is nearer the mean displacement of A's baseline trials
than that of B's; ``follows A (events)``: the env phases it reached (reached, grasped, lifted, placed) are nearer
A's baseline rates than B's (NaN where the env reports no phases or both tasks reach the same ones); and B's own
success. ``shift_to_a``: the mean projection of the displacement on the line from B's mean baseline displacement
(0) to A's (1), a graded reading of the same position (above 1: past A's). Each as a rate with its Wilson interval beside B's baseline (the same rule applied to B's unedited trials),
with the paired change.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Literal, cast

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from eventsae import stats
from eventsae.envs.base import PHASES as ENV_PHASES
from eventsae.events.vlm import PHASES as EVENT_PHASES
from eventsae.experiments.engine.db import TrialDB
from eventsae.experiments.engine.trials import BASELINE, Condition, EngineConfig
from eventsae.experiments.registry import (
    ExperimentError,
    ExperimentPlan,
    ExperimentSkipped,
    ExperimentSpec,
    ReportSection,
    Seed,
    TokenSet,
    register_experiment,
    study_default,
)
from eventsae.experiments.run import run_planned
from eventsae.experiments.tables import sr_columns
from eventsae.interventions import InjectionSource, write_injection_source
from eventsae.layout import RunLayout

if TYPE_CHECKING:
    from eventsae.report.collect import RunData
    from eventsae.report.tables import ReportTable

MODES = ("all", "features")
Mode = Literal["all", "features"]
Align = Literal["auto", "phase", "progress"]


class InjectSettings(BaseModel):
    """The study's ``experiments.inject`` section. Off by default: each (pair, mode) runs B's episodes again (two
    modes over every task of a suite double the zero-out's trial count of one feature per task); the paper profile
    turns it on. Its episodes are the study's ``episodes_per_task`` (one trial database fixes the seeds)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    enabled: bool = False
    pairs: list[str] | None = Field(default=None, description=(
        "source:target task pairs, 'A:B' (default: each task into the next of the suite, the last into the first)"))
    modes: list[Mode] = Field(default_factory=lambda: list(MODES), description=(
        "all: the token set's hidden states replaced; features: only one event's top-K SAE codes swapped"))
    align: Align = Field(default="auto", description=(
        "phase bins: the online phase detector's (phase), the time-normalised step (progress), or phase where A's "
        "recorded steps have two phases or more (auto)"))
    bins: int = Field(default=10, gt=0, description="progress bins (align = progress)")


class InjectConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    site: str
    pairs: list[str] | None = Field(default=None, description=(
        "source:target task pairs, 'A:B' (default: each engine task into the next, the last into the first)"))
    modes: list[Mode] = Field(default_factory=lambda: study_default("modes", InjectSettings), description=(
        "all | features (comma-separated)"))
    features: list[int] | None = Field(default=None, description=(
        "features mode: the features swapped (default: the event-aligned top-K of A's event)"))
    k: int | None = Field(default=None, gt=0, description="features mode: top-K of A's event (default: the rankings' K)")
    align: Align = Field(default=study_default("align", InjectSettings), description="auto | phase | progress")
    bins: int = Field(default=study_default("bins", InjectSettings), gt=0, description="progress bins")
    token_kind: TokenSet = Field(default=None, description="edit only tokens of this kind (default: all)")
    seed: Seed = Field(default=study_default("seed"), description="seed of the tables' intervals")


def task_pairs(pairs: list[str] | None, tasks: list[str]) -> list[tuple[str, str]]:
    """(A, B) pairs from ``'A:B'`` strings (tasks of ``tasks``), default each task into the next, cyclically."""
    if pairs is None:
        if len(tasks) < 2:
            raise ExperimentSkipped(f"injection needs two tasks; the engine has {tasks}")
        return [(tasks[i], tasks[(i + 1) % len(tasks)]) for i in range(len(tasks))] if len(tasks) > 2 else [
            (tasks[0], tasks[1]), (tasks[1], tasks[0])]
    out = []
    for p in pairs:
        a, sep, b = p.partition(":")
        if not sep or not a or not b or a == b:
            raise ExperimentError(f"pair {p!r}: expected 'A:B' with two different tasks")
        unknown = [t for t in (a, b) if t not in tasks]
        if unknown:
            raise ExperimentError(f"pair {p!r}: {unknown} not among the engine's tasks {tasks}")
        out.append((a, b))
    return out


def _step_phases(steps: pd.DataFrame) -> np.ndarray:
    """The online phase index of every step of one episode's step table (sorted by t), with the gripper command of
    the step before (as the trial worker runs the detector, before the policy acts; step 0: open)."""
    from eventsae.events.online_phase import OnlinePhaseDetector

    ee = steps[["ee_x", "ee_y", "ee_z"]].to_numpy(np.float64)
    grip = steps["gripper_action"].to_numpy(np.float64) if "gripper_action" in steps else np.zeros(len(steps))
    prev = np.r_[0.0, grip[:-1]]
    obj = steps[["obj_x", "obj_y", "obj_z"]].to_numpy(np.float64) if "obj_x" in steps else None
    det = OnlinePhaseDetector(1)
    return np.array([int(det.update(ee[t], prev[t:t + 1], None if obj is None else obj[t])[0])
                     for t in range(len(steps))], np.int64)


def source_vectors(run: Path, site: str, task: str, token_kind: str | None, align: str, n_bins: int,
                   chunk_rows: int = 65536) -> tuple[np.ndarray, np.ndarray, str]:
    """``(vectors [n_bins' + 1, n_tok, d], counts [n_bins' + 1], align)``: task ``task``'s mean recorded hidden state
    at ``site`` per bin and position within the token set (row n_bins': every bin), the align actually used
    (``auto`` resolved; n_bins' = len(PHASES) for ``phase``). Bins A's steps as in the module docstring."""
    from eventsae.rollouts import Rollouts
    from eventsae.store import ActivationStore, token_set_columns, token_set_mask

    store_dir = RunLayout(run).activations(site)
    if not (store_dir / "meta.json").exists():
        raise ExperimentSkipped(f"{store_dir} holds no recorded activations: record the site first")
    store = ActivationStore.open(store_dir)
    rollouts = Rollouts.open(run)
    eps = rollouts.episode_table()
    mine = eps[eps["task"] == task]
    if mine.empty:
        raise ExperimentSkipped(f"no recorded episode of task {task!r} in {run}")
    steps = rollouts.steps([int(e) for e in mine["episode"]]).sort_values(["episode", "t"])
    phase = {int(cast(int, e)): _step_phases(g) for e, g in steps.groupby("episode", sort=True)}
    if align == "auto":
        seen = np.unique(np.concatenate(list(phase.values())))
        align = "phase" if seen.size >= 2 else "progress"
    nb = len(EVENT_PHASES) if align == "phase" else int(n_bins)
    length = dict(zip(mine["episode"].astype(int), mine["length"].astype(int)))
    idx = store.index([int(e) for e in mine["episode"]],
                      columns=["row", "episode", "step", "call", "denoise_step", *token_set_columns(token_kind)])
    idx = idx[token_set_mask(idx, token_kind, str(store_dir))].reset_index(drop=True)
    if idx.empty:
        raise ExperimentSkipped(f"no recorded row of task {task!r} at {site} in token set {token_kind or 'all'}")
    pos = np.asarray(idx.groupby(["episode", "step", "call", "denoise_step"], sort=False).cumcount())
    ep, st = np.asarray(idx["episode"]), np.asarray(idx["step"])
    if align == "phase":
        b = np.array([phase[int(e)][min(int(t), len(phase[int(e)]) - 1)] for e, t in zip(ep, st)], np.int64)
    else:
        T = np.array([length[int(e)] for e in ep], np.float64)
        b = np.minimum((st / np.maximum(T, 1) * nb).astype(np.int64), nb - 1)
    n_tok, d = int(pos.max()) + 1, store.dim
    sums = np.zeros((nb + 1, n_tok, d))
    cnt = np.zeros((nb + 1, n_tok))
    rows = np.asarray(idx["row"], np.int64)
    order = np.argsort(rows, kind="stable")
    for i in range(0, len(order), chunk_rows):
        sel = order[i:i + chunk_rows]
        x = store.read_rows(rows[sel]).astype(np.float64)
        for where in (b[sel], np.full(sel.size, nb)):
            np.add.at(sums, (where, pos[sel]), x)
            np.add.at(cnt, (where, pos[sel]), 1)
    vec = sums / np.maximum(cnt, 1)[..., None]
    # a (bin, position) without rows: that position over every bin; a bin without rows: the nearest bin with rows
    # (progress) or every bin's (phase)
    empty_pos = cnt == 0
    vec[empty_pos] = np.broadcast_to(vec[nb], vec.shape)[empty_pos]
    filled = np.flatnonzero(cnt[:nb].sum(axis=1) > 0)
    for j in range(nb):
        if cnt[j].sum() == 0:
            vec[j] = vec[filled[np.argmin(np.abs(filled - j))]] if align == "progress" and filled.size else vec[nb]
    steps_per_bin = pd.Series(b).groupby(b).size()
    counts = np.array([int(cast(int, steps_per_bin.get(j, 0))) for j in range(nb)] + [len(b)], np.int64)
    return vec.astype(np.float32), counts, align


def event_features(run: Path, site: str, task: str, k: int | None) -> tuple[list[int], str]:
    """The event-aligned top-K alive features of task ``task``'s event whose top-K scores sum highest, and that
    event's cluster (from ``rankings/<site>``)."""
    from eventsae.experiments.tables import site_rankings

    try:
        rk = site_rankings(run, site)
    except Exception as exc:  # no rankings: features mode cannot choose its features
        raise ExperimentSkipped(f"features mode needs the rankings of {site} (or --features): {exc}") from exc
    kk = int(k or rk.k)
    rows = np.flatnonzero(rk.clusters["task"].to_numpy() == task)
    if not rows.size:
        raise ExperimentSkipped(f"no ranked event of task {task!r} at {site}: features mode needs one (or --features)")
    A = np.where(rk.alive[None, :], rk.A[rows], -np.inf)
    top = np.argsort(-A, axis=1, kind="stable")[:, :kk]
    best = int(np.argmax(np.take_along_axis(A, top, axis=1).sum(axis=1)))
    return sorted(int(f) for f in top[best]), str(rk.clusters["cluster"].iloc[rows[best]])


def median_length(run: Path, task: str) -> int | None:
    from eventsae.rollouts import Rollouts

    eps = Rollouts.open(run).episode_table()
    mine = eps[eps["task"] == task]
    return int(np.median(mine["length"])) if len(mine) else None


def plan_inject(run: Path, cfg: InjectConfig, engine: EngineConfig) -> ExperimentPlan:
    """Write the sources of every pair and plan B's injected trials (with the baseline on both tasks)."""
    pairs = task_pairs(cfg.pairs, list(engine.tasks))
    if not cfg.modes:
        raise ExperimentError("modes: none given (all, features)")
    folder = RunLayout(run).experiment("inject") / "sources"
    reqs: list = []
    layout: list[dict] = []
    aligns = {}
    for a, b in pairs:
        vec, counts, align = source_vectors(run, cfg.site, a, cfg.token_kind, cfg.align, cfg.bins)
        horizon = median_length(run, b) or median_length(run, a) or int(engine.max_steps or 1)
        path = write_injection_source(folder, InjectionSource(vec, counts, align, horizon, a, b, cfg.site, cfg.token_kind))
        aligns[f"{a}:{b}"] = align
        reqs.append((BASELINE, [a, b]))
        for mode in cfg.modes:
            feats, event = (cfg.features or [], "") if mode == "all" or cfg.features else event_features(
                run, cfg.site, a, cfg.k)
            if mode == "all":
                feats = []
            c = Condition(kind="inject", site=cfg.site, features=tuple(feats), token_kind=cfg.token_kind,
                          source=str(path))
            reqs.append((c, [b]))
            layout.append({"source": a, "target": b, "mode": mode, "features": list(feats), "event": event,
                           "align": align, "horizon": int(horizon), "condition": c.id})
    return ExperimentPlan("inject", reqs, layout, {"site": cfg.site, "align": aligns})


def _displacement(paths) -> np.ndarray:
    return np.stack([np.asarray(p, np.float64)[-1] - np.asarray(p, np.float64)[0] for p in paths])  # [n, 3]


def _reached(trials: pd.DataFrame) -> np.ndarray | None:
    """bool [n, len(ENV_PHASES)]: the env phases each trial reached; None when a trial's env reports none."""
    ps = list(trials["phase_steps"]) if "phase_steps" in trials else []
    if not ps or any(not isinstance(p, dict) for p in ps):
        return None
    return np.array([[p.get(ph) is not None for ph in ENV_PHASES] for p in ps], bool)


def follow_outcomes(trials_p: pd.DataFrame, cond: str, source: str, target: str) -> dict[str, np.ndarray]:
    """Per (seed, variation) of the target's baseline: ``follow``/``follow_base`` (final position nearer A's mean
    baseline displacement than B's; for the condition and for B's baseline trials), ``events``/``events_base``
    (NaN-free only where the env reports phases and A and B differ in them), ``success``/``success_base``."""
    def rows(c: str, task: str) -> pd.DataFrame:
        df = trials_p[(trials_p["condition"] == c) & (trials_p["task"] == task)]
        return cast(pd.DataFrame, df).set_index(["seed", "variation"]).sort_index()

    base_b, base_a, inj = rows(BASELINE.id, target), rows(BASELINE.id, source), rows(cond, target)
    if base_a.empty or base_b.empty:
        raise ExperimentError(f"no baseline trials of {source} and {target}: run the experiment to completion")
    missing = base_b.index.difference(inj.index)
    if len(missing):
        raise ExperimentError(f"condition {cond} lacks {len(missing)} of {target}'s baseline trials")
    inj = inj.reindex(base_b.index)
    mu_a, mu_b = _displacement(base_a["ee_path"]).mean(axis=0), _displacement(base_b["ee_path"]).mean(axis=0)

    def follows(df: pd.DataFrame) -> np.ndarray:
        d = _displacement(df["ee_path"])
        return (np.linalg.norm(d - mu_a, axis=1) < np.linalg.norm(d - mu_b, axis=1)).astype(int)

    out = {"follow": follows(inj), "follow_base": follows(base_b), "success": inj["success"].to_numpy(int),
           "success_base": base_b["success"].to_numpy(int)}
    ra, rb, ri, rbb = _reached(base_a), _reached(base_b), _reached(inj), _reached(base_b)
    if ra is not None and rb is not None and ri is not None and rbb is not None:
        pa, pb = ra.mean(axis=0), rb.mean(axis=0)
        if np.abs(pa - pb).sum() > 0:
            out["events"] = (np.abs(ri - pa).sum(axis=1) < np.abs(ri - pb).sum(axis=1)).astype(int)
            out["events_base"] = (np.abs(rbb - pa).sum(axis=1) < np.abs(rbb - pb).sum(axis=1)).astype(int)
    d = _displacement(inj["ee_path"])
    out["final_to_a"] = np.linalg.norm(d - mu_a, axis=1)
    ab = mu_a - mu_b
    out["shift"] = (d - mu_b) @ ab / max(float(ab @ ab), 1e-12)
    return out


def tables_inject(db: TrialDB, plan: ExperimentPlan, seed: int = 0) -> dict[str, pd.DataFrame]:
    """``inject``: one row per (pair, mode): B's follows-A rates (final position; env events where known) and
    success, with Wilson intervals, beside B's baseline and the paired change."""
    trials_p = db.trials(with_paths=True)
    site = plan.meta.get("site", "")
    rows = []
    for item in plan.layout:
        o = follow_outcomes(trials_p, item["condition"], item["source"], item["target"])
        row: dict = {"source": item["source"], "target": item["target"], "mode": item["mode"], "site": site,
                     "features": ",".join(map(str, item["features"])) or "all",
                     "align": item["align"], "n": len(o["follow"])}
        row |= sr_columns("follows_a", o["follow"]) | sr_columns("baseline_follows_a", o["follow_base"])
        row |= stats.paired_delta_interval(o["follow"], o["follow_base"]).as_dict("delta_follows_a")
        if "events" in o:
            row |= sr_columns("follows_a_events", o["events"]) | sr_columns("baseline_follows_a_events",
                                                                           o["events_base"])
        else:
            row |= {"follows_a_events": np.nan}
        row |= sr_columns("target_sr", o["success"]) | sr_columns("baseline_target_sr", o["success_base"])
        row |= stats.paired_delta_interval(o["success"], o["success_base"]).as_dict("delta_target_sr")
        row["final_dist_to_a_mean"] = round(float(o["final_to_a"].mean()), 4)
        row["shift_to_a"] = round(float(o["shift"].mean()), 3)
        rows.append(row)
    return {"inject": pd.DataFrame(rows)}


def _config(ex) -> InjectConfig:
    s = ex.x.section("inject")
    return InjectConfig(site=ex.main_site, pairs=s.pairs, modes=s.modes, align=s.align, bins=s.bins, k=ex.plan.k,
                        token_kind=ex.plan.token_kind, seed=ex.x.seed)


def _study(ex) -> str:
    t = run_planned(SPEC, ex.trials, _config(ex))[1]["inject"]
    return ", ".join(f"{a}→{b} {m}: follows A {100 * f:.0f}%" for a, b, m, f in
                     zip(t["source"], t["target"], t["mode"], t["follows_a"]))


def inject_table(run: RunData) -> ReportTable | None:
    """The report's injection table: every sub-run's rows of ``inject``."""
    from eventsae.report.tables import phase_table, subrun_rows

    data, missing = subrun_rows(run, "inject")
    return phase_table("inject", "Cross-task activation injection", data, missing, caption=(
        "Task A's recorded activations written into task B's rollouts at the matching phase (align: the online phase "
        "detector's phase, or the time-normalised step): all = every edited token's hidden state replaced by A's mean "
        "at that phase; features = only the SAE codes of A's event's top-K features swapped for A's (B's other codes "
        "and the SAE error term kept). Follows A: the trial's final end-effector displacement is nearer A's baseline "
        "mean than B's (events: the env phases reached, where the env reports them); baseline: the same rule on B's "
        "unedited trials. Rates with Wilson 95% intervals; Δ: paired change against B's baseline on the same seeds."))


SPEC = register_experiment(ExperimentSpec(
    name="inject",
    title="Cross-task activation injection: task A's activations (all, or one event's SAE features) in task B.",
    Config=InjectConfig, settings=InjectSettings, study_config=_config, plan=plan_inject, tables=tables_inject,
    seeded_tables=True, study=_study,
    table_titles={"inject": "Cross-task activation injection: how often B follows A"},
    enabled=lambda x, plan: x.section("inject").enabled,
    report=[ReportSection("inject", "Cross-task activation injection", 97, tables=[("inject", inject_table)],
                          not_run="no injection (eventsae evaluate inject; experiments.inject.enabled)")]))
