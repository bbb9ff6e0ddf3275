"""Cluster labels (phrase + phase): the offline kinematic labeller and the ``annotate`` stage.

Phases are the closed set of the paper (adapted from Robo2VLM): pre_grasp, immobilization,
contact, detach, post_grasp, transition.

Kinematic labeller (default, no network). Per keyframe event at step t, with a window of
w steps, the commanded gripper (positive closes), the end-effector speed and its distance
to the object:

1. the gripper starts closing within w steps of t                      -> immobilization
2. the gripper starts opening within w steps of t                      -> detach
3. the end effector is within ``contact_radius`` of the object at t
   (without object positions: the gripper is closed at t)              -> contact
4. before the first engagement (first close, else first contact) and
   approaching the object (distance falling by > approach_eps over the
   window; without object positions: moving)                           -> pre_grasp
5. after the last release (last open, else last contact)               -> post_grasp
6. otherwise (pauses, moves between phases)                            -> transition

With object positions, a gripper change counts (rules 1, 2, and the engagement times of
4, 5) only when the end effector is within ``contact_radius`` of the object inside the
window: several Meta-World experts keep the gripper closed from the first step without
grasping anything (reach, button press), and a closed gripper far from the object is
no grasp.

A cluster takes the majority phase of its events (ties: the order above); its phrase
combines a phase description with the task instruction. A contact cluster reads
"carrying the grasped object" when most of its events hold the object (gripper closed,
in contact, object lifted by more than ``lift_eps`` above its start), else "pushing
against the object".

``run_annotate`` writes ``<run>/events/labels.json`` = {cluster: {"phrase", "phase",
"source"}} (``source`` is "kinematic" or "vlm:<model>"), the same under
``labels_<backend>.json``, and ``labels_failures.json`` listing the clusters that got
no label and why. A stage with failures is not marked complete, so a re-run retries
them (valid VLM replies come from the cache).
"""

from __future__ import annotations

import logging
import os
import re
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, cast

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from eventsae.events.vlm import PHASES
from eventsae.layout import RunLayout

if TYPE_CHECKING:
    from eventsae.rollouts import Rollouts

log = logging.getLogger(__name__)

PHASE_TEXT = {
    "pre_grasp": "approaching the object",
    "immobilization": "closing the gripper on the object",
    "contact": "moving the object in contact",
    "detach": "releasing the object",
    "post_grasp": "retreating after the interaction",
    "transition": "moving between phases",
}


class KinematicConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    window: int = Field(default=5, ge=0, description="steps around the keyframe that count as 'at' the event")
    contact_radius: float = Field(default=0.05, ge=0, description="end effector within this of the object: contact (m)")
    approach_eps: float = Field(default=0.005, ge=0, description="distance drop over the window that counts as approaching (m)")
    min_speed: float = Field(default=1e-4, ge=0, description="speed (m/step) below which the arm counts as still")
    lift_eps: float = Field(default=0.01, ge=0, description="object height above its start that counts as lifted (m)")


class VLMConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    base_url: str = "http://127.0.0.1:8000/v1"
    model: str = ""
    api_key: str | None = Field(default=None, exclude=True, description="prefer api_key_env; never written to config.json")
    api_key_env: str | None = "OPENAI_API_KEY"
    n_clips: int = Field(default=4, ge=1, description="exemplar sequences per cluster, from distinct episodes")
    image_scale: int = Field(default=2, ge=1)
    timeout_s: float = Field(default=60.0, gt=0)
    max_attempts: int = Field(default=3, ge=1)
    backoff_s: float = Field(default=1.0, ge=0)
    max_backoff_s: float = Field(default=30.0, ge=0)
    temperature: float = 0.0
    max_tokens: int = Field(default=200, ge=1)


