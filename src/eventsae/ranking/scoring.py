"""The four feature rankings of the paper (Section 3.4, Appendix D) and their overlaps.

Inputs: per-timestep SAE codes z[rho, t, f] (:mod:`eventsae.ranking.codes`) and the keyframe
events of ``<run>/events/clusters.parquet`` (episode, task, t, rank, cluster,
recurring). The retained clusters R are the recurring ones (a cluster is keyed by
(task, cluster id)).

Event-aligned (Eq. per-event-score, score-matrix, r-event)::

    s_i^q(f) = max( sum_d (z_{f,d}^(i) - mean_d z_{f,d}^(i)) q(d), 0 ),  d in -w..w
    A[r, f]  = mean_{e in E_r} max_q mean_{i in C_{r,e}} s_i^q(f)
    R_event(f) = mean_r A[r, f]

with q in {pulse, step-up, step-down}, each mean-centred and l2-normalised.
Because every template is mean-centred, sum_d (z_d - zbar) q(d) = sum_d z_d q(d)
exactly, so the fast path projects the raw window; :func:`reference_scores` applies
the formula literally and the tests check the two agree.

Window-mean::

    B[r, f] = mean_{e in E_r} mean_{i in C_{r,e}} mean_d z_{f,d}^(i)
    R_window(f) = sum_r n_r B[r, f] / sum_r n_r          (n_r = events of cluster r)

Task-mean: R_task(f) = mean over all (episode, t) of z[., t, f] (the feature's code mass); its
firing rate rate(f) = the fraction of those steps with z[., t, f] > 0 comes from the same pass.
Random-alive: K features drawn uniformly (seeded) from the alive features that none of
the other three top-K lists contains.

Events near an episode edge (t - w < 0 or t + w > T_e - 1), whose window runs past the
episode. ``edge="truncate"`` (default) applies the formulas above to the in-episode
offsets V_i = {d : 0 <= t_i + d <= T_e - 1} only::

    s_i^q(f) = max( sum_{d in V_i} (z_{f,d}^(i) - zbar_{f,V}^(i)) q(d), 0 ),   zbar_{f,V}^(i) = mean_{d in V_i} z_{f,d}^(i)
    window mean of B = mean_{d in V_i} z_{f,d}^(i)

with q the paper's template (mean-centred and l2-normalised over the full 2w+1 window),
not renormalised on V_i. Subtracting the in-episode mean is the same as projecting on q
re-centred over V_i, whose norm there is at most 1: an event weighs in by how much of the
template's shape lies inside the episode. A pulse two steps before the end keeps most of
its weight; a step-up at the episode's first step (nothing before it to step from) scores
0 rather than the full step that repeating step 0 would invent. An interior event
(V_i = -w..w) scores exactly as before. ``edge="clamp"`` repeats the first/last step of
the episode for the offsets that fall outside, as if the robot held its state (this
turns a feature active at the episode's last step into a plateau, which the step
templates read as a step); ``edge="drop"`` leaves such events out. The summary counts
each; n_r counts the events actually scored.

Scoring streams the codes from disk in tiles of (episodes totalling at most
``block_steps`` steps) x (``block_features`` features) and is vectorised over every
event and feature of a tile, so memory is bounded by the tile and the score matrices.

Outputs, ``<run>/rankings/<site>/``: ``scores.npz`` (A, B [R, m] float32; R_event,
R_window, R_task, rate [m]; alive [m]), ``clusters.parquet`` (the rows of A and B with task,
label phrase and phase, n_events, n_episodes), ``features.parquet``, ``rankings.json``,
``overlap.csv``/``overlap.md`` (paper tab:ranking-overlap), ``heatmap.csv`` (rows
clusters with labels, columns top features by R_event, cells A), ``phase_rankings.json`` and
``phase_scores.parquet`` (R_event restricted to the clusters of each phase, its top-K and overlaps;
:mod:`eventsae.ranking.phases`).
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path
from typing import Any, Callable, cast

import numpy as np
import pandas as pd
from pydantic import Field

from eventsae import rundir
from eventsae.io import atomic_write_json, atomic_write_npz, atomic_write_parquet, atomic_write_text, markdown_table
from eventsae.layout import (
    ATTRIBUTION_FILE,
    CLUSTERS_FILE,
    FEATURES_FILE,
    HEATMAP_FILE,
    OVERLAP_CSV,
    OVERLAP_MD,
    RANKINGS_FILE,
    SCORES_FILE,
    STABILITY_FILE,
    RunLayout,
)
from eventsae.ranking import (  # noqa: F401 (re-exported)
    DEFAULT_K,
    RANKING_TITLES,
    RANKINGS,
    RankOptions,
    random_alive,
    ranking_def,
    ranking_defs,
)
from eventsae.ranking.codes import AggregationConfig, CodesStore
from eventsae.ranking.phases import PHASE_OUTPUTS, write_phase_rankings
from eventsae.ranking.stability import split_half_stability, top_k
from eventsae.rundir import RunDirError

log = logging.getLogger(__name__)

TEMPLATE_NAMES = ("pulse", "step_up", "step_down")


class RankConfig(RankOptions):
    """One site's ranking: the user-facing :class:`~eventsae.ranking.RankOptions` and how to compute it."""

    site: str
    k: int = Field(default=DEFAULT_K, gt=0, description="top-K features per ranking")
    aggregation: AggregationConfig = Field(default_factory=AggregationConfig)
    recurring_only: bool = True
    block_steps: int = Field(default=4096, gt=0, description="steps per tile (whole episodes)")
    block_features: int = Field(default=4096, gt=0)
    event_batch: int = Field(default=128, gt=0, description="events projected at once inside a tile")
    inner_features: int = Field(default=1024, gt=0, description="columns of a tile scored at once (cache blocking)")
    workers: int = Field(default=1, gt=0, description="threads scoring feature blocks in parallel (2 was slower than 1 on the shared 2-core test machine; see docs/benchmarks.md)")
    stability_splits: int = Field(default=20, ge=0, description=(
        "within-task half-splits of the episodes for the rankings' split-half top-K agreement (stability.csv; 0: "
        "none)"))


