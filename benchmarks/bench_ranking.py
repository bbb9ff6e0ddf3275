"""Benchmark: event-aligned / window-mean / task-mean scoring over every feature and event.

Default scale: m = 32,768 features, 20,000 events (1,000 episodes x 80 steps, 20
events per episode, 4 tasks x 10 clusters), codes stored as zarr on disk with
~128 active features per step (SAE codes are sparse). Compared, in the same run:

* fast   ``eventsae.ranking.scoring.score_features``: tiles of (episodes, 4096 features),
         vectorised over every event and feature of a tile; run with 1 and 2 threads
         (feature blocks in parallel), the faster is used for the ratio;
* loop   a plain numpy loop over features (per feature: gather its event windows,
         centre, project on the three templates, clamp, group means) - the obvious
         implementation. It is timed on the first ``--loop-features`` features with the
         tiles already in memory and extrapolated linearly to m; the full read time
         of the codes (measured separately) is added to it.

The loop's scores on its subset are checked against the fast path's.

    PYTHONPATH=src .venv/bin/python benchmarks/bench_ranking.py [--small]
"""

from __future__ import annotations

import argparse
import resource
import shutil
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pandas as pd
import zarr

from eventsae import rundir
from eventsae.io import atomic_write_npz, atomic_write_parquet
from eventsae.ranking.codes import CodesStore
from eventsae.ranking.scoring import prepare_events, score_features, templates
from eventsae.rundir import ZARR_CONFIG


def generate(path: Path, n_eps: int, T: int, m: int, active: int, ev_per_ep: int, dtype: str, seed: int = 0) -> pd.DataFrame:
    """Write a codes folder in the layout of eventsae.ranking.codes and return the events table."""
    import pyarrow as pa

    rng = np.random.default_rng(seed)
    n = n_eps * T
    path.mkdir(parents=True, exist_ok=True)
    arr = zarr.create_array(path / "codes.zarr", shape=(n, m), chunks=(512, 4096), dtype=dtype, fill_value=0,
                            config=ZARR_CONFIG)
    fire = np.zeros(m, bool)
    for s in range(0, n, 512):
        e = min(s + 512, n)
        block = np.zeros((e - s, m), dtype)
        cols = rng.integers(0, m, size=(e - s, active))
        block[np.arange(e - s)[:, None], cols] = rng.gamma(2.0, 0.5, size=(e - s, active)).astype(dtype)
        fire[np.unique(cols)] = True
        arr[s:e] = block
    starts = np.arange(n_eps) * T
    ep = pd.DataFrame({"episode": np.arange(n_eps), "start": starts, "length": T, "n_rows_used": 0, "n_rows_dropped": 0,
                       "n_steps_filled": 0})
    atomic_write_parquet(path / "episodes.parquet", pa.Table.from_pandas(ep, preserve_index=False))
    atomic_write_parquet(path / "index.parquet", pa.table({"row": np.arange(n), "episode": np.repeat(np.arange(n_eps), T),
                                                     "t": np.tile(np.arange(T), n_eps)}))
    atomic_write_npz(path / "features.npz", n_episodes_firing=fire.astype(np.int32), alive=fire)
    rundir.mark_complete(path, {})
    tasks = np.arange(n_eps) % 4
    rows = []
    for e in range(n_eps):
        for t in np.sort(rng.choice(T, ev_per_ep, replace=False)):
            rows.append((e, f"task{tasks[e]}", int(t), f"task{tasks[e]}-c{int(rng.integers(0, 10))}", True))
    return pd.DataFrame(rows, columns=["episode", "task", "t", "cluster", "recurring"])


class FeatureSlice:
    """Features [f0, f1) of a CodesStore, with the interface score_features reads."""

    def __init__(self, codes: CodesStore, f0: int, f1: int):
        self.codes, self.f0, self.f1 = codes, f0, f1
        self.n_steps, self.n_features, self.episodes, self.path = codes.n_steps, f1 - f0, codes.episodes, codes.path

    def read(self, start, stop, a=0, b=None):
        return self.codes.read(start, stop, self.f0 + a, self.f0 + (self.n_features if b is None else b))


