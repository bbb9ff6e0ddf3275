"""The ``events`` stage: keyframe bundles, descriptors and task-local event clusters.

Reads ``<run>/events/keyframes.parquet`` (the ``keyframes`` stage) and the recorded frames,
and writes under ``<run>/events/``:

    bundles/<task>/ep<episode>_t<t>/   strip.png, clip.gif, meta.json (see bundles.py)
    clusters.parquet                   one row per keyframe event: episode, task, t, rank,
                                       cluster ("<task>/cNN"), recurring, bundle, ...
    cluster_table.parquet / .csv       one row per cluster: n_events, n_episodes, coverage, recurring
    descriptors.npy                    float32 [events, d], rows in clusters.parquet order
    event_stats.csv / .md              tab:event-stats row of this run (source policy, suite)
    event_stats_by_task.csv
    cluster_space.png                  fig:cluster-space
    stages/events/                     config.json, warnings.json, failures.json, COMPLETE.json
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Literal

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
from eventsae.layout import RunLayout

log = logging.getLogger(__name__)


class EncoderConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field("efficientnet-lite0", description="a registered encoder (see eventsae.events.encoders)")
    options: dict[str, Any] = Field(default_factory=dict, description='e.g. {"image_size": 128} or {"path": "/models/siglip"}')


class EventsConfig(BaseModel):
    """Config of the ``events`` stage (paper tab:hparams-clustering defaults)."""

    model_config = ConfigDict(extra="forbid")

    offsets: list[int] = Field(default_factory=lambda: list(STRIP_OFFSETS), description="strip frame offsets")
    clip_radius: int = Field(8, ge=0, description="the clip shows frames t - r .. t + r")
    clip_fps: float = Field(8.0, gt=0)
    image_scale: int = Field(2, ge=1, description="nearest-neighbour upscaling of bundle images")
    write_bundles: bool = True
    encoder: EncoderConfig = Field(default_factory=EncoderConfig)
    batch_size: int = Field(64, ge=1, description="frames per encoder call")
    descriptor: DescriptorConfig = Field(default_factory=DescriptorConfig)
    clustering: ClusterConfig = Field(default_factory=ClusterConfig)
    episodes: Literal["all", "success", "failure"] = Field("all", description="which rollouts feed the clusters")
    figure: bool = True


def run_events(run_dir: Path, config: EventsConfig | None = None) -> dict[str, Any]:
    """Run the ``events`` stage on a run directory; returns the completion summary."""
    from rich.progress import Progress

    from eventsae.events.encoders import encode_batched, make_encoder
    from eventsae.events.summary import cluster_space_figure, event_stats, event_stats_by_task, run_source
    from eventsae.io import atomic_write_parquet, markdown_table
    from eventsae.rollouts import Rollouts
    from eventsae.rundir import (
        RunDirError,
        atomic_write_bytes,
        atomic_write_json,
        atomic_write_text,
        is_complete,
        mark_complete,
        prepare_stage,
        read_json,
    )

    config = config or EventsConfig()
    run_dir = Path(run_dir)
    lay = RunLayout(run_dir)
    sdir = lay.events_stage("events")
    kf_path = lay.keyframes
    if not kf_path.exists():
        raise RunDirError(f"{kf_path} does not exist; run `eventsae keyframes --run {run_dir}` first")
    prepare_stage(sdir, config.model_dump(), ignore_keys=("batch_size",))
    if is_complete(sdir):
        log.info("events: %s is complete, skipping", sdir)
        return read_json(sdir / "COMPLETE.json")
    out = lay.events
    kf = pd.read_parquet(kf_path)
    if config.episodes != "all":
        kf = kf[kf["success"] == (config.episodes == "success")]
    if kf.empty:
        raise RunDirError(f"{kf_path}: no keyframes among the {config.episodes!r} episodes")
    kf = kf.sort_values(["task", "episode", "t"], kind="stable").reset_index(drop=True)
    rollouts = Rollouts.open(run_dir)
    offsets = np.asarray(config.offsets, dtype=np.int64)
    span = int(offsets.max() - offsets.min() + 1)
    warnings: list[str] = []
    failures: list[dict[str, Any]] = []
    encoder = make_encoder(config.encoder.name, **config.encoder.options)

    # frames of every strip, embedded in batches; one embedding per distinct (episode, frame)
    frame_rows: dict[tuple[int, int], int] = {}  # (episode, frame) -> row of frame_emb
    n_queued = 0
    buffer: list[np.ndarray] = []
    buffered = 0
    chunks: list[np.ndarray] = []
    strip_rows = np.zeros((len(kf), len(offsets)), dtype=np.int64)
    keep = np.ones(len(kf), dtype=bool)
    bundles = [""] * len(kf)

    def flush(final: bool = False) -> None:
        """Embed the buffered frames in whole batches (all of them when final)."""
        nonlocal buffer, buffered
        if not buffer:
            return
        frames = np.concatenate(buffer)
        take = len(frames) if final else (len(frames) // config.batch_size) * config.batch_size
        if take:
            chunks.append(encode_batched(encoder, frames[:take], config.batch_size))
        buffer = [frames[take:]] if take < len(frames) else []
        buffered = len(frames) - take

    groups = list(kf.groupby("episode", sort=False).indices.items())
    with Progress(transient=True) as progress:
        bar = progress.add_task("keyframe bundles + strip embeddings", total=len(groups))
        for e, idx in groups:
            ep = kf.iloc[idx]
            T = int(ep["T"].iloc[0])
            try:
                frames = rollouts.frames(int(e))
                if len(frames) != T:
                    raise ValueError(f"episode {e}: {len(frames)} frames recorded but {T} steps")
            except Exception as exc:  # missing or corrupt frames of one episode: record and go on
                msg = str(exc) if isinstance(exc, ValueError) else f"episode {e}: frames unreadable ({type(exc).__name__}: {exc})"
                failures.append({"episode": int(e), "error": msg})
                log.warning("events: %s", msg)
                keep[idx] = False
                progress.advance(bar)
                continue
            if T < span:
                warnings.append(f"episode {e}: {T} steps, fewer than the strip's {span}; strip frames are clamped (repeated)")
            new = []
            for r, row in zip(idx, ep.itertuples(index=False)):
                si = strip_indices(row.t, T, offsets)
                for c, f in enumerate(si.tolist()):
                    key = (int(e), f)
                    if key not in frame_rows:
                        frame_rows[key] = n_queued
                        n_queued += 1
                        new.append(f)
                    strip_rows[r, c] = frame_rows[key]
                bdir = bundle_dir(run_dir, row.task, row.episode, row.t)
                bundles[r] = str(bdir.relative_to(out))
                if config.write_bundles and not bundle_complete(bdir):
                    meta = {"task": row.task, "instruction": row.instruction, "episode": int(row.episode),
                            "success": bool(row.success), "rank": int(row.rank), "progress": float(row.progress)}
                    write_bundle(bdir, frames, row.t, meta, offsets=config.offsets, clip_radius=config.clip_radius,
                                 fps=config.clip_fps, scale=config.image_scale)
            if new:
                buffer.append(frames[np.asarray(new)])
                buffered += len(new)
                if buffered >= config.batch_size:
                    flush()
            progress.advance(bar)
        flush(final=True)
    if not keep.any():
        atomic_write_json(sdir / "failures.json", {"failures": failures})
        raise RunDirError(f"{run_dir}: no episode's frames could be read; see {sdir / 'failures.json'}")
    frame_emb = np.concatenate(chunks) if chunks else np.zeros((0, encoder.dim), dtype=np.float32)
    kf = kf[keep].reset_index(drop=True)
    strip_rows = strip_rows[keep]
    bundles = [b for b, k in zip(bundles, keep) if k]

    dcfg = config.descriptor
    missing = [c for c in dcfg.state_columns if c not in kf.columns]
    if missing:
        raise RunDirError(f"{kf_path} lacks the state columns {missing}")
    v = strip_vectors(frame_emb[strip_rows], dcfg.strip_pooling)
    s = state_vectors(kf[dcfg.state_columns].to_numpy(dtype=np.float64), kf["task"].to_numpy(), dcfg.state_transform)
    p = progress_vectors(kf["progress"].to_numpy(), dcfg.progress_encoding)
    desc = descriptors(v, s, p, dcfg)
    events, table, cwarn = cluster_events(kf, desc, config.clustering)
    warnings.extend(cwarn)
    events["bundle"] = bundles

    cols = ["episode", "task", "instruction", "success", "t", "rank", "T", "progress", "cluster", "recurring", "bundle",
            "ee_x", "ee_y", "ee_z", "gripper", "gripper_action"]
    events = events[[c for c in cols if c in events.columns]]
    atomic_write_parquet(lay.clusters, events)
    atomic_write_parquet(lay.cluster_table, table)
    atomic_write_text(out / "cluster_table.csv", table.to_csv(index=False))
    import io

    buf = io.BytesIO()
    np.save(buf, desc.astype(np.float32))
    atomic_write_bytes(lay.descriptors, buf.getvalue())

    if config.write_bundles:  # give each bundle its cluster
        for row in events.itertuples(index=False):
            mp = out / row.bundle / "meta.json"
            if mp.exists():
                meta = read_json(mp)
                meta.update(cluster=row.cluster, recurring=bool(row.recurring))
                atomic_write_json(mp, meta)

    source, suite = run_source(run_dir)
    eps_per_task = events.groupby("task")["episode"].nunique().to_dict()
    stats = event_stats(events, table, events["episode"].nunique(), source, suite)
    atomic_write_text(lay.event_stats, stats.to_csv(index=False))
    atomic_write_text(out / "event_stats.md", markdown_table(stats, ".2f", right_align_numbers=True))
    atomic_write_text(out / "event_stats_by_task.csv", event_stats_by_task(events, table, eps_per_task).to_csv(index=False))
    if config.figure:
        steps = rollouts.steps(sorted(events["episode"].unique().tolist()))
        cluster_space_figure(events, steps, out / "cluster_space.png")
    atomic_write_json(sdir / "warnings.json", {"warnings": warnings})
    atomic_write_json(sdir / "failures.json", {"failures": failures})
    summary = {"events": int(len(events)), "episodes": int(events["episode"].nunique()), "clusters": int(len(table)),
               "recurring": int(table["recurring"].sum()) if len(table) else 0, "encoder": encoder.name,
               "source": source, "suite": suite, "failed_episodes": [f["episode"] for f in failures],
               "warnings": len(warnings)}
    mark_complete(sdir, summary)
    log.info("events: %d events, %d clusters (%d recurring) -> %s", summary["events"], summary["clusters"], summary["recurring"], out)
    return summary