def templates(w: int) -> np.ndarray:
    """[3, 2w+1] pulse, step-up, step-down; each mean-centred and l2-normalised."""
    d = np.arange(-w, w + 1, dtype=np.float64)
    pulse = 1.0 - np.abs(d) / (w + 1)
    up = np.where(d < 0, -1.0, 1.0)
    q = np.stack([pulse, up, -up])
    q -= q.mean(axis=1, keepdims=True)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q


# ---------------------------------------------------------------------------------------
# Events


def load_events(lay: RunLayout) -> tuple[pd.DataFrame, pd.DataFrame | None, dict]:
    """(events, cluster_table or None, labels) from ``<run>/events``."""
    path = lay.clusters
    if not path.exists():
        raise RunDirError(f"{path} not found: run the events stage first")
    events = pd.read_parquet(path)
    need = {"episode", "task", "t", "cluster", "recurring"}
    if missing := need - set(events.columns):
        raise RunDirError(f"{path} lacks columns {sorted(missing)}")
    table = pd.read_parquet(lay.cluster_table) if lay.cluster_table.exists() else None
    labels = rundir.read_json(lay.labels) if lay.labels.exists() else {}
    return events, table, labels


@dataclass
class PreparedEvents:
    """Events sorted by (step block, cluster, episode) with their window rows."""

    table: pd.DataFrame  # scored events: episode, task, cluster, t, r (cluster row), g (group), block
    rows: np.ndarray  # int64 [n_events, 2w+1] global code rows of each window
    clusters: pd.DataFrame  # one row per retained cluster r: task, cluster, n_events, n_episodes
    group_cluster: np.ndarray  # [n_groups] cluster row of each (cluster, episode) group
    group_count: np.ndarray  # [n_groups] events in each group
    blocks: list[tuple[int, int]]  # step ranges [s0, s1) of the step blocks
    n_dropped_edge: int
    n_clamped_edge: int
    n_not_recurring: int
    n_truncated_edge: int = 0
    # edge="truncate": each event's projection rows [n_events, 4, 2w+1] float32 (the three templates re-centred over
    # its in-episode offsets, then the window-mean row), zero at offsets outside the episode; None: templates(w)
    # and a uniform mean row serve every event
    event_templates: np.ndarray | None = None


def _step_blocks(episodes: pd.DataFrame, block_steps: int) -> tuple[list[tuple[int, int]], dict[int, int]]:
    """Contiguous ranges of whole episodes, each at most block_steps steps (or one episode)."""
    blocks: list[tuple[int, int]] = []
    of_episode: dict[int, int] = {}
    s0 = None
    end = 0
    for e, start, length in episodes[["episode", "start", "length"]].itertuples(index=False):
        start, length = int(start), int(length)
        if s0 is None:
            s0 = start
        elif start + length - s0 > block_steps:
            blocks.append((s0, end))
            s0 = start
        end = start + length
        of_episode[int(e)] = len(blocks)
    if s0 is not None:
        blocks.append((s0, end))
    return blocks, of_episode


EDGE_MODES = ("truncate", "clamp", "drop")


def truncated_templates(w: int, valid: np.ndarray) -> np.ndarray:
    """Projection rows of windows with in-episode offsets ``valid`` (bool [n, 2w+1]) -> float64 [n, 4, 2w+1].

    Rows 0-2: the pulse, step-up and step-down templates of :func:`templates` restricted to the valid offsets and
    re-centred there (zero outside), so that their dot product with the raw window equals
    sum_{d valid} (z_d - zbar_valid) q(d); row 3: 1 / |valid| at the valid offsets (the in-episode window mean).
    """
    valid = np.asarray(valid, dtype=bool)
    if valid.ndim != 2 or valid.shape[1] != 2 * w + 1:
        raise ValueError(f"valid must be [n, {2 * w + 1}], got {valid.shape}")
    n_valid = valid.sum(axis=1)
    if (n_valid == 0).any():
        raise ValueError("every window holds at least its event's own step")
    q = templates(w)  # [3, L]
    m = valid.astype(np.float64)[:, None, :]  # [n, 1, L]
    mean_v = (q[None] * m).sum(axis=2, keepdims=True) / n_valid[:, None, None]
    out = np.empty((valid.shape[0], 4, valid.shape[1]))
    out[:, :3] = (q[None] - mean_v) * m
    out[:, 3] = m[:, 0] / n_valid[:, None]
    return out


