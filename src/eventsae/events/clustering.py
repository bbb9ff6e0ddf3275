"""Keyframe descriptors and task-local event clusters (paper Sec. 3.3, App. B).

Descriptor of a keyframe: the visual embedding of its strip (v), the robot state (s: end-
effector position and gripper opening) and the temporal progress p = t / T, each
l2-normalised, weighted (lambda_v, lambda_s, lambda_p) = (1.0, 0.5, 0.4), concatenated and
l2-normalised. Two choices the paper leaves open are configurable:

* ``state_transform="standardize"`` (default) z-scores each state column within the task
  and appends a constant 1 before normalising, so that the cosine between two states falls
  with their distance and is defined at the task mean; ``"raw"`` normalises the raw
  vector (then only its direction from the world origin counts).
* ``progress_encoding="angle"`` (default) maps p to (cos(pi p / 2), sin(pi p / 2)), a unit
  vector whose cosine with another falls with |p - p'|; ``"raw"`` l2-normalises the
  scalar, which makes it the constant 1 (kept for fidelity to the letter of the paper).

Clusters: agglomerative clustering within each task (average linkage, cosine distance,
cut at 0.18: merges stop at the first linkage distance above the threshold). A cluster is
recurring when it covers at least 50% of the task's episodes.
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

log = logging.getLogger(__name__)


class DescriptorConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    weight_visual: float = Field(default=1.0, ge=0)
    weight_state: float = Field(default=0.5, ge=0)
    weight_progress: float = Field(default=0.4, ge=0)
    strip_pooling: Literal["concat", "mean"] = Field(default="concat", description="concat keeps the strip's frame order")
    state_columns: list[str] = Field(default_factory=lambda: ["ee_x", "ee_y", "ee_z", "gripper"])
    state_transform: Literal["standardize", "raw"] = "standardize"
    progress_encoding: Literal["angle", "raw"] = "angle"


class ClusterConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    distance_threshold: float = Field(default=0.18, gt=0, description="cosine distance at which the dendrogram is cut")
    linkage: Literal["average", "complete", "single"] = "average"
    coverage_threshold: float = Field(default=0.5, ge=0, le=1, description="recurring: fraction of the task's episodes covered")


def l2_normalize(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """Rows scaled to unit norm; all-zero rows stay zero."""
    x = np.asarray(x, dtype=np.float64)
    n = np.linalg.norm(x, axis=axis, keepdims=True)
    return np.divide(x, n, out=np.zeros_like(x), where=n > 0)


def strip_vectors(frame_emb: np.ndarray, pooling: str = "concat") -> np.ndarray:
    """Per-frame embeddings of each strip [N, F, dim] -> strip vectors [N, F*dim or dim] (unit rows)."""
    e = l2_normalize(frame_emb)
    if pooling == "concat":
        return l2_normalize(e.reshape(len(e), -1))
    return l2_normalize(e.mean(axis=1))


def state_vectors(states: np.ndarray, tasks: np.ndarray, transform: str = "standardize") -> np.ndarray:
    """Robot states [N, S] -> unit rows (standardised within each task, see the module doc)."""
    states = np.asarray(states, dtype=np.float64)
    if transform == "raw":
        return l2_normalize(states)
    out = np.empty((len(states), states.shape[1] + 1))
    for task in np.unique(tasks):
        m = tasks == task
        x = states[m]
        sd = x.std(axis=0)
        z = np.divide(x - x.mean(axis=0), sd, out=np.zeros_like(x), where=sd > 1e-12)
        out[m, :-1] = z
    out[:, -1] = 1.0
    return l2_normalize(out)


def progress_vectors(progress: np.ndarray, encoding: str = "angle") -> np.ndarray:
    """Temporal progress [N] in [0, 1] -> unit rows [N, 2] (angle) or [N, 1] (raw)."""
    p = np.asarray(progress, dtype=np.float64)
    if encoding == "raw":
        return l2_normalize(p[:, None])
    a = 0.5 * np.pi * np.clip(p, 0.0, 1.0)
    return np.stack([np.cos(a), np.sin(a)], axis=1)


def descriptors(visual: np.ndarray, state: np.ndarray, progress: np.ndarray, cfg: DescriptorConfig) -> np.ndarray:
    """Weighted concatenation of unit components, l2-normalised -> [N, dv + ds + dp]."""
    parts = [cfg.weight_visual * l2_normalize(visual), cfg.weight_state * l2_normalize(state),
             cfg.weight_progress * l2_normalize(progress)]
    return l2_normalize(np.concatenate(parts, axis=1))


def cluster_labels(desc: np.ndarray, threshold: float, linkage: str = "average") -> np.ndarray:
    """Agglomerative clustering of unit rows at a cosine-distance threshold -> labels [N] (0-based)."""
    from scipy.cluster.hierarchy import fcluster
    from scipy.cluster.hierarchy import linkage as scipy_linkage
    from scipy.spatial.distance import pdist

    n = len(desc)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if n == 1:
        return np.zeros(1, dtype=np.int64)
    dist = np.clip(pdist(desc, metric="cosine"), 0.0, 2.0)
    Z = scipy_linkage(dist, method=linkage)
    return fcluster(Z, t=threshold, criterion="distance").astype(np.int64) - 1


def cluster_events(events: pd.DataFrame, desc: np.ndarray, cfg: ClusterConfig, *,
                   episodes_per_task: dict[str, int] | None = None) -> tuple[pd.DataFrame, pd.DataFrame, list[str]]:
    """Task-local clusters of keyframe events.

    events: one row per keyframe with at least task, episode, t, progress (row order matches
    ``desc`` [N, d]). ``episodes_per_task``: each task's rollouts, the denominator of a cluster's
    coverage (default: the episodes with an event; give it when some rollouts have none, e.g.
    once the episodes' last steps are left out). Returns (events with ``cluster`` (global id
    "<task>/cNN", numbered by mean progress within the task) and ``recurring``; the cluster
    table (cluster, task, n_events, n_episodes, coverage, recurring, mean_progress, mean
    ee_x/y/z); warnings).
    """
    if len(events) != len(desc):
        raise ValueError(f"{len(events)} events but {len(desc)} descriptors")
    events = events.reset_index(drop=True).copy()
    cluster = np.empty(len(events), dtype=object)
    rows, warnings = [], []
    for task, idx in events.groupby("task", sort=True).indices.items():
        sub = events.iloc[idx]
        labels = cluster_labels(desc[idx], cfg.distance_threshold, cfg.linkage)
        n_eps = sub["episode"].nunique()
        if episodes_per_task is not None:
            if str(task) not in episodes_per_task:
                raise ValueError(f"episodes_per_task has no count for task {task!r}")
            if episodes_per_task[str(task)] < n_eps:
                raise ValueError(f"task {task!r}: {n_eps} episodes have events but episodes_per_task says "
                                 f"{episodes_per_task[str(task)]}")
            n_eps = episodes_per_task[str(task)]
        if n_eps == 1:
            warnings.append(f"task {task!r} has a single episode: every cluster trivially covers 100% of its episodes")
        k = int(labels.max()) + 1 if labels.size else 0
        order = sorted(range(k), key=lambda c: (sub["progress"].to_numpy()[labels == c].mean(), int(np.flatnonzero(labels == c)[0])))
        width = max(2, len(str(k - 1)))
        names = {c: f"{task}/c{r:0{width}d}" for r, c in enumerate(order)}
        cluster[idx] = [names[c] for c in labels]
        n_rec = 0
        for c in order:
            m = labels == c
            cov = sub["episode"].to_numpy()[m]
            coverage = len(np.unique(cov)) / n_eps
            rec = coverage >= cfg.coverage_threshold
            n_rec += rec
            row = {"cluster": names[c], "task": task, "n_events": int(m.sum()), "n_episodes": int(len(np.unique(cov))),
                   "coverage": float(coverage), "recurring": bool(rec), "mean_progress": float(sub["progress"].to_numpy()[m].mean())}
            for col in ("ee_x", "ee_y", "ee_z", "gripper"):
                if col in sub:
                    row[f"mean_{col}"] = float(sub[col].to_numpy()[m].mean())
            rows.append(row)
        if n_rec == 0:
            warnings.append(f"task {task!r}: none of its {k} clusters recurs in >= {cfg.coverage_threshold:.0%} of its {n_eps} episodes")
    events["cluster"] = cluster.astype(str)
    table = pd.DataFrame(rows)
    rec = dict(zip(table["cluster"], table["recurring"])) if len(table) else {}
    events["recurring"] = events["cluster"].map(rec).astype(bool)  # pyright: ignore[reportArgumentType]
    for w in warnings:
        log.warning("events: %s", w)
    return events, table, warnings
