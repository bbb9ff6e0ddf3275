"""Gallery: paired baseline / zero-out replays of the features whose zero-out lowered SR most (for the report).

No trials in the database of its own: it reads the zero-out experiment's tables and trials, and replays two
rollouts per feature for their frames. The trial database keeps outcomes and end-effector paths, not images. For the
``n_features`` features whose zero-out lowered SR most (``zero_out_per_feature``),
this picks an episode key (task, seed, variation) on which the baseline succeeded and
the zero-out failed (else one where they differ, else the first key), replays both
rollouts with the same engine semantics as the trial worker (reset with the key, stop
at the first success or at ``max_steps``) and keeps ``n_frames`` evenly spaced frames
of each. Whether each replay reproduced the outcome stored in the database is
recorded (``*_matches_db``), not assumed.

Output, ``<sub-run>/experiments/gallery/``: ``gallery.json`` (one item per feature)
and ``item_<i>.npz`` (baseline_frames / intervention_frames uint8 [n_frames, H, W, 3],
baseline_steps / intervention_steps int [n_frames]).
"""

from __future__ import annotations

import contextlib
import io
import logging
from pathlib import Path
from typing import Any, cast

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from eventsae import rundir
from eventsae.experiments.registry import ExperimentSpec, ReportSection, register_experiment
from eventsae.experiments.run import TrialSetting
from eventsae.io import atomic_write_bytes, atomic_write_json
from eventsae.layout import GALLERY_FILE, PLAN_FILE, RunLayout
from eventsae.rundir import RunDirError

log = logging.getLogger(__name__)


class GalleryConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    n_features: int = Field(default=2, ge=0, description="strongest features shown (most negative zero-out ΔSR)")
    n_frames: int = Field(default=6, ge=2, description="frames kept per rollout, evenly spaced")


def gallery_dir(sub_run: Path) -> Path:
    return RunLayout(sub_run).gallery


def _pick_key(trials: pd.DataFrame, cond: str) -> tuple[tuple[str, int, int], str]:
    key = ["task", "seed", "variation"]
    base = trials[trials["condition"] == "baseline"].set_index(key)["success"]
    got = trials[trials["condition"] == cond].set_index(key)["success"].reindex(base.index)
    both = pd.DataFrame({"b": base.astype(bool), "c": got.astype("boolean")}).dropna()
    if both.empty:
        raise RunDirError(f"no trials of condition {cond} share a seed with the baseline")
    for mask, why in ((both["b"] & ~both["c"], "baseline succeeded, zero-out failed"),
                      (both["b"] != both["c"], "outcomes differ"), (both["b"] == both["b"], "same outcome")):
        sel = both[mask.astype(bool)]
        if len(sel):
            t, s, v = sel.index[0]  # pyright: ignore[reportGeneralTypeIssues]
            return (str(t), int(s), int(v)), why
    raise AssertionError("unreachable")


def _rollout(env, policy, intervention, site, seed: int, variation: int, max_steps: int | None, n_frames: int):
    """One episode on a 1-env batch -> (success, length, frames [n_frames], steps [n_frames])."""
    from eventsae.sites import patch

    obs = env.reset([variation], [seed])
    try:
        policy.reset(1, seeds=[seed])
    except TypeError:
        policy.reset(1)
    limit = min(max_steps, int(env.max_steps)) if max_steps else int(env.max_steps)  # a cap, as the engine's
    frames = [np.asarray(obs.image[0]).copy()]
    success = bool(np.asarray(obs.success)[0])
    ctx = patch(policy, site, intervention) if intervention is not None else contextlib.nullcontext()
    with ctx:
        for _ in range(limit):
            if success:
                break
            if intervention is not None:
                intervention.diagnostics.active_slots = {0}
            obs = env.step(np.asarray(policy.act(obs)))
            frames.append(np.asarray(obs.image[0]).copy())
            success = bool(np.asarray(obs.success)[0])
    length = len(frames) - 1
    idx = np.unique(np.linspace(0, length, n_frames).round().astype(int))
    return success, length, np.stack([frames[i] for i in idx]).astype(np.uint8), idx.astype(np.int64)