def prepare_events(events: pd.DataFrame, codes: CodesStore, *, w: int, edge: str = "truncate", recurring_only: bool = True,
                   block_steps: int = 4096) -> PreparedEvents:
    ev = events.copy()
    n_all = len(ev)
    if recurring_only:
        ev = cast(pd.DataFrame, ev[ev["recurring"].astype(bool)])
    n_not_recurring = n_all - len(ev)
    if ev.empty:
        raise RunDirError("no events to score: every event belongs to a non-recurring cluster" if n_all else "no events")
    ep_tab = codes.episodes.set_index("episode")
    unknown = sorted(set(ev["episode"].astype(int)) - set(ep_tab.index.astype(int)))
    if unknown:
        raise RunDirError(f"events reference episodes {unknown[:10]} that have no codes in {codes.path}")
    start = ep_tab.loc[ev["episode"].to_numpy(), "start"].to_numpy().astype(np.int64)
    length = ep_tab.loc[ev["episode"].to_numpy(), "length"].to_numpy().astype(np.int64)
    t = ev["t"].to_numpy().astype(np.int64)
    bad = (t < 0) | (t >= length)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise RunDirError(f"event at episode {int(ev['episode'].iloc[i])} t={int(t[i])} lies outside the episode "
                          f"(length {int(length[i])}); events and codes come from different rollouts?")
    near = (t - w < 0) | (t + w > length - 1)
    n_near = int(near.sum())
    if edge == "drop":
        keep = ~near
        ev, start, length, t = cast(pd.DataFrame, ev[keep]), start[keep], length[keep], t[keep]
        if ev.empty:
            raise RunDirError(f"every event lies within w={w} steps of an episode edge; use edge='truncate' (or 'clamp')")
    elif edge not in EDGE_MODES:
        raise ValueError(f"edge must be one of {', '.join(EDGE_MODES)}, got {edge!r}")
    ev = ev.assign(episode=ev["episode"].astype(int), task=ev["task"].astype(str), cluster=ev["cluster"].astype(str),
                   _start=start, _t=t)
    blocks, block_of = _step_blocks(codes.episodes, block_steps)
    ev["block"] = ev["episode"].map(block_of).to_numpy()  # pyright: ignore[reportArgumentType]
    # Clusters in a fixed order: by task, then cluster id.
    keys = cast(pd.DataFrame, ev[["task", "cluster"]]).drop_duplicates().sort_values(["task", "cluster"]).reset_index(drop=True)
    keys["r"] = np.arange(len(keys))
    ev = ev.merge(keys, on=["task", "cluster"], how="left")
    ev = ev.sort_values(["block", "r", "episode", "_t"], kind="stable").reset_index(drop=True)
    offs = np.arange(-w, w + 1)
    local = ev["_t"].to_numpy()[:, None] + offs[None, :]
    ln = ep_tab.loc[ev["episode"].to_numpy(), "length"].to_numpy()[:, None]
    valid = (local >= 0) & (local <= ln - 1)
    local = np.clip(local, 0, ln - 1)  # truncate: the rows outside the episode get weight 0 in event_templates
    rows = ev["_start"].to_numpy()[:, None] + local
    ev_templates = truncated_templates(w, valid).astype(np.float32) if edge == "truncate" else None
    gkey = ev["r"].to_numpy() * (int(ev["episode"].max()) + 1) + ev["episode"].to_numpy()  # pyright: ignore[reportArgumentType]
    new_group = np.r_[True, gkey[1:] != gkey[:-1]]
    ev["g"] = np.cumsum(new_group) - 1
    grp = ev.groupby("g", sort=True).agg(r=("r", "first"), n=("t", "size"))
    cl = ev.groupby("r", sort=True).agg(task=("task", "first"), cluster=("cluster", "first"), n_events=("t", "size"),
                                        n_episodes=("episode", "nunique")).reset_index()
    table = cast(pd.DataFrame, ev[["episode", "task", "cluster", "t", "r", "g", "block"]]).copy()
    return PreparedEvents(table=table, rows=rows.astype(np.int64), clusters=cl, group_cluster=grp["r"].to_numpy(),
                          group_count=grp["n"].to_numpy(), blocks=blocks,
                          n_dropped_edge=n_near if edge == "drop" else 0, n_clamped_edge=n_near if edge == "clamp" else 0,
                          n_not_recurring=n_not_recurring, n_truncated_edge=n_near if edge == "truncate" else 0,
                          event_templates=ev_templates)


# ---------------------------------------------------------------------------------------
# Scoring


@dataclass
class Scores:
    A: np.ndarray  # [R, m] event-aligned cluster scores
    B: np.ndarray  # [R, m] window-mean cluster scores
    R_event: np.ndarray  # [m]
    R_window: np.ndarray  # [m]
    R_task: np.ndarray  # [m]
    alive: np.ndarray  # bool [m]
    clusters: pd.DataFrame  # rows of A and B
    rate: np.ndarray | None = None  # [m] fraction of scored steps with code > 0
    # with keep_groups: each (cluster, episode) group's best-template score and window mean [n_groups, m] float32,
    # whose means over a cluster's episodes are A and B (eventsae.ranking.stability re-averages them over subsets)
    group_best: np.ndarray | None = None
    group_mean: np.ndarray | None = None
    # the action-space attribution's per-row changes (eventsae.ranking.attribution), when the run has one
    attribution: RowScores | None = None


@dataclass
class RowScores:
    """A per-feature score that is a mean over sampled rows (recorded steps): ``values`` [n, m] float32, ``episode``
    [n] each row's episode. :meth:`mean` is the score; :meth:`of_episodes` the score of a subset of the episodes (the
    split-half stability re-averages it over each half's rows)."""

    values: np.ndarray
    episode: np.ndarray

    def mean(self) -> np.ndarray:
        return self.values.astype(np.float64).mean(axis=0)

    def of_episodes(self, episodes: np.ndarray) -> RowScores:
        keep = np.isin(self.episode, np.asarray(episodes))
        return RowScores(self.values[keep], self.episode[keep])


