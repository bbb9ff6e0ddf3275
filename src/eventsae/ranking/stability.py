"""Split-half stability of the rankings: does a ranking pick the same top-K from two halves of the episodes?

For each of ``n_splits`` splits, every task's episodes are shuffled (seeded) and halved; each ranking's top-K is
recomputed on each half alone and the split's agreement is |top-K(half 1) ∩ top-K(half 2)| / K. The table gives
the mean and SD over splits per ranking. A ranking whose top-K changes from one half of the rollouts to the
other picks features that the recordings, not the policy, decide; its zero-out ΔSR then says little.

The half scores are exact re-averages, not re-runs: the scoring pass keeps every (cluster, episode) group's
best-template score and window mean (:func:`eventsae.ranking.scoring.score_features` with ``keep_groups``), so
for a subset H of episodes

    A_H[r, f] = mean over the episodes e in H of cluster r of group_best[(r, e), f]
    R_event_H = mean over the clusters r with an episode in H of A_H[r, f]
    R_window_H = sum_r n_r^H B_H[r, f] / sum_r n_r^H        (n_r^H: the events of r in H)
    R_task_H = (sum of the codes over H's steps) / (H's steps)

which the tests check against the Appendix D formulas applied to the half's events alone. Every informed ranking
of :mod:`eventsae.ranking` has a row: its score function is applied to each half's scores (whose ``rate`` is the
full recording's). Random-alive (an uninformed draw) is not a function of the data and has no row. The action-space
attribution (a mean over sampled recorded rows) is re-averaged over the rows of each half's episodes; in a run without
an attribution its row says so (``note``) with no agreement.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from eventsae.ranking import INFORMED_RANKINGS, ranking_defs

if TYPE_CHECKING:
    from eventsae.ranking.scoring import PreparedEvents, Scores


def top_k(scores: np.ndarray, alive: np.ndarray, k: int) -> list[int]:
    """Indices of the k highest-scoring alive features (ties: lower index first)."""
    cand = np.flatnonzero(alive)
    if cand.size < k:
        raise ValueError(f"only {cand.size} alive features, cannot pick top {k}")
    order = np.lexsort((cand, -np.asarray(scores, dtype=np.float64)[cand]))
    return [int(f) for f in cand[order[:k]]]


STABLE_RANKINGS = INFORMED_RANKINGS  # the rankings with a stability row (a live view of the informed rankings)


def half_scores(scores: Scores, prep: PreparedEvents, episode_sum: np.ndarray, episode_len: np.ndarray,
                episodes: np.ndarray, half: np.ndarray) -> dict[str, np.ndarray | None]:
    """Each informed ranking's score [m] of the episodes in ``half`` (bool [E] over ``episodes`` [E]; None for an
    optional ranking whose input the scores lack): its score
    function applied to the half's A, B, R_event, R_window and R_task.

    ``episode_sum`` [E, m]: each episode's summed codes; ``episode_len`` [E] its steps.
    """
    if scores.group_best is None or scores.group_mean is None:
        raise ValueError("the scores were computed without keep_groups=True; no per-group scores to re-average")
    groups = prep.table.groupby("g", sort=True).agg(episode=("episode", "first"), n=("t", "size"))
    g_episode = groups["episode"].to_numpy()
    g_events = groups["n"].to_numpy().astype(np.float64)
    in_half = np.isin(g_episode, episodes[half])  # [G]
    R = len(prep.clusters)
    r_of = prep.group_cluster
    eps_r = np.bincount(r_of[in_half], minlength=R).astype(np.float64)  # episodes of each cluster in the half
    n_r = np.bincount(r_of[in_half], weights=g_events[in_half], minlength=R)
    present = eps_r > 0
    A = np.zeros((R, scores.group_best.shape[1]))
    B = np.zeros_like(A)
    np.add.at(A, r_of[in_half], scores.group_best[in_half].astype(np.float64))
    np.add.at(B, r_of[in_half], scores.group_mean[in_half].astype(np.float64))
    A[present] /= eps_r[present, None]
    B[present] /= eps_r[present, None]
    r_event = A[present].mean(axis=0) if present.any() else np.zeros(A.shape[1])
    r_window = (n_r[:, None] * B).sum(axis=0) / n_r.sum() if n_r.sum() > 0 else np.zeros(A.shape[1])
    r_task = episode_sum[half].sum(axis=0) / max(int(episode_len[half].sum()), 1)
    attribution = None if scores.attribution is None else scores.attribution.of_episodes(episodes[half])
    half_s = dataclasses.replace(scores, A=A, B=B, R_event=r_event, R_window=r_window, R_task=r_task, group_best=None,
                                 group_mean=None, attribution=attribution)
    return {d.name: d.score(half_s) for d in ranking_defs() if d.score is not None}


def split_halves(episode_task: np.ndarray, n_splits: int, seed: int) -> list[np.ndarray]:
    """``n_splits`` boolean masks [E]: within each task, a seeded random half of its episodes (the smaller half when
    the count is odd; a task with one episode puts it in the first half)."""
    rng = np.random.default_rng(seed)
    tasks = pd.unique(pd.Series(episode_task))
    out = []
    for _ in range(n_splits):
        mask = np.zeros(len(episode_task), bool)
        for task in tasks:
            idx = np.flatnonzero(episode_task == task)
            mask[rng.permutation(idx)[: max(1, idx.size // 2)]] = True
        out.append(mask)
    return out


def split_half_stability(scores: Scores, prep: PreparedEvents, episode_sum: np.ndarray, episode_len: np.ndarray,
                         episodes: np.ndarray, episode_task: np.ndarray, k: int, *, n_splits: int = 20,
                         seed: int = 0) -> pd.DataFrame:
    """One row per ranking of :data:`STABLE_RANKINGS`: mean and SD over ``n_splits`` within-task half-splits of
    the top-``k`` agreement between the two halves (see the module docstring). Features are ranked among the
    full recording's alive features."""
    if n_splits < 1:
        raise ValueError(f"n_splits must be at least 1, got {n_splits}")
    agree: dict[str, list[float]] = {r: [] for r in STABLE_RANKINGS}
    note = {r: "" for r in STABLE_RANKINGS}
    for mask in split_halves(np.asarray(episode_task), n_splits, seed):
        if mask.all() or not mask.any():
            continue  # a recording too small to halve
        one = half_scores(scores, prep, episode_sum, episode_len, episodes, mask)
        two = half_scores(scores, prep, episode_sum, episode_len, episodes, ~mask)
        for r in STABLE_RANKINGS:
            s1, s2 = one[r], two[r]
            if s1 is None or s2 is None:  # an optional ranking without its input: not applicable
                note[r] = "not applicable: the run has no input for this ranking (see eventsae.ranking)"
                continue
            a, b = top_k(s1, scores.alive, k), top_k(s2, scores.alive, k)
            agree[r].append(len(set(a) & set(b)) / k)
    if scores.attribution is not None and "attribution" in note:
        note["attribution"] = "halves of the attribution's sampled rows"
    rows = [{"ranking": r, "k": k, "n_splits": len(v), "agreement": float(np.mean(v)) if v else np.nan,
             "agreement_sd": float(np.std(v, ddof=1)) if len(v) > 1 else np.nan, "note": note[r]}
            for r, v in agree.items()]
    return pd.DataFrame(rows)


__all__ = ["top_k", "STABLE_RANKINGS", "half_scores", "split_halves", "split_half_stability"]