class AnnotateConfig(BaseModel):
    """Config of the ``annotate`` stage."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    backend: Literal["kinematic", "vlm"] = "kinematic"
    only_recurring: bool = Field(default=False, description="label only recurring clusters")
    kinematic: KinematicConfig = Field(default_factory=KinematicConfig)
    vlm: VLMConfig = Field(default_factory=VLMConfig)


# --------------------------------------------------------------------------- kinematic labeller


def event_phases(ep: pd.DataFrame, times: np.ndarray, cfg: KinematicConfig) -> list[str]:
    """Phase of each keyframe time in one episode's step table (sorted by t)."""
    from eventsae.events.keyframes import gripper_changes, gripper_closed

    T = len(ep)
    g = ep["gripper_action"].to_numpy(dtype=np.float64)
    closed = gripper_closed(g)  # the same reading of the command as the keyframes' gripper changes
    changes = gripper_changes(g)
    closes = changes[closed[changes]]
    opens = changes[~closed[changes]]
    ee = ep[["ee_x", "ee_y", "ee_z"]].to_numpy(dtype=np.float64)
    speed = np.linalg.norm(np.diff(ee, axis=0, prepend=ee[:1]), axis=1)
    obj = _object_positions(ep)
    have_obj = obj is not None
    dist = np.linalg.norm(ee - obj, axis=1) if have_obj else None
    w = cfg.window
    if have_obj:
        near = cast(np.ndarray, dist) <= cfg.contact_radius  # have_obj: dist is set

        def near_window(t: int) -> bool:
            return bool(near[max(0, t - w) : t + w + 1].any())

        closes = np.array([c for c in closes if near_window(int(c))], dtype=np.int64)
        opens = np.array([o for o in opens if near_window(int(o))], dtype=np.int64)
        contact = near
    else:
        contact = closed
    engaged = np.flatnonzero(contact)
    first_engage = int(closes[0]) if closes.size else (int(engaged[0]) if engaged.size else T)
    last_release = int(opens[-1]) if opens.size else (int(engaged[-1]) if engaged.size else -1)
    out = []
    for t in np.asarray(times, dtype=np.int64).tolist():
        a, b = max(0, t - w), min(T - 1, t + w)
        if closes.size and np.any(np.abs(closes - t) <= w):
            out.append("immobilization")
        elif opens.size and np.any(np.abs(opens - t) <= w):
            out.append("detach")
        elif contact[t]:
            out.append("contact")
        elif t < first_engage and (
            (cast(np.ndarray, dist)[a] - cast(np.ndarray, dist)[b] > cfg.approach_eps) if have_obj
            else (speed[a : b + 1].max() > cfg.min_speed)
        ):
            out.append("pre_grasp")
        elif t > last_release >= 0:
            out.append("post_grasp")
        else:
            out.append("transition")
    return out


def _object_positions(ep: pd.DataFrame) -> np.ndarray | None:
    """Object positions [T, 3] of a step table, or None when it has none (or not finite)."""
    if not all(c in ep for c in ("obj_x", "obj_y", "obj_z")):
        return None
    obj = ep[["obj_x", "obj_y", "obj_z"]].to_numpy(dtype=np.float64)
    return obj if np.isfinite(obj).all() else None


def event_holding(ep: pd.DataFrame, times: np.ndarray, cfg: KinematicConfig) -> np.ndarray:
    """Whether the gripper holds the object at each time: closed, in contact and the object lifted
    (without object positions: closed) -> bool [len(times)]."""
    from eventsae.events.keyframes import gripper_closed

    t = np.asarray(times, dtype=np.int64)
    closed = gripper_closed(ep["gripper_action"].to_numpy(dtype=np.float64))[t]
    obj = _object_positions(ep)
    if obj is None:
        return closed
    ee = ep[["ee_x", "ee_y", "ee_z"]].to_numpy(dtype=np.float64)
    near = np.linalg.norm(ee[t] - obj[t], axis=1) <= cfg.contact_radius
    lifted = obj[t, 2] - obj[0, 2] > cfg.lift_eps
    return closed & near & lifted


def _phrase(phase: str, instruction: str, holding: bool) -> str:
    text = PHASE_TEXT[phase]
    if phase == "contact":
        text = "carrying the grasped object" if holding else "pushing against the object"
    return f"{text} ({instruction})" if instruction else text