def _iter_tiles(codes: CodesStore, blocks: list[tuple[int, int]], f0: int, f1: int):
    """Yield (block index, float32 tile [s1 - s0, f1 - f0]) reading the next tile in a background thread."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=1) as pool:
        nxt = pool.submit(codes.read, *blocks[0], f0, f1) if blocks else None
        for b in range(len(blocks)):
            assert nxt is not None  # submitted for every block
            tile = nxt.result()
            nxt = pool.submit(codes.read, *blocks[b + 1], f0, f1) if b + 1 < len(blocks) else None
            yield b, tile


def score_features(codes: CodesStore, prep: PreparedEvents, *, w: int, block_features: int = 4096, event_batch: int = 128,
                   inner_features: int = 1024, workers: int = 1,
                   progress: Callable[[int, int], None] | None = None, keep_groups: bool = False) -> Scores:
    """A, B, R_event, R_window, R_task and the firing rate of every feature, streamed tile by tile.

    Per tile (a step block x ``block_features`` features, read while the previous tile is
    scored) and per ``inner_features`` columns of it (so a batch of windows stays in
    cache): gather the windows of ``event_batch`` events [n, 2w+1, f], project them on
    the three templates plus a uniform 1/(2w+1) row (the window mean) in one matmul,
    clamp the template rows at 0, and sum them per (cluster, episode) group with a sparse
    indicator product. Per block the group sums become episode means, the max over
    templates, and are added to the cluster sums of A and B. ``workers`` > 1 scores
    feature blocks in threads (memory grows by one tile and accumulator per worker).
    ``progress(done, total)``, if given, is called after each tile is scored (total: step
    blocks x feature blocks), from the scoring threads but never two calls at once. ``keep_groups`` also keeps
    every (cluster, episode) group's scores (``Scores.group_best``, ``group_mean``: 8 bytes per group and feature)
    for the split-half stability of :mod:`eventsae.ranking.stability`.
    """
    from concurrent.futures import ThreadPoolExecutor

    scorer = _TileScorer(codes, prep, w=w, event_batch=event_batch, inner_features=inner_features,
                         keep_groups=keep_groups)
    m = codes.n_features
    ranges = [(f0, min(f0 + block_features, m)) for f0 in range(0, m, block_features)]
    advance = _progress_counter(progress, len(prep.blocks) * len(ranges))
    if workers <= 1 or len(ranges) == 1:
        for f0, f1 in ranges:
            scorer.score_block(f0, f1, advance)
    else:
        # numpy gathers/matmuls, scipy sparse products and zarr decoding release the GIL.
        with ThreadPoolExecutor(max_workers=workers) as pool:
            for fut in [pool.submit(scorer.score_block, f0, f1, advance) for f0, f1 in ranges]:
                fut.result()
    return scorer.scores()


def _progress_counter(progress: Callable[[int, int], None] | None, total: int) -> Callable[[], None]:
    """A thread-safe ``advance()`` that counts the tiles scored and reports progress(done, total)."""
    lock = threading.Lock()
    done = 0

    def advance() -> None:
        nonlocal done
        if progress is None:
            return
        with lock:
            done += 1
            progress(done, total)

    return advance


class _TileScorer:
    """The numeric kernel of :func:`score_features`: the sums of A and B per cluster, R_task, each feature's max and
    its count of steps with code > 0."""

    def __init__(self, codes: CodesStore, prep: PreparedEvents, *, w: int, event_batch: int, inner_features: int,
                 keep_groups: bool = False) -> None:
        self.codes, self.prep = codes, prep
        self.event_batch, self.inner_features = event_batch, inner_features
        L = 2 * w + 1
        self.q4 = np.vstack([templates(w), np.full((1, L), 1.0 / L)]).astype(np.float32)  # [4, L]
        m, self.R = codes.n_features, len(prep.clusters)
        self.A_sum = np.zeros((self.R, m), np.float64)
        self.B_sum = np.zeros((self.R, m), np.float64)
        self.task_sum = np.zeros(m, np.float64)
        self.fire_count = np.zeros(m, np.int64)
        self.col_max = np.full(m, -np.inf, np.float32)
        ev_block = prep.table["block"].to_numpy()
        self.ev_group = prep.table["g"].to_numpy()
        self.block_ev = [np.flatnonzero(ev_block == b) for b in range(len(prep.blocks))]
        self.n_eps_r = prep.clusters["n_episodes"].to_numpy().astype(np.float64)
        n_groups = len(prep.group_cluster)
        self.group_best = np.zeros((n_groups, m), np.float32) if keep_groups else None
        self.group_mean = np.zeros((n_groups, m), np.float32) if keep_groups else None

    def score_block(self, f0: int, f1: int, advance: Callable[[], None]) -> None:
        """Columns [f0, f1) of every output: disjoint per call, so blocks can run in threads."""
        for b, tile in _iter_tiles(self.codes, self.prep.blocks, f0, f1):
            self.task_sum[f0:f1] += tile.sum(axis=0, dtype=np.float64)
            self.fire_count[f0:f1] += np.count_nonzero(tile > 0, axis=0)
            np.maximum(self.col_max[f0:f1], tile.max(axis=0), out=self.col_max[f0:f1])
            idx = self.block_ev[b]
            if idx.size:
                self._score_events(b, tile, idx, f0, f1)
            advance()

    def _score_events(self, b: int, tile: np.ndarray, idx: np.ndarray, f0: int, f1: int) -> None:
        """Add the events idx of step block b (their columns [f0, f1) in ``tile``) to the cluster sums."""
        import scipy.sparse as sp

        prep, q4, ev_group, event_batch = self.prep, self.q4, self.ev_group, self.event_batch
        fb = f1 - f0
        s0 = prep.blocks[b][0]
        g_lo, g_hi = int(ev_group[idx[0]]), int(ev_group[idx[-1]]) + 1
        acc = np.zeros((g_hi - g_lo, 4, fb), np.float32)
        local_rows = prep.rows[idx] - s0
        local_g = ev_group[idx] - g_lo
        ev_q = prep.event_templates[idx] if prep.event_templates is not None else None  # [n, 4, L] or shared q4
        for c0 in range(0, fb, self.inner_features):
            c1 = min(c0 + self.inner_features, fb)
            cols = np.ascontiguousarray(tile[:, c0:c1])
            for s in range(0, idx.size, event_batch):
                win = cols[local_rows[s : s + event_batch]]  # [n, L, c]
                # [n, 4, c]; rows 0-2 = sum_d (z_d - zbar) q(d) as q is centred (over each window's valid offsets)
                proj = np.matmul(q4 if ev_q is None else ev_q[s : s + event_batch], win)
                np.maximum(proj[:, :3], 0.0, out=proj[:, :3])
                gs = local_g[s : s + event_batch]
                n = gs.size
                ind = sp.csr_matrix((np.ones(n, np.float32), (gs - gs[0], np.arange(n))), shape=(int(gs[-1] - gs[0]) + 1, n))
                acc[gs[0] : gs[-1] + 1, :, c0:c1] += (ind @ proj.reshape(n, -1)).reshape(-1, 4, c1 - c0)
        acc /= prep.group_count[g_lo:g_hi].astype(np.float32)[:, None, None]
        best = acc[:, :3].max(axis=1)  # [g, fb]: best template of each episode's mean score
        r_of = prep.group_cluster[g_lo:g_hi]
        to_cluster = sp.csr_matrix((np.ones(r_of.size), (r_of, np.arange(r_of.size))), shape=(self.R, r_of.size))
        self.A_sum[:, f0:f1] += to_cluster @ best.astype(np.float64)
        self.B_sum[:, f0:f1] += to_cluster @ acc[:, 3].astype(np.float64)
        if self.group_best is not None and self.group_mean is not None:  # a group lies in one step block
            self.group_best[g_lo:g_hi, f0:f1] = best
            self.group_mean[g_lo:g_hi, f0:f1] = acc[:, 3]

    def scores(self) -> Scores:
        """The scores from the sums, once every block is scored."""
        prep, n_eps_r = self.prep, self.n_eps_r
        A = (self.A_sum / n_eps_r[:, None]).astype(np.float32)
        B = (self.B_sum / n_eps_r[:, None]).astype(np.float32)
        n_r = prep.clusters["n_events"].to_numpy().astype(np.float64)
        return Scores(A=A, B=B, R_event=A.astype(np.float64).mean(axis=0), R_window=(n_r[:, None] * B).sum(axis=0) / n_r.sum(),
                      R_task=self.task_sum / self.codes.n_steps, alive=self.col_max > 0, clusters=prep.clusters,
                      rate=self.fire_count / self.codes.n_steps, group_best=self.group_best, group_mean=self.group_mean)


def reference_scores(z: np.ndarray, episode_start: dict[int, int], episode_length: dict[int, int], events: pd.DataFrame,
                     *, w: int, edge: str = "truncate", features: np.ndarray | None = None) -> dict[str, Any]:
    """The Appendix D formulas applied literally, one feature at a time (slow; a reference).

    ``z`` [n_steps, m] dense codes; ``events`` with episode, task, cluster, t (already
    filtered to retained clusters). Loops over features in Python; per feature it is
    vectorised over events only. Returns A, B ([R, len(features)]), R_event, R_window,
    R_task and the cluster keys, clusters ordered by (task, cluster).
    """
    q = templates(w)
    feats = np.arange(z.shape[1]) if features is None else np.asarray(features)
    ev = events.assign(task=events["task"].astype(str), cluster=events["cluster"].astype(str)).reset_index(drop=True)
    t = ev["t"].to_numpy().astype(int)
    L = np.array([episode_length[int(e)] for e in ev["episode"]])
    S = np.array([episode_start[int(e)] for e in ev["episode"]])
    if edge == "drop":
        keep = (t - w >= 0) & (t + w <= L - 1)
        ev, t, L, S = ev[keep].reset_index(drop=True), t[keep], L[keep], S[keep]
    local = t[:, None] + np.arange(-w, w + 1)[None, :]
    rows = S[:, None] + np.clip(local, 0, L[:, None] - 1)
    # the in-episode offsets of each window (all of them unless edge="truncate", where the rest are not summed)
    inside = (local >= 0) & (local <= L[:, None] - 1) if edge == "truncate" else np.ones(local.shape, bool)
    keys = sorted(set(zip(ev["task"], ev["cluster"])))
    A = np.zeros((len(keys), feats.size))
    B = np.zeros((len(keys), feats.size))
    n_r = np.zeros(len(keys))
    groups = {key: ev.index[(ev["task"] == key[0]) & (ev["cluster"] == key[1])].to_numpy() for key in keys}
    for j, f in enumerate(feats):
        win = z[rows, f].astype(np.float64)  # [n_ev, L]
        s = np.zeros((len(ev), 3))
        wmean = np.zeros(len(ev))
        for i in range(len(ev)):  # each window's in-episode part, with the window mean taken over it
            v = win[i, inside[i]]
            s[i] = np.maximum((v - v.mean()) @ q[:, inside[i]].T, 0.0)
            wmean[i] = v.mean()
        for r, key in enumerate(keys):
            idx = groups[key]
            eps = ev.loc[idx, "episode"].to_numpy()
            per_ep_a, per_ep_b = [], []
            for e in np.unique(eps):
                sel = idx[eps == e]
                per_ep_a.append(s[sel].mean(axis=0).max())
                per_ep_b.append(wmean[sel].mean())
            A[r, j] = np.mean(per_ep_a)
            B[r, j] = np.mean(per_ep_b)
            n_r[r] = idx.size
    return {"A": A, "B": B, "R_event": A.mean(axis=0), "R_window": (n_r[:, None] * B).sum(axis=0) / n_r.sum(),
            "R_task": z[:, feats].astype(np.float64).mean(axis=0), "keys": keys}


# ---------------------------------------------------------------------------------------
# Rankings


def matched_random(R_task: np.ndarray, rate: np.ndarray, alive: np.ndarray, targets, exclude, seed: int,
                   n_nearest: int = 5) -> list[int]:
    """One alive feature per target, matched in code mass and firing rate; drawn at random among the nearest.

    ``R_task``, ``rate``, ``alive`` [m]: each feature's code mass, firing rate and whether it is alive.
    Features are placed at (log R_task, rate), each coordinate standardised over the alive features; for
    each target in turn the pick is drawn uniformly (seeded) among the ``n_nearest`` alive features nearest
    to it (Euclidean), leaving out ``exclude`` and the features picked before. Returns [len(targets)].
    """
    R_task, rate, alive = (np.asarray(a) for a in (R_task, rate, alive))
    if not (R_task.shape == rate.shape == alive.shape and R_task.ndim == 1):
        raise ValueError(f"R_task, rate and alive must be [m] alike, got {R_task.shape}, {rate.shape}, {alive.shape}")
    if n_nearest < 1:
        raise ValueError(f"n_nearest must be at least 1, got {n_nearest}")
    alive = alive.astype(bool)
    targets = [int(t) for t in targets]
    if bad := [t for t in targets if not 0 <= t < alive.size]:
        raise ValueError(f"targets {bad} out of range for {alive.size} features")
    tiny = np.finfo(np.float64).tiny
    pos = np.stack([np.log(np.maximum(R_task.astype(np.float64), tiny)), rate.astype(np.float64)], axis=1)  # [m, 2]
    mu, sd = pos[alive].mean(axis=0), pos[alive].std(axis=0)
    pos = (pos - mu) / np.where(sd > 0, sd, 1.0)
    free = alive.copy()
    free[np.asarray(sorted(set(int(f) for f in exclude)), dtype=np.int64)] = False
    if int(free.sum()) < len(targets):
        raise ValueError(f"only {int(free.sum())} alive features remain after the exclusions; need {len(targets)}")
    rng = np.random.default_rng(seed)
    out = []
    for t in targets:
        pool = np.flatnonzero(free)
        dist = np.linalg.norm(pos[pool] - pos[t], axis=1)
        near = pool[np.lexsort((pool, dist))[:n_nearest]]
        pick = int(rng.choice(near))
        free[pick] = False
        out.append(pick)
    return out


def make_rankings(scores: Scores, k: int, seed: int) -> dict[str, list[int]]:
    """Every ranking's top-``k`` (the table of :mod:`eventsae.ranking`, in its order): each informed ranking's K
    alive features of highest score, then each uninformed one's draw, which excludes every informed top-K."""
    defs = ranking_defs()
    informed = {}
    for d in defs:
        s = d.score(scores) if d.score is not None else None
        if s is not None:
            informed[d.name] = top_k(s, scores.alive, k)
        elif d.score is not None and not d.optional:
            raise ValueError(f"ranking {d.name!r} scored None, and it is not optional")
    exclude = set().union(*informed.values())
    drawn = {d.name: d.draw(scores, exclude, k, seed) for d in defs if d.draw is not None}
    return {d.name: informed[d.name] if d.name in informed else drawn[d.name] for d in defs
            if d.name in informed or d.name in drawn}


