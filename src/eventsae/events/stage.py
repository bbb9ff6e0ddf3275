"""The ``events`` stage: keyframe bundles, descriptors and task-local event clusters.

Reads ``<run>/events/keyframes.parquet`` (the ``keyframes`` stage) and the recorded frames,
and writes under ``<run>/events/``:

    bundles/<task>/ep<episode>_t<t>/   strip.png, clip.gif, meta.json (see bundles.py)
    clusters.parquet                   one row per keyframe event: episode, task, t, rank,
                                       cluster ("<task>/cNN"), recurring, bundle, ...
    cluster_table.parquet / .csv       one row per cluster: n_events, n_episodes, coverage, recurring
    descriptors.npy                    float32 [events, d], rows in clusters.parquet order
    event_stats.csv / .md              tab:event-stats row of this run (source policy, suite), with keyframes
                                       per rollout beside the paper's 3.9-6.9 and the terminal-step count
    event_stats_by_task.csv
    cluster_space.png                  fig:cluster-space
    stages/events/                     config.json, warnings.json, failures.json, COMPLETE.json

The episode's last step is never an event: AWE always returns it (``endpoint`` in
keyframes.parquet), but it marks where the recording stopped (success or the step limit),
and a cluster of last steps would make the ranking score features on windows that cannot
look past the end. With ``terminal="exclude"`` (default) those keyframes are left out
before bundling and clustering; the recurrence threshold still counts every rollout of the
task, also those left without a keyframe. ``terminal="keep"`` restores the earlier
behaviour, for comparison.
"""

from __future__ import annotations

import io
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, cast

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from eventsae.events.bundles import STRIP_OFFSETS, bundle_complete, bundle_dir, strip_indices, write_bundle
from eventsae.events.clustering import (
    ClusterConfig,
    DescriptorConfig,
    cluster_events,
    descriptors,
    progress_vectors,
    state_vectors,
    strip_vectors,
)
from eventsae.events.summary import PAPER_KEYFRAMES_PER_ROLLOUT
from eventsae.layout import FAILURES_FILE, RunLayout

if TYPE_CHECKING:
    from eventsae.events.encoders import VisualEncoder
    from eventsae.rollouts import Rollouts

log = logging.getLogger(__name__)


class EncoderConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: str = Field(default="efficientnet-lite0", description="a registered encoder (see eventsae.events.encoders)")
    options: dict[str, Any] = Field(default_factory=dict, description='e.g. {"image_size": 128} or {"path": "/models/siglip"}')


