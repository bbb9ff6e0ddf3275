"""Phase-aware event-aligned ranking: the event-aligned score restricted to the clusters of one phase.

The suite-level R_event(f) = mean_r A[r, f] averages over every retained cluster, so a feature that responds
strongly at the events of one phase only (the approach to a grasp, say) is diluted by the clusters of every other
phase and ranks below features that respond a little at many events. Per phase p of the labeller's closed set
(:data:`eventsae.events.vlm.PHASES`) that has retained clusters R_p::

    R_event^p(f) = mean_{r in R_p} A[r, f]                 (alive features; NaN for the others)

and its top-K, with the share of it (% of K) that the suite-level event-aligned and task-mean top-K hold. A cluster's
phase is its label's (``<run>/events/labels.json``, the ``phase`` column of ``clusters.parquet``). Computed from the
score matrix A the rank stage already has; no second pass over the codes. A phase name outside the labeller's set
(a hand-written ``labels.json``) is ranked as a phase of its own, after the labeller's.

Outputs (``<run>/rankings/<site>/``, written by :func:`write_phase_rankings`; verified with the stage's other
outputs): ``phase_rankings.json`` = {k, order (the ranked phases), phases: {p: {n_clusters, clusters [{task, cluster}], top_k, scores (R_event^p
of the top-K), overlap {event_aligned, task_mean} (% of K)}}, unlabelled [{task, cluster}], skipped (a reason, or
null)} and ``phase_scores.parquet`` (feature, alive, R_event, one column ``R_event_<phase>`` per ranked phase).

Clusters without a phase (the annotate stage was not run, or labelled other clusters): :func:`phase_event_scores`
raises unless told to skip them; the rank stage skips them and lists them under ``unlabelled``, and when no
cluster has a phase it writes ``skipped`` with the reason and no phase (the report shows the reason).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from eventsae.events.vlm import PHASES
from eventsae.io import atomic_write_json, atomic_write_parquet
from eventsae.layout import PHASE_RANKINGS_FILE, PHASE_SCORES_FILE
from eventsae.ranking.stability import top_k

log = logging.getLogger(__name__)

PHASE_OUTPUTS = (PHASE_RANKINGS_FILE, PHASE_SCORES_FILE)
SUITE_RANKINGS = ("event_aligned", "task_mean")  # the suite-level top-K each phase's top-K is compared with
NO_LABELS = "no retained cluster has a phase label: run `eventsae annotate --run RUN`, then rank again"


class PhaseLabelError(ValueError):
    """A retained cluster has no phase label."""


def phase_order(phases) -> list[str]:
    """The distinct non-empty phases of ``phases``: the labeller's (:data:`PHASES`) in its order, then any other
    name a hand-written ``labels.json`` uses, sorted."""
    present = {str(p) for p in phases if p}
    return [p for p in PHASES if p in present] + sorted(present - set(PHASES))


def phase_event_scores(A: np.ndarray, phases: Sequence[str], alive: np.ndarray, *,
                       skip_unlabelled: bool = False) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray]:
    """R_event^p of every phase with clusters.

    ``A`` [R, m] event-aligned cluster scores, ``phases`` [R] each cluster's phase ("" / None: none), ``alive`` [m].
    Returns ({phase: R_event^p [m] float64, NaN where not alive}, {phase: its cluster rows [n_p] int}, the rows
    without a phase [n_u] int), phases in :func:`phase_order`. A cluster without a phase raises
    :class:`PhaseLabelError` unless ``skip_unlabelled`` (then it is left out and returned).
    """
    A = np.asarray(A)
    ph = np.array(["" if p is None or (isinstance(p, float) and np.isnan(p)) else str(p) for p in phases], dtype=object)
    if A.ndim != 2 or ph.shape != (A.shape[0],) or np.shape(alive) != (A.shape[1],):
        raise ValueError(f"A must be [R, m] with phases [R] and alive [m], got {A.shape}, {ph.shape}, {np.shape(alive)}")
    unlabelled = np.flatnonzero(ph == "")
    if unlabelled.size and not skip_unlabelled:
        raise PhaseLabelError(f"{unlabelled.size} of {ph.size} retained clusters have no phase label (rows "
                              f"{unlabelled[:10].tolist()}): {NO_LABELS}")
    dead = ~np.asarray(alive, dtype=bool)
    scores, rows = {}, {}
    for p in phase_order(ph):
        r = np.flatnonzero(ph == p)
        if r.size:
            s = A[r].astype(np.float64).mean(axis=0)
            s[dead] = np.nan
            scores[p], rows[p] = s, r
    return scores, rows, unlabelled


def phase_rankings(A: np.ndarray, alive: np.ndarray, clusters: pd.DataFrame, suite: dict[str, list[int]], k: int,
                   *, skip_unlabelled: bool = True) -> tuple[dict[str, Any], pd.DataFrame]:
    """(``phase_rankings.json``'s document, ``phase_scores.parquet``'s frame) of one site.

    ``A`` [R, m], ``alive`` [m]; ``clusters`` the R rows of A (task, cluster, phase); ``suite`` the suite-level
    rankings' top-K (``make_rankings``); ``k`` the top-K size.
    """
    phases = clusters["phase"].tolist() if "phase" in clusters.columns else [""] * len(clusters)
    scores, rows, unlabelled = phase_event_scores(A, phases, alive, skip_unlabelled=skip_unlabelled)
    R_event = A.astype(np.float64).mean(axis=0)
    table = pd.DataFrame({"feature": np.arange(A.shape[1]), "alive": np.asarray(alive, bool), "R_event": R_event})
    keys = clusters[["task", "cluster"]].astype(str)

    def named(r: np.ndarray) -> list[dict[str, str]]:
        return [{"task": t, "cluster": c} for t, c in keys.iloc[r].itertuples(index=False)]

    doc: dict[str, Any] = {"k": k, "phases": {}, "order": list(scores), "unlabelled": named(unlabelled),
                           "skipped": NO_LABELS if not scores else None}
    for p, s in scores.items():
        top = top_k(np.nan_to_num(s, nan=-np.inf), alive, k)
        doc["phases"][p] = {
            "n_clusters": int(rows[p].size), "clusters": named(rows[p]), "top_k": top,
            "scores": [float(s[f]) for f in top],
            "overlap": {n: 100.0 * len(set(top) & set(suite[n][:k])) / k for n in SUITE_RANKINGS if n in suite}}
        table[f"R_event_{p}"] = s
    return doc, table


def write_phase_rankings(out: Path, A: np.ndarray, alive: np.ndarray, clusters: pd.DataFrame,
                         suite: dict[str, list[int]], k: int) -> dict[str, Any]:
    """Write :data:`PHASE_OUTPUTS` into the rankings folder ``out``; returns the JSON document."""
    doc, table = phase_rankings(A, alive, clusters, suite, k)
    if doc["skipped"]:
        log.warning("phase-aware rankings of %s skipped: %s", out, doc["skipped"])
    elif doc["unlabelled"]:
        log.warning("phase-aware rankings of %s leave out %d clusters without a phase label", out, len(doc["unlabelled"]))
    atomic_write_json(out / PHASE_RANKINGS_FILE, doc)
    atomic_write_parquet(out / PHASE_SCORES_FILE, table)
    return doc


def phase_summary(doc: dict[str, Any]) -> pd.DataFrame:
    """One row per ranked phase of a ``phase_rankings.json`` document: phase, n_clusters, top_k ("f3, f17, ..."),
    top_score, overlap_<suite ranking> (% of K), note; a skipped document gives one row with the reason as note."""
    rows = []
    n_unlab = len(doc.get("unlabelled") or [])
    note = f"{n_unlab} clusters without a phase left out" if n_unlab else ""
    phases = doc.get("phases") or {}
    for p in doc.get("order") or phase_order(phases):
        d = phases[p]
        rows.append({"phase": p, "n_clusters": d["n_clusters"], "top_k": ", ".join(f"f{f}" for f in d["top_k"]),
                     "top_score": d["scores"][0] if d["scores"] else float("nan"),
                     **{f"overlap_{n}": d["overlap"].get(n, float("nan")) for n in SUITE_RANKINGS}, "note": note})
    if not rows:
        rows.append({"phase": "—", "n_clusters": 0, "top_k": "", "top_score": float("nan"),
                     **{f"overlap_{n}": float("nan") for n in SUITE_RANKINGS},
                     "note": doc.get("skipped") or "no phase ranked"})
    return pd.DataFrame(rows)


__all__ = ["PHASE_OUTPUTS", "SUITE_RANKINGS", "NO_LABELS", "PhaseLabelError", "phase_order", "phase_event_scores", "phase_rankings",
           "write_phase_rankings", "phase_summary"]