def overlap_table(rankings: dict[str, list[int]], k: int | None = None) -> pd.DataFrame:
    """% of K shared between each pair of rankings (paper tab:ranking-overlap), one row."""
    names = [n for n in RANKINGS if n in rankings]
    kk = k or len(rankings[names[0]])
    row = {}
    for a, b in combinations(names, 2):
        shared = len(set(rankings[a][:kk]) & set(rankings[b][:kk]))
        row[f"{RANKING_TITLES[a]} ∩ {RANKING_TITLES[b]}"] = 100.0 * shared / kk
    return pd.DataFrame([row])


def heatmap_frame(scores: Scores, labels: dict, n_features: int) -> pd.DataFrame:
    """Rows = clusters with task, label phrase and phase; columns f<id> = A[r, f] for top features by R_event."""
    cl = scores.clusters
    if n_features and scores.alive.any():
        cols = top_k(scores.R_event, scores.alive, min(n_features, int(scores.alive.sum())))
    else:
        cols = []
    meta = pd.DataFrame({
        "task": cl["task"].to_numpy(), "cluster": cl["cluster"].to_numpy(),
        "phrase": [labels.get(c, {}).get("phrase", "") for c in cl["cluster"]],
        "phase": [labels.get(c, {}).get("phase", "") for c in cl["cluster"]],
        "n_events": cl["n_events"].to_numpy(), "n_episodes": cl["n_episodes"].to_numpy(),
    })
    vals = pd.DataFrame(scores.A[:, cols], columns=[f"f{c}" for c in cols])
    return pd.concat([meta, vals], axis=1)