def build_gallery(sub_run: Path, engine, cfg: GalleryConfig, *, env_factory, policy_factory, sae_factory) -> Path:
    """Replay baseline and zero-out rollouts of the strongest features; returns the gallery folder."""
    from eventsae.experiments.engine.db import TrialDB, db_path
    from eventsae.experiments.engine.worker import condition_hook

    sub_run = Path(sub_run)
    out = gallery_dir(sub_run)
    zero_out = RunLayout(sub_run).experiment("zero_out")
    per_path = zero_out / "zero_out_per_feature.csv"
    plan_path = zero_out / PLAN_FILE
    if not per_path.exists() or not plan_path.exists():
        raise RunDirError(f"{per_path.parent}: no zero-out results to pick features from (run the zero-out experiment first)")
    per = pd.read_csv(per_path)
    layout = pd.DataFrame(rundir.read_json(plan_path)["layout"])
    per = per.merge(layout[["ranking", "rank", "feature", "condition"]], on=["ranking", "rank", "feature"], how="left")
    strongest = cast(pd.DataFrame, per[per["delta_sr"] < 0]).sort_values(["delta_sr", "rank"], kind="stable").drop_duplicates("feature")
    strongest = strongest.head(cfg.n_features)
    items = []
    with TrialDB.open(db_path(sub_run), engine) as db:
        trials = db.trials()
        conds = db.conditions()
    policy = policy_factory() if len(strongest) else None
    envs: dict[str, object] = {}
    row: Any  # a row namedtuple of strongest's columns
    try:
        for i, row in enumerate(strongest.itertuples(index=False)):
            cond = conds[row.condition]
            (task, seed, var), why = _pick_key(trials, row.condition)
            if task not in envs:
                envs[task] = env_factory(task, 1)
            env = envs[task]
            sae = sae_factory(cond.site)
            iv = condition_hook(cond, sae, policy)
            b_ok, b_len, b_frames, b_steps = _rollout(env, policy, None, None, seed, var, engine.max_steps, cfg.n_frames)
            c_ok, c_len, c_frames, c_steps = _rollout(env, policy, iv, cond.site, seed, var, engine.max_steps, cfg.n_frames)
            db_b = trials[(trials["condition"] == "baseline") & (trials["task"] == task) & (trials["seed"] == seed)
                          & (trials["variation"] == var)]["success"].iloc[0]  # pyright: ignore[reportAttributeAccessIssue]
            db_c = trials[(trials["condition"] == row.condition) & (trials["task"] == task) & (trials["seed"] == seed)
                          & (trials["variation"] == var)]["success"].iloc[0]  # pyright: ignore[reportAttributeAccessIssue]
            name = f"item_{i}.npz"
            bio = io.BytesIO()
            np.savez_compressed(bio, baseline_frames=b_frames, intervention_frames=c_frames, baseline_steps=b_steps,
                                intervention_steps=c_steps)
            atomic_write_bytes(out / name, bio.getvalue())
            items.append({"file": name, "feature": int(row.feature), "ranking": str(row.ranking), "rank": int(row.rank),
                          "delta_sr": float(row.delta_sr), "site": cond.site, "condition": row.condition, "task": task,
                          "seed": seed, "variation": var, "why": why, "baseline_success": b_ok, "baseline_length": b_len,
                          "intervention_success": c_ok, "intervention_length": c_len,
                          "baseline_matches_db": bool(db_b) == b_ok, "intervention_matches_db": bool(db_c) == c_ok})
            if not (items[-1]["baseline_matches_db"] and items[-1]["intervention_matches_db"]):
                log.warning("gallery: replay of %s on %s seed %d did not reproduce the database outcome", row.condition, task, seed)
    finally:
        for e in envs.values():
            close = getattr(e, "close", None)
            if close:
                close()
    note = "" if items else "no top-K feature lowered SR under zero-out"
    atomic_write_json(out / GALLERY_FILE, {"items": items, "note": note, "config": cfg.model_dump()})
    return out


__all__ = ["GalleryConfig", "build_gallery", "gallery_dir"]


class GallerySettings(BaseModel):
    """The study's ``experiments.gallery`` section."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    features: int = Field(default=2, ge=0, description="paired baseline / zero-out rollouts for the strongest features")
    frames: int = Field(default=6, ge=2)


def _config(ex) -> GalleryConfig:
    own = ex.x.section("gallery")
    return GalleryConfig(n_features=own.features, n_frames=own.frames)


def _study(ex) -> str:
    out = build_gallery(ex.sub, ex.engine, _config(ex), **ex.factories)
    g = rundir.read_json(out / GALLERY_FILE)
    return f"{len(g['items'])} paired rollouts" + (f" ({g['note']})" if g.get("note") else "")


def _cli(setting: TrialSetting, cfg: GalleryConfig) -> dict[str, pd.DataFrame]:
    out = build_gallery(setting.run, setting.engine, cfg, **setting.factories)
    return {"gallery": pd.DataFrame(rundir.read_json(out / GALLERY_FILE)["items"])}


SPEC = register_experiment(ExperimentSpec(
    name="gallery",
    title="Paired baseline / zero-out replays of the strongest features (reads the zero-out experiment).",
    Config=GalleryConfig, settings=GallerySettings, study_config=_config, study=_study, cli=_cli, table_titles={"gallery": "Paired rollouts (frames in the folder)"},
    enabled=lambda x, plan: x.section("zero_out").enabled and x.section("gallery").features > 0,
    report=[ReportSection("gallery", "Paired rollouts of the strongest features", 140,
                          figures=["eventsae.report.figures:paired_frames_figures"], explain="eventsae.report.figures:gallery_notes",
                          not_run="no paired rollouts (eventsae demo --stage experiments)")]))