def loop_scores(codes, prep, w: int, n_feat: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Plain per-feature loop on features [0, n_feat): returns (A, B, seconds of compute)."""
    q = templates(w)
    blocks = [codes.read(s0, s1, 0, n_feat) for s0, s1 in prep.blocks]
    tile = np.concatenate(blocks)  # all steps of the subset, in memory
    rows = prep.rows
    g = prep.table["g"].to_numpy()
    g_starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
    g_cnt = prep.group_count.astype(np.float64)
    r_of = prep.group_cluster
    order = np.argsort(r_of, kind="stable")
    r_starts = np.flatnonzero(np.r_[True, r_of[order][1:] != r_of[order][:-1]])
    n_eps_r = prep.clusters["n_episodes"].to_numpy()
    A = np.zeros((len(prep.clusters), n_feat))
    B = np.zeros_like(A)
    t0 = time.perf_counter()
    for f in range(n_feat):
        col = tile[:, f]
        win = col[rows].astype(np.float64)  # [n_ev, L]
        centred = win - win.mean(axis=1, keepdims=True)
        s = np.maximum(centred @ q.T, 0.0)  # [n_ev, 3]
        per_group = (np.add.reduceat(s, g_starts, axis=0) / g_cnt[:, None]).max(axis=1)
        per_group_b = np.add.reduceat(win.mean(axis=1), g_starts) / g_cnt
        A[:, f] = np.add.reduceat(per_group[order], r_starts) / n_eps_r
        B[:, f] = np.add.reduceat(per_group_b[order], r_starts) / n_eps_r
    return A, B, time.perf_counter() - t0


def interleaved(codes: CodesStore, events: pd.DataFrame, w: int, m: int, n_loop: int) -> None:
    prep = prepare_events(events, codes, w=w, block_steps=4096)
    tot = {"fast": 0.0, "loop": 0.0, "read": 0.0}
    ratios = []
    for f0 in range(0, m, 4096):
        view = FeatureSlice(codes, f0, min(f0 + 4096, m))
        t0 = time.perf_counter()
        s = score_features(view, prep, w=w, block_features=4096)
        fast = time.perf_counter() - t0
        A, _, loop = loop_scores(view, prep, w, n_loop)
        t0 = time.perf_counter()
        for s0, s1 in prep.blocks:
            view.read(s0, s1)
        read = time.perf_counter() - t0
        loop_full = loop * view.n_features / n_loop + read
        ratios.append(loop_full / fast)
        tot["fast"] += fast
        tot["loop"] += loop_full
        tot["read"] += read
        print(f"features [{f0}, {f0 + view.n_features}): fast {fast:.1f}s | loop {loop:.1f}s on {n_loop} -> "
              f"{loop_full:.1f}s with read {read:.1f}s | ratio {ratios[-1]:.1f}x | max|dA| {np.abs(A - s.A[:, :n_loop]).max():.1e}",
              flush=True)
    print(f"total: fast {tot['fast']:.1f}s, loop (extrapolated + read) {tot['loop']:.1f}s, read {tot['read']:.1f}s; "
          f"ratio of totals {tot['loop'] / tot['fast']:.1f}x, per-block ratios median {np.median(ratios):.1f}x "
          f"(min {min(ratios):.1f}x, max {max(ratios):.1f}x)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--small", action="store_true", help="m=4096, 2,000 events: a quick check")
    ap.add_argument("--loop-features", type=int, default=512)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float16"], help="codes dtype on disk")
    ap.add_argument("--trace-memory", action="store_true", help="rerun the fast path under tracemalloc for its peak")
    ap.add_argument("--interleaved", action="store_true",
                    help="per 4096-feature block: time fast, then the loop on 512 of its features, then a plain read "
                         "(pairs measured minutes apart on a loaded machine are not comparable)")
    ap.add_argument("--keep", type=Path, default=None, help="folder to keep (and reuse) the generated codes")
    args = ap.parse_args()
    m, n_eps, T, per_ep = (4096, 100, 80, 20) if args.small else (32768, 1000, 80, 20)
    w = 5
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_ranking_"))
    cpath = root / f"codes_m{m}_e{n_eps}_{args.dtype}"
    t0 = time.perf_counter()
    if rundir.marker(cpath).exists() and (cpath / "events.parquet").exists():
        events = pd.read_parquet(cpath / "events.parquet")
    else:
        if cpath.exists():
            shutil.rmtree(cpath)
        events = generate(cpath, n_eps, T, m, active=128, ev_per_ep=per_ep, dtype=args.dtype)
        events.to_parquet(cpath / "events.parquet")
    gen_s = time.perf_counter() - t0
    codes = CodesStore(cpath)
    print(f"codes: {codes.n_steps} steps x {m} features ({args.dtype} zarr, {sum(f.stat().st_size for f in (cpath / 'codes.zarr').rglob('*') if f.is_file()) / 1e6:.0f} MB on disk); "
          f"{len(events)} events; generated/loaded in {gen_s:.1f}s")

    if args.interleaved:
        interleaved(codes, events, w, m, args.loop_features)
        return
    t0 = time.perf_counter()
    for f0 in range(0, m, 4096):
        for s0 in range(0, codes.n_steps, 4096):
            codes.read(s0, min(s0 + 4096, codes.n_steps), f0, min(f0 + 4096, m))
    io_s = time.perf_counter() - t0
    print(f"read all codes once (decompress to float32 tiles): {io_s:.2f}s")

    prep = prepare_events(events, codes, w=w, block_steps=4096)
    times = {}
    for workers in (1, 2):
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t0 = time.perf_counter()
        s = score_features(codes, prep, w=w, block_features=4096, workers=workers)
        times[workers] = time.perf_counter() - t0
        rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        print(f"fast  score_features, {workers} thread(s): {times[workers]:.2f}s  "
              f"(process max RSS {rss1 / 1e3:.0f} MB, {rss0 / 1e3:.0f} MB before)")
    fast_s = min(times.values())
    if args.trace_memory:
        # Second run under tracemalloc (slower, so not timed): peak of numpy allocations.
        tracemalloc.start()
        score_features(codes, prep, w=w, block_features=4096, workers=2)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        print(f"      peak traced numpy memory during scoring: {peak / 1e6:.0f} MB "
              f"(score matrices A, B: {2 * s.A.nbytes / 1e6:.0f} MB float32 + float64 accumulators)")

    nf = min(args.loop_features, m)
    A, B, loop_s = loop_scores(codes, prep, w, nf)
    err = max(np.abs(A - s.A[:, :nf]).max(), np.abs(B - s.B[:, :nf]).max())
    loop_full = loop_s * m / nf + io_s
    print(f"loop  per-feature numpy loop: {loop_s:.2f}s for {nf} features -> {loop_s * m / nf:.1f}s extrapolated to {m} "
          f"+ {io_s:.1f}s read = {loop_full:.1f}s  (max |diff| vs fast on the subset: {err:.2e})")
    print(f"ratio loop / fast = {loop_full / fast_s:.1f}x")
    if args.keep is None:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()