def kinematic_labels(events: pd.DataFrame, steps: pd.DataFrame, cfg: KinematicConfig) -> tuple[dict[str, dict[str, Any]], pd.DataFrame]:
    """Labels of every cluster in ``events`` (needs episode, t, cluster, instruction) from the
    per-step table; returns (labels, events with a ``phase`` column)."""
    events = events.copy()
    events["phase"] = ""
    by_ep = {e: g.sort_values("t") for e, g in steps.groupby("episode")}
    for e, idx in events.groupby("episode").indices.items():
        if e not in by_ep:
            raise ValueError(f"episode {e}: no step table for its keyframes")
        events.loc[events.index[idx], "phase"] = event_phases(by_ep[e], events["t"].to_numpy()[idx], cfg)
    holding = np.zeros(len(events), dtype=bool)
    for e, idx in events.groupby("episode").indices.items():
        holding[idx] = event_holding(by_ep[e], events["t"].to_numpy()[idx], cfg)
    events["holding"] = holding
    labels = {}
    for cid, g in events.groupby("cluster", sort=True):
        votes = Counter(g["phase"])
        phase = max(PHASES, key=lambda p: (votes.get(p, 0), -PHASES.index(p)))
        instr = str(g["instruction"].mode().iloc[0]) if "instruction" in g else ""
        labels[cid] = {"phrase": _phrase(phase, instr, bool(g["holding"].mean() > 0.5)), "phase": phase,
                       "source": "kinematic", "votes": {p: int(votes[p]) for p in PHASES if votes.get(p)}}
    return labels, events.drop(columns=["holding"])


# --------------------------------------------------------------------------- the stage


def _exemplars(events: pd.DataFrame, desc: np.ndarray | None, n: int) -> pd.DataFrame:
    """Up to n events of one cluster from distinct episodes, nearest to the cluster's mean descriptor first."""
    if desc is not None:
        c = desc.mean(axis=0)
        order = np.argsort(-(desc @ c), kind="stable")
    else:
        order = np.lexsort((events["t"].to_numpy(), events["episode"].to_numpy()))
    picked, seen = [], set()
    for i in order:
        e = int(events["episode"].iloc[i])
        if e not in seen:
            seen.add(e)
            picked.append(i)
        if len(picked) == n:
            break
    return events.iloc[picked]


def annotate_tag(config: AnnotateConfig) -> str:
    """The labeller's name in file names: ``kinematic`` or ``vlm_<model>``."""
    if config.backend == "kinematic":
        return "kinematic"
    return "vlm_" + re.sub(r"[^A-Za-z0-9._-]+", "_", config.vlm.model)


def annotate_stage_dir(run_dir: Path, config: AnnotateConfig) -> Path:
    """The annotate stage's bookkeeping folder for this labeller."""
    return RunLayout(run_dir).events_stage(f"annotate_{annotate_tag(config)}")


def run_annotate(run_dir: Path, config: AnnotateConfig | None = None) -> dict[str, Any]:
    """The ``annotate`` stage: a phrase and phase per event cluster -> labels.json."""
    from eventsae.io import atomic_write_json
    from eventsae.rollouts import Rollouts
    from eventsae.rundir import RunDirError, is_complete, mark_complete, prepare_stage, read_json, read_marker

    config = config or AnnotateConfig()
    run_dir = Path(run_dir)
    lay = RunLayout(run_dir)
    cpath = lay.clusters
    if not cpath.exists():
        raise RunDirError(f"{cpath} does not exist; run `eventsae events --run {run_dir}` first")
    if config.backend == "vlm" and not config.vlm.model:
        raise ValueError("the vlm backend needs a model name (--model)")
    tag = annotate_tag(config)
    sdir = annotate_stage_dir(run_dir, config)
    cfg_dump = config.model_dump()
    if config.backend == "kinematic":
        cfg_dump.pop("vlm")
    else:
        cfg_dump.pop("kinematic")
    prepare_stage(sdir, cfg_dump, ignore_keys=())
    own = lay.labels_of(tag)
    if is_complete(sdir) and own.exists():
        log.info("annotate: %s is complete, skipping", sdir)
        atomic_write_json(lay.labels, read_json(own))
        return read_marker(sdir)
    events = pd.read_parquet(cpath)
    table = pd.read_parquet(lay.cluster_table)
    if config.only_recurring:
        keep = set(table.loc[table["recurring"], "cluster"])
        events = cast(pd.DataFrame, events[events["cluster"].isin(keep)])  # pyright: ignore[reportArgumentType] (isin takes a set)
        table = cast(pd.DataFrame, table[table["recurring"]])
    rollouts = Rollouts.open(run_dir)
    labels: dict[str, dict[str, Any]] = {}
    failures: dict[str, dict[str, Any]] = {}
    if config.backend == "kinematic":
        steps = rollouts.steps(sorted(events["episode"].unique().tolist()))
        labels, _ = kinematic_labels(events, steps, config.kinematic)
    else:
        labels, failures = _vlm_labels(lay, config.vlm, table, rollouts)
    atomic_write_json(own, labels)
    atomic_write_json(lay.labels_failures, failures)
    if not failures:  # labels.json (what rank and the report read) changes only when every cluster got a label
        atomic_write_json(lay.labels, labels)
    summary = {"backend": config.backend, "source": "kinematic" if config.backend == "kinematic" else f"vlm:{config.vlm.model}",
               "clusters": int(len(table)), "labelled": len(labels), "failed": sorted(failures)}
    if failures:
        log.warning("annotate: %d of %d clusters got no label; see %s (re-run to retry); %s is left as it was",
                    len(failures), len(table), lay.labels_failures, lay.labels)
    else:
        mark_complete(sdir, summary)
    return summary


