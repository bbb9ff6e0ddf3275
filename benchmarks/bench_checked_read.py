"""Cost of refusing missing chunks: block reads through ``rundir.checked_read`` against zarr alone, side by side.

    python benchmarks/bench_checked_read.py [--rows 400000] [--dim 128] [--block 4096]

Each read first checks that the chunk files of its rows exist (one ``os.path.exists`` per chunk); the baseline
is the same slices read straight from the zarr array. Prints the best of 7 passes of each, interleaved.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import zarr

from eventsae.rundir import ZARR_CONFIG, checked_read


def best_of(f, n: int = 7) -> float:
    best = float("inf")
    for _ in range(n):
        t0 = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", type=int, default=400_000)
    ap.add_argument("--dim", type=int, default=128)
    ap.add_argument("--block", type=int, default=4096)
    ap.add_argument("--chunk", type=int, default=8192)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rows.zarr"
        arr = zarr.create_array(path, shape=(args.rows, args.dim), chunks=(args.chunk, args.dim), dtype="float16",
                                config=ZARR_CONFIG)
        arr[:] = np.random.default_rng(0).standard_normal((args.rows, args.dim)).astype(np.float16)
        r = zarr.open_array(path, mode="r")
        blocks = [slice(s, min(s + args.block, args.rows)) for s in range(0, args.rows, args.block)]
        plain = best_of(lambda: [r[b] for b in blocks])
        checked = best_of(lambda: [checked_read(r, path, b) for b in blocks])
    print(f"{len(blocks)} reads of {args.block} rows x {args.dim} float16 (chunks of {args.chunk} rows)")
    print(f"zarr alone (baseline)   {1e3 * plain:8.1f} ms")
    print(f"checked_read            {1e3 * checked:8.1f} ms   {checked / plain:.3f}x the baseline")


if __name__ == "__main__":
    main()