class EventsConfig(BaseModel):
    """Config of the ``events`` stage (paper tab:hparams-clustering defaults)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    offsets: list[int] = Field(default_factory=lambda: list(STRIP_OFFSETS), description="strip frame offsets")
    clip_radius: int = Field(default=8, ge=0, description="the clip shows frames t - r .. t + r")
    clip_fps: float = Field(default=8.0, gt=0)
    image_scale: int = Field(default=2, ge=1, description="nearest-neighbour upscaling of bundle images")
    write_bundles: bool = True
    encoder: EncoderConfig = Field(default_factory=EncoderConfig)
    batch_size: int = Field(default=64, ge=1, description="frames per encoder call")
    descriptor: DescriptorConfig = Field(default_factory=DescriptorConfig)
    clustering: ClusterConfig = Field(default_factory=ClusterConfig)
    episodes: Literal["all", "success", "failure"] = Field(default="all", description="which rollouts feed the clusters")
    terminal: Literal["exclude", "keep"] = Field(default="exclude", description=(
        "the episode's last step (AWE's forced endpoint): exclude it before bundling and clustering, or keep it as an "
        "event (the earlier behaviour)"))
    figure: bool = True
    skip_damaged: bool = Field(default=False, description=(
        "leave out episodes whose frames cannot be read (listed as failed_episodes in COMPLETE.json and failures.json) "
        "instead of refusing the stage, naming the file"))


# columns of clusters.parquet, in this order (those the keyframes carry)
_EVENT_COLUMNS = ["episode", "task", "instruction", "success", "t", "rank", "T", "progress", "cluster", "recurring",
                  "bundle", "ee_x", "ee_y", "ee_z", "gripper", "gripper_action", "forced"]


def run_events(run_dir: Path, config: EventsConfig | None = None) -> dict[str, Any]:
    """Run the ``events`` stage on a run directory; returns the completion summary."""
    from eventsae import rundir
    from eventsae.events.encoders import make_encoder
    from eventsae.io import atomic_write_json
    from eventsae.rollouts import Rollouts
    from eventsae.rundir import RunDirError, is_complete, mark_complete, prepare_stage, read_marker

    config = config or EventsConfig()
    run_dir = Path(run_dir)
    lay = RunLayout(run_dir)
    sdir = lay.events_stage("events")
    kf_path = lay.keyframes
    if not kf_path.exists():
        raise RunDirError(f"{kf_path} does not exist; run `eventsae keyframes --run {run_dir}` first")
    rundir.require_complete(lay.events_stage("keyframes"), f"`eventsae keyframes --run {run_dir}`", if_started=True)
    prepare_stage(sdir, config.model_dump(), ignore_keys=("batch_size", "skip_damaged"))
    if is_complete(sdir):
        log.info("events: %s is complete, skipping", sdir)
        return read_marker(sdir)
    reopened = rundir.reopen_stage(sdir, [lay.clusters, lay.cluster_table, lay.descriptors, lay.event_stats])
    if reopened:
        log.warning("events: clustered again: %s", reopened)
    out = lay.events
    kf_all = _read_keyframes(kf_path, config)
    kf, n_endpoints = _event_keyframes(kf_all, config)
    if kf.empty:
        raise RunDirError(f"{kf_path}: every keyframe of the {config.episodes!r} episodes is an episode's last step "
                          "(terminal='exclude' leaves those out); the rollouts hold no kinematic keyframe")
    rollouts = Rollouts.open(run_dir)
    encoder = make_encoder(config.encoder.name, **config.encoder.options)
    strips = _StripPass(run_dir, kf, config, _FrameQueue(encoder, config.batch_size))
    strips.run(rollouts)
    warnings, failures = strips.warnings, strips.failures
    if failures and not config.skip_damaged:
        atomic_write_json(sdir / FAILURES_FILE, {"failures": failures})
        more = f" and {len(failures) - 3} more" if len(failures) > 3 else ""
        raise RunDirError(f"{'; '.join(f['error'] for f in failures[:3])}{more} (under {rollouts.root / 'frames.zarr'}): "
                          "restore the recording, or run the events stage with --skip-damaged (events.skip_damaged) "
                          f"to leave {'it' if len(failures) == 1 else 'them'} out")
    if not strips.keep.any():
        atomic_write_json(sdir / FAILURES_FILE, {"failures": failures})
        raise RunDirError(f"{run_dir}: no episode's frames could be read; see {sdir / FAILURES_FILE}")
    frame_emb = strips.queue.embeddings()
    kf = cast(pd.DataFrame, kf[strips.keep]).reset_index(drop=True)
    strip_rows = strips.strip_rows[strips.keep]
    bundles = [b for b, k in zip(strips.bundles, strips.keep) if k]
    # the rollouts behind the clusters: every selected episode whose frames could be read, with or without events
    failed = {int(f["episode"]) for f in failures}
    ok = ~np.isin(np.asarray(kf_all["episode"], dtype=np.int64), np.asarray(sorted(failed), dtype=np.int64))
    task_episode = set(zip(np.asarray(kf_all["task"], dtype=str)[ok].tolist(), np.asarray(kf_all["episode"])[ok].tolist()))
    episodes_per_task: dict[str, int] = {}
    for task, _ in task_episode:
        episodes_per_task[task] = episodes_per_task.get(task, 0) + 1

    desc, events, table, cwarn = _describe_and_cluster(kf, frame_emb, strip_rows, config, kf_path, episodes_per_task)
    warnings.extend(cwarn)
    events["bundle"] = bundles
    events = cast(pd.DataFrame, events[[c for c in _EVENT_COLUMNS if c in events.columns]])
    _write_clusters(lay, events, table, desc, config.write_bundles)
    stats = _write_stats(run_dir, lay, events, table, rollouts, config.figure, episodes_per_task, n_endpoints)
    atomic_write_json(sdir / "warnings.json", {"warnings": warnings})
    atomic_write_json(sdir / FAILURES_FILE, {"failures": failures})
    summary = {"events": int(len(events)), "episodes": int(stats["episodes"]), "clusters": int(len(table)),
               "recurring": int(table["recurring"].sum()) if len(table) else 0, "encoder": encoder.name,  # pyright: ignore[reportArgumentType]
               "source": stats["source"], "suite": stats["suite"],
               "keyframes_per_rollout": float(stats["keyframes_per_rollout"]),
               "paper_keyframes_per_rollout": PAPER_KEYFRAMES_PER_ROLLOUT,
               "endpoints_excluded": int(stats["endpoints_excluded"]), "terminal_events": int(stats["terminal_events"]),
               "terminal_clusters": int(stats["terminal_clusters"]),
               "recurring_near_end": float(stats["recurring_near_end"]),
               "failed_episodes": [f["episode"] for f in failures], "warnings": len(warnings)}
    mark_complete(sdir, summary, outputs=[lay.clusters, lay.cluster_table, lay.descriptors, lay.event_stats],
                  inputs=[kf_path, rollouts.root / "frames.zarr"])  # frames restored later: clustered again
    log.info("events: %d events (%.2f per rollout; the paper: %s), %d clusters (%d recurring), %d terminal-step events "
             "-> %s", summary["events"], summary["keyframes_per_rollout"], PAPER_KEYFRAMES_PER_ROLLOUT,
             summary["clusters"], summary["recurring"], summary["terminal_events"], out)
    return summary


def _read_keyframes(kf_path: Path, config: EventsConfig) -> pd.DataFrame:
    """The keyframes of the episodes ``config.episodes`` selects, sorted by (task, episode, t)."""
    from eventsae.rundir import RunDirError

    kf = pd.read_parquet(kf_path)
    if config.episodes != "all":
        kf = cast(pd.DataFrame, kf[kf["success"] == (config.episodes == "success")])
    if kf.empty:
        raise RunDirError(f"{kf_path}: no keyframes among the {config.episodes!r} episodes")
    return kf.sort_values(["task", "episode", "t"], kind="stable").reset_index(drop=True)


def _event_keyframes(kf: pd.DataFrame, config: EventsConfig) -> tuple[pd.DataFrame, int]:
    """(the keyframes that become events, how many episode endpoints were left out).

    An endpoint is a keyframe at the episode's last step, t = T - 1 (the ``endpoint`` column of keyframes.parquet;
    computed from t and T for tables written before it existed).
    """
    if config.terminal == "keep":
        return kf, 0
    end = (kf["t"].to_numpy() == kf["T"].to_numpy() - 1)
    return cast(pd.DataFrame, kf[~end]).reset_index(drop=True), int(end.sum())


class _FrameQueue:
    """Strip frames waiting for the encoder, embedded in whole batches of ``batch_size`` (the rest at the end)."""

    def __init__(self, encoder: VisualEncoder, batch_size: int) -> None:
        self.encoder = encoder
        self.batch_size = batch_size
        self.buffer: list[np.ndarray] = []
        self.buffered = 0
        self.chunks: list[np.ndarray] = []

    def add(self, frames: np.ndarray) -> None:
        self.buffer.append(frames)
        self.buffered += len(frames)
        if self.buffered >= self.batch_size:
            self.flush()

    def flush(self, final: bool = False) -> None:
        """Embed the buffered frames in whole batches (all of them when final)."""
        from eventsae.events.encoders import encode_batched

        if not self.buffer:
            return
        frames = np.concatenate(self.buffer)
        take = len(frames) if final else (len(frames) // self.batch_size) * self.batch_size
        if take:
            self.chunks.append(encode_batched(self.encoder, frames[:take], self.batch_size))
        self.buffer = [frames[take:]] if take < len(frames) else []
        self.buffered = len(frames) - take

    def embeddings(self) -> np.ndarray:
        """[frames queued, dim]: the embeddings in the order the frames were queued."""
        return np.concatenate(self.chunks) if self.chunks else np.zeros((0, self.encoder.dim), dtype=np.float32)


class _StripPass:
    """Keyframe bundles and strip frames, episode by episode; one embedding per distinct (episode, frame).

    After :meth:`run`: ``strip_rows`` [keyframes, offsets] rows of the queue's embeddings,
    ``bundles`` each keyframe's bundle folder (relative to ``<run>/events``), ``keep``
    False for the keyframes of episodes whose frames could not be read (see ``failures``).
    """

    def __init__(self, run_dir: Path, kf: pd.DataFrame, config: EventsConfig, queue: _FrameQueue) -> None:
        self.run_dir = run_dir
        self.out = RunLayout(run_dir).events
        self.kf = kf
        self.config = config
        self.offsets = np.asarray(config.offsets, dtype=np.int64)
        self.span = int(self.offsets.max() - self.offsets.min() + 1)
        self.queue = queue
        self.warnings: list[str] = []
        self.failures: list[dict[str, Any]] = []
        self.frame_rows: dict[tuple[int, int], int] = {}  # (episode, frame) -> row of the queue's embeddings
        self.n_queued = 0
        self.strip_rows = np.zeros((len(kf), len(self.offsets)), dtype=np.int64)
        self.keep = np.ones(len(kf), dtype=bool)
        self.bundles = [""] * len(kf)

    def run(self, rollouts: Rollouts) -> None:
        from rich.progress import Progress

        groups = list(self.kf.groupby("episode", sort=False).indices.items())
        with Progress(transient=True) as progress:
            bar = progress.add_task("keyframe bundles + strip embeddings", total=len(groups))
            for e, idx in groups:
                self._episode(rollouts, e, idx)
                progress.advance(bar)
            self.queue.flush(final=True)

    def _episode(self, rollouts: Rollouts, e: Any, idx: np.ndarray) -> None:
        ep = self.kf.iloc[idx]
        T = int(ep["T"].iloc[0])
        frames = self._frames(rollouts, e, T)
        if frames is None:
            self.keep[idx] = False
            return
        if T < self.span:
            self.warnings.append(f"episode {e}: {T} steps, fewer than the strip's {self.span}; strip frames are clamped (repeated)")
        new = []
        for r, row in zip(idx, ep.itertuples(index=False)):
            si = strip_indices(row.t, T, self.offsets)
            for c, f in enumerate(si.tolist()):
                key = (int(e), f)
                if key not in self.frame_rows:
                    self.frame_rows[key] = self.n_queued
                    self.n_queued += 1
                    new.append(f)
                self.strip_rows[r, c] = self.frame_rows[key]
            self._bundle(r, row, frames)
        if new:
            self.queue.add(frames[np.asarray(new)])

    def _frames(self, rollouts: Rollouts, e: Any, T: int) -> np.ndarray | None:
        """Episode e's T frames, or None (recorded in ``failures``) when they are missing or corrupt."""
        try:
            frames = rollouts.frames(int(e))
            if len(frames) != T:
                raise ValueError(f"episode {e}: {len(frames)} frames recorded but {T} steps")
        except Exception as exc:  # missing or corrupt frames of one episode: record and go on
            msg = str(exc) if isinstance(exc, ValueError) else f"episode {e}: frames unreadable ({type(exc).__name__}: {exc})"
            self.failures.append({"episode": int(e), "error": msg})
            log.warning("events: %s", msg)
            return None
        return frames

    def _bundle(self, r: int, row: Any, frames: np.ndarray) -> None:
        """Keyframe r's bundle folder, written unless bundles are off or it is complete."""
        config = self.config
        bdir = bundle_dir(self.run_dir, row.task, row.episode, row.t)
        self.bundles[r] = str(bdir.relative_to(self.out))
        if config.write_bundles and not bundle_complete(bdir):
            meta = {"task": row.task, "instruction": row.instruction, "episode": int(row.episode),
                    "success": bool(row.success), "rank": int(row.rank), "progress": float(row.progress)}
            write_bundle(bdir, frames, row.t, meta, offsets=config.offsets, clip_radius=config.clip_radius,
                         fps=config.clip_fps, scale=config.image_scale)