def _vlm_labels(lay: RunLayout, vc: VLMConfig, table: pd.DataFrame,
                rollouts: Rollouts) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """(labels, failures) of the clusters of ``table``, each from a VLM shown strips of its exemplars; once the
    endpoint is found unreachable, the clusters left are failures, not attempted."""
    from rich.progress import track

    from eventsae.events.vlm import ChatClient, build_messages, build_prompt, request_label

    labels: dict[str, dict[str, Any]] = {}
    failures: dict[str, dict[str, Any]] = {}
    api_key = vc.api_key or (os.environ.get(vc.api_key_env) if vc.api_key_env else None)
    desc_path = lay.descriptors
    all_desc = np.load(desc_path) if desc_path.exists() else None
    full_events = pd.read_parquet(lay.clusters)
    client = ChatClient(vc.base_url, vc.model, api_key=api_key, timeout_s=vc.timeout_s, temperature=vc.temperature,
                        max_tokens=vc.max_tokens)
    cache_dir = lay.events / "vlm_cache"
    down: str | None = None
    frames_cache: dict[int, np.ndarray] = {}
    row: Any  # a row namedtuple of the cluster table
    try:
        for row in track(list(table.itertuples(index=False)), description="VLM cluster labels", transient=True):
            cid = row.cluster
            if down is not None:
                failures[cid] = {"error": f"not attempted: {down}", "attempts": 0}
                continue
            m = (full_events["cluster"] == cid).to_numpy()
            sub = cast(pd.DataFrame, full_events[m])
            ex = _exemplars(sub, all_desc[m] if all_desc is not None and len(all_desc) == len(full_events) else None, vc.n_clips)
            clips = _exemplar_clips(ex, rollouts, frames_cache, vc.image_scale)
            instr = str(sub["instruction"].mode().iloc[0])
            prompt = build_prompt(instr, cid, float(row.coverage), len(clips), len(clips[0]))
            res = request_label(client, build_messages(prompt, clips), max_attempts=vc.max_attempts,
                                backoff_s=vc.backoff_s, max_backoff_s=vc.max_backoff_s, cache_dir=cache_dir)
            if res.label is not None:
                labels[cid] = {**res.label, "source": f"vlm:{vc.model}"}
            else:
                failures[cid] = {"error": res.errors[-1] if res.errors else "no reply", "attempts": res.attempts,
                                 "errors": res.errors}
                log.warning("annotate: cluster %s got no label: %s", cid, failures[cid]["error"])
                if res.connection_only:
                    down = f"endpoint {vc.base_url} unreachable ({failures[cid]['error']})"
    finally:
        client.close()
    return labels, failures


def _exemplar_clips(ex: pd.DataFrame, rollouts: Rollouts, frames_cache: dict[int, np.ndarray],
                    scale: int) -> list[list[np.ndarray]]:
    """The upscaled strip frames of each exemplar keyframe (frames read once per episode, kept in frames_cache)."""
    from eventsae.events.bundles import strip_indices, upscale

    clips = []
    r: Any  # a row namedtuple of ex
    for r in ex.itertuples(index=False):
        if r.episode not in frames_cache:
            frames_cache[r.episode] = rollouts.frames(int(r.episode))
        fr = frames_cache[r.episode]
        clips.append(list(upscale(fr[strip_indices(r.t, len(fr))], scale)))
    return clips