def rank(run_dir: Path, cfg: RankConfig, *, codes: CodesStore | None = None, progress: bool = True) -> Path:
    """Score and rank one site's features; writes ``<run>/rankings/<site>/`` and returns it.

    ``codes`` defaults to ``<run>/codes/<site>/<aggregation tag>`` (see :mod:`eventsae.ranking.codes`).
    """
    from eventsae.ranking.codes import CODES_OUTPUTS

    lay = RunLayout(run_dir)
    out = lay.rankings(cfg.site)
    if codes is None:
        cdir = lay.codes(cfg.site, cfg.aggregation.tag)
        if not rundir.is_complete(cdir):
            raise RunDirError(f"no per-timestep codes at {cdir}: run `eventsae codes --run {run_dir} --site {cfg.site}` first")
        codes = CodesStore(cdir)
    rundir.require_complete(lay.events_stage("events"), f"`eventsae events --run {run_dir}`", if_started=True)
    attribution = read_attribution(lay, cfg.site, codes.alive)
    # rankings made from other codes or other events (a retrained SAE, events run again) are made again, and so are
    # rankings made before the site's attribution was
    reopened = rundir.reopen_stage(out, [out / n for n in (*RANK_OUTPUTS, OVERLAP_MD, STABILITY_FILE, rundir.STAGE_CONFIG)],
                                   force=stale_without_attribution(out, attribution))
    if reopened:
        log.warning("rankings for %s are made again: %s", cfg.site, reopened)
    inputs = [codes.path / n for n in CODES_OUTPUTS] + [p for p in (lay.clusters, lay.cluster_table, lay.labels)
                                                         if p.exists()]
    if attribution is not None:
        inputs.append(lay.attribution(cfg.site) / ATTRIBUTION_FILE)
    # The codes' own config (SAE fingerprint, aggregation) is part of this stage's config,
    # so rankings of other codes are refused rather than silently reused.
    codes_cfg = rundir.read_stage_config(codes.path / rundir.STAGE_CONFIG).get("config", {})
    rundir.prepare_stage(out, cfg.model_dump(mode="json") | {"codes": codes_cfg},
                         ignore_keys=("block_steps", "block_features", "event_batch", "inner_features", "workers",
                                      "stability_splits", "attribution_rows"),
                         seeds={"random_alive": cfg.seed})
    if rundir.is_complete(out):
        missing = missing_outputs(out, cfg.stability_splits)
        if not missing:
            log.info("rankings for %s are complete; skipping", cfg.site)
            return out
        log.warning("rankings for %s are marked complete but lack %s; ranking again", cfg.site, ", ".join(missing))
        rundir.marker(out).unlink()
    events, table, labels = load_events(lay)
    prep = prepare_events(events, codes, w=cfg.w, edge=cfg.edge, recurring_only=cfg.recurring_only,
                          block_steps=cfg.block_steps)
    from rich.progress import Progress

    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task("scoring", total=None)

        def show(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        scores = score_features(codes, prep, w=cfg.w, block_features=cfg.block_features, event_batch=cfg.event_batch,
                                inner_features=cfg.inner_features, workers=cfg.workers, progress=show,
                                keep_groups=cfg.stability_splits > 0)
    if attribution is not None:
        scores.attribution = RowScores(attribution["rows"], attribution["episode"])
    ranks = make_rankings(scores, cfg.k, cfg.seed)
    clusters = scores.clusters.assign(
        phrase=[labels.get(c, {}).get("phrase", "") for c in scores.clusters["cluster"]],
        phase=[labels.get(c, {}).get("phase", "") for c in scores.clusters["cluster"]])
    if table is not None and {"task", "cluster", "coverage"} <= set(table.columns):
        cov = table.assign(task=table["task"].astype(str), cluster=table["cluster"].astype(str))[["task", "cluster", "coverage"]]
        clusters = clusters.merge(cov, on=["task", "cluster"], how="left")
    write_scores(out, scores)
    atomic_write_parquet(out / CLUSTERS_FILE, clusters.drop(columns=["r"], errors="ignore"))
    info = {} if attribution is None else {"attribution_info": attribution["summary"]}
    atomic_write_json(out / RANKINGS_FILE, {"k": cfg.k, "seed": cfg.seed, **ranks, **info})
    ov = overlap_table(ranks, cfg.k)
    atomic_write_text(out / OVERLAP_CSV, ov.to_csv(index=False))
    atomic_write_text(out / OVERLAP_MD, markdown_table(ov))
    atomic_write_text(out / HEATMAP_FILE, heatmap_frame(scores, labels, cfg.heatmap_features).to_csv(index=False))
    phased = write_phase_rankings(out, scores.A, scores.alive, clusters, ranks, cfg.k)
    if cfg.stability_splits > 0:
        stab = stability_table(scores, prep, codes, events, cfg)
        atomic_write_text(out / STABILITY_FILE, stab.to_csv(index=False))
    summary = {"n_events_scored": len(prep.table), "n_events_not_recurring": prep.n_not_recurring,
               "n_events_dropped_edge": prep.n_dropped_edge, "n_events_clamped_edge": prep.n_clamped_edge,
               "n_events_truncated_edge": prep.n_truncated_edge,
               "n_clusters": len(prep.clusters), "n_features": codes.n_features, "n_alive": int(scores.alive.sum()),
               "phases_ranked": list(phased["phases"]), "codes": str(codes.path)}
    outputs = [out / n for n in RANK_OUTPUTS] + ([out / STABILITY_FILE] if cfg.stability_splits > 0 else [])
    rundir.mark_complete(out, summary, outputs=outputs, inputs=inputs)
    log.info("rankings %s: %s", cfg.site, json.dumps(summary))
    return out


def write_scores(out: Path, scores: Scores) -> None:
    """``scores.npz`` (with the attribution's rows where there is one) and ``features.parquet`` of a rankings folder."""
    feats = pd.DataFrame({"feature": np.arange(scores.alive.size), "alive": scores.alive, "R_event": scores.R_event,
                          "R_window": scores.R_window, "R_task": scores.R_task, "rate": scores.rate})
    extra: dict[str, np.ndarray] = {}
    if scores.attribution is not None:
        feats["attribution"] = scores.attribution.mean()
        extra = {"attribution": scores.attribution.mean(), "attribution_rows": scores.attribution.values,
                 "attribution_episode": scores.attribution.episode}
    arrays = {"A": scores.A, "B": scores.B, "R_event": scores.R_event, "R_window": scores.R_window,
              "R_task": scores.R_task, "rate": cast(np.ndarray, scores.rate), "alive": scores.alive, **extra}
    # (the checker matches a **dict against the keyword `compressed` too; the names here are arrays only)
    atomic_write_npz(out / SCORES_FILE, **arrays)  # pyright: ignore[reportArgumentType]
    atomic_write_parquet(out / FEATURES_FILE, feats)


RANK_OUTPUTS = (SCORES_FILE, RANKINGS_FILE, FEATURES_FILE, CLUSTERS_FILE, OVERLAP_CSV, HEATMAP_FILE,
                *PHASE_OUTPUTS)


def missing_outputs(out: Path, stability_splits: int = 0) -> list[str]:
    """The files of a rankings folder that are not there (or empty), and ``rankings.json`` when it lacks a ranking
    of the table (one registered after the folder was made): a marked-complete folder missing any of them is
    ranked again rather than skipped."""
    need = list(RANK_OUTPUTS) + ([STABILITY_FILE] if stability_splits > 0 else [])
    missing = [n for n in need if not (out / n).is_file() or (out / n).stat().st_size == 0]
    if RANKINGS_FILE not in missing:
        try:
            ranked = rundir.read_json(out / RANKINGS_FILE)
        except (OSError, ValueError, RunDirError):
            ranked = {}
        if any(name not in ranked for name in RANKINGS if not ranking_def(name).optional):
            missing.append(RANKINGS_FILE)
    return missing


def read_attribution(lay: RunLayout, site: str, alive: np.ndarray | None = None) -> dict | None:
    """The site's action-space attribution (``rows`` [n, m], ``episode`` [n], ``summary``: its COMPLETE marker's
    measure, rows, wall time) when ``<run>/attribution/<site>`` is complete, else None; None too (with a warning)
    when it scored other features than ``alive`` [m] (the codes' alive mask: an attribution of another SAE)."""
    path = lay.attribution(site)
    if not rundir.is_complete(path):
        return None
    with np.load(path / ATTRIBUTION_FILE) as a:
        rows, episode, scored = a["rows"], a["episode"], a["alive"]
    if alive is not None and (scored.shape != np.shape(alive) or not np.array_equal(scored, np.asarray(alive, bool))):
        log.warning("%s scored other features than the codes' alive ones (another SAE?); it is left out: run the rank "
                    "stage (or eventsae rank --attribution-rows N) to make it again", path)
        return None
    summary = {k: v for k, v in rundir.read_marker(path).items() if k != rundir.FINGERPRINTS}
    return {"rows": rows, "episode": episode, "summary": summary}


def stale_without_attribution(out: Path, attribution: dict | None) -> str | None:
    """Why a complete rankings folder must be made again although its inputs verify: the site's attribution is
    complete now and the folder's rankings were made without it (None otherwise)."""
    if attribution is None or not (out / RANKINGS_FILE).is_file():
        return None
    try:
        ranked = rundir.read_json(out / RANKINGS_FILE)
    except (OSError, ValueError, RunDirError):
        return None
    return None if "attribution" in ranked else "the site's action-space attribution was made after these rankings"


def stability_table(scores: Scores, prep: PreparedEvents, codes: CodesStore, events: pd.DataFrame,
                    cfg: RankConfig) -> pd.DataFrame:
    """The rankings' split-half top-K agreement (:mod:`eventsae.ranking.stability`); an episode's task is the one its
    keyframe events name (episodes without events form one more group)."""
    episodes, means = codes.episode_means()
    lengths = codes.episodes.set_index("episode").loc[episodes, "length"].to_numpy().astype(np.int64)
    task_of = events.drop_duplicates("episode").set_index("episode")["task"].astype(str)
    tasks = np.array([task_of.get(int(e), "") for e in episodes], dtype=object)
    return split_half_stability(scores, prep, means * lengths[:, None], lengths, np.asarray(episodes), tasks, cfg.k,
                                n_splits=cfg.stability_splits, seed=cfg.seed)


@dataclass
class RankingResult:
    """Read access to a rankings folder."""

    path: Path
    rankings: dict[str, list[int]]
    k: int
    A: np.ndarray
    B: np.ndarray
    R_event: np.ndarray
    R_window: np.ndarray
    R_task: np.ndarray
    alive: np.ndarray
    clusters: pd.DataFrame
    rate: np.ndarray | None = None  # [m] firing rates; None in rankings written before they were recorded
    attribution: RowScores | None = None  # the action-space attribution's rows; None where the run has none
    attribution_info: dict | None = None  # its measure, rows, wall time (the attribution's COMPLETE summary)

    @classmethod
    def open(cls, path: Path) -> "RankingResult":
        path = Path(path)
        problem = rundir.completion_problem(path)
        if problem is not None:
            raise RunDirError(f"{path} holds no complete rankings ({problem}); run `eventsae rank` on it again")
        meta = rundir.read_json(path / RANKINGS_FILE)
        with np.load(path / SCORES_FILE) as s:
            arrays = {k: s[k] for k in ("A", "B", "R_event", "R_window", "R_task", "alive")}
            arrays["rate"] = s["rate"] if "rate" in s.files else None
            attribution = (RowScores(s["attribution_rows"], s["attribution_episode"])
                           if "attribution_rows" in s.files else None)
        return cls(path=path, rankings={k: meta[k] for k in RANKINGS if k in meta}, k=int(meta["k"]),
                   clusters=pd.read_parquet(path / CLUSTERS_FILE), attribution=attribution,
                   attribution_info=meta.get("attribution_info"), **arrays)

    def scores(self) -> Scores:
        """The folder's scores as the :class:`Scores` a ranking's score function reads."""
        return Scores(A=self.A, B=self.B, R_event=self.R_event, R_window=self.R_window, R_task=self.R_task,
                      alive=self.alive, clusters=self.clusters, rate=self.rate, attribution=self.attribution)

    def firing_rate(self) -> np.ndarray:
        """[m] each feature's firing rate; raises for rankings written before firing rates were recorded."""
        if self.rate is None:
            raise RunDirError(
                f"{self.path} holds rankings without firing rates (scores.npz has no 'rate'; they were written by an "
                "earlier version), and the matched-random controls need them: delete that folder and re-run "
                "`eventsae rank --run RUN --site SITE` (or `eventsae demo`, which re-runs the rank stage), or leave "
                "the matched controls out (matched_controls = [], `--matched-controls ''`)")
        return self.rate


__all__ = ["RankConfig", "RankingResult", "Scores", "RowScores", "PreparedEvents", "RANKINGS", "EDGE_MODES", "templates",
           "truncated_templates", "load_events",
           "prepare_events", "score_features", "reference_scores", "random_alive", "matched_random", "make_rankings",
           "stability_table", "missing_outputs", "write_scores", "read_attribution", "stale_without_attribution",
           "overlap_table", "heatmap_frame", "rank", "markdown_table"]