def _describe_and_cluster(kf: pd.DataFrame, frame_emb: np.ndarray, strip_rows: np.ndarray, config: EventsConfig,
                          kf_path: Path, episodes_per_task: dict[str, int] | None = None,
                          ) -> tuple[np.ndarray, pd.DataFrame, pd.DataFrame, list[str]]:
    """(descriptors, events, cluster table, warnings): each keyframe's descriptor and its task-local cluster."""
    from eventsae.rundir import RunDirError

    dcfg = config.descriptor
    missing = [c for c in dcfg.state_columns if c not in kf.columns]
    if missing:
        raise RunDirError(f"{kf_path} lacks the state columns {missing}")
    v = strip_vectors(frame_emb[strip_rows], dcfg.strip_pooling)
    s = state_vectors(kf[dcfg.state_columns].to_numpy(dtype=np.float64), kf["task"].to_numpy(), dcfg.state_transform)
    p = progress_vectors(kf["progress"].to_numpy(), dcfg.progress_encoding)
    desc = descriptors(v, s, p, dcfg)
    events, table, cwarn = cluster_events(kf, desc, config.clustering, episodes_per_task=episodes_per_task)
    return desc, events, table, cwarn


def _write_clusters(lay: RunLayout, events: pd.DataFrame, table: pd.DataFrame, desc: np.ndarray,
                    write_bundles: bool) -> None:
    """clusters.parquet, cluster_table.parquet/.csv, descriptors.npy, and each bundle's cluster in its meta.json."""
    from eventsae.io import atomic_write_bytes, atomic_write_json, atomic_write_parquet, atomic_write_text
    from eventsae.rundir import read_json

    out = lay.events
    atomic_write_parquet(lay.clusters, events)
    atomic_write_parquet(lay.cluster_table, table)
    atomic_write_text(out / "cluster_table.csv", table.to_csv(index=False))
    buf = io.BytesIO()
    np.save(buf, desc.astype(np.float32))
    atomic_write_bytes(lay.descriptors, buf.getvalue())

    if write_bundles:  # give each bundle its cluster
        row: Any  # a row namedtuple of events' columns
        for row in events.itertuples(index=False):
            mp = out / row.bundle / "meta.json"
            if mp.exists():
                meta = read_json(mp)
                meta.update(cluster=row.cluster, recurring=bool(row.recurring))
                atomic_write_json(mp, meta)


def _write_stats(run_dir: Path, lay: RunLayout, events: pd.DataFrame, table: pd.DataFrame, rollouts: Rollouts,
                 figure: bool, episodes_per_task: dict[str, int], endpoints_excluded: int) -> dict[str, Any]:
    """event_stats.csv/.md, event_stats_by_task.csv and (when figure) cluster_space.png; returns the event_stats row."""
    from eventsae.events.summary import cluster_space_figure, event_stats, event_stats_by_task, run_source
    from eventsae.io import atomic_write_text, markdown_table

    out = lay.events
    source, suite = run_source(run_dir)
    stats = event_stats(events, table, sum(episodes_per_task.values()), source, suite,
                        endpoints_excluded=endpoints_excluded)
    atomic_write_text(lay.event_stats, stats.to_csv(index=False))
    atomic_write_text(out / "event_stats.md", markdown_table(stats, ".2f", right_align_numbers=True))
    atomic_write_text(out / "event_stats_by_task.csv",
                      event_stats_by_task(events, table, episodes_per_task).to_csv(index=False))
    if figure:
        steps = rollouts.steps(sorted(events["episode"].unique().tolist()))
        cluster_space_figure(events, steps, out / "cluster_space.png")
    return stats.to_dict("records")[0]
