"""Rows of one site's activation store, streamed for SAE training and evaluation.

Episodes are split (seeded) into training and held-out episodes; the held-out rows
are the evaluation rows (FVE, L0). The calibration rows (inference threshold) are a
seeded sample of training blocks spread over the training episodes: a threshold
calibrated on the few held-out episodes of a small store followed their tasks, not
the store's (docs/sae.md, "Alive features"). Training rows come in shuffled groups: each epoch permutes the blocks
(contiguous runs of training rows, cut at the store's chunk boundaries, so that
each read decodes whole chunks), consecutive blocks
form a group of about ``shuffle_bytes``, and a group's rows are permuted. Batch
``b`` is rows ``[b*B, (b+1)*B)`` of that endless stream, so any batch can be
rebuilt from (seed, step) alone: a resumed run reads the same batches.

Peak memory: two groups (the current one and the one being prefetched) plus a
batch, independent of the store's size, besides O(n_episodes + n_rows /
block_rows) integers of bookkeeping.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow.parquet as pq

from eventsae.layout import episode_file
from eventsae.rundir import RunDirError, checked_read
from eventsae.store import ActivationStore, token_set_columns, token_set_mask


class SAEDataError(ValueError):
    """Activation rows that cannot be trained on (empty store, NaN rows, wrong dimension)."""


@dataclass(frozen=True)
class Span:
    """Rows [start, stop) of one episode, of which ``n`` pass the token-kind filter."""

    episode: int
    start: int
    stop: int
    n: int


@dataclass(frozen=True)
class Block:
    """Contiguous rows [start, stop) read at once; ``parts`` are its pieces per episode."""

    start: int
    stop: int
    n: int
    parts: tuple[Span, ...]


class SiteRows:
    """Training / calibration / evaluation rows of one store (see module docstring)."""

    def __init__(
        self,
        store: ActivationStore,
        *,
        token_kind: str | None = None,
        eval_fraction: float = 0.1,
        max_eval_rows: int = 200_000,
        block_rows: int | None = None,
        shuffle_bytes: int = 256 * 2**20,
        seed: int = 0,
        expected_dim: int | None = None,
    ):
        self.store = store
        self.path = Path(store.path)
        self.token_kind = token_kind
        self.seed = int(seed)
        self.dim = store.dim
        arr_path = self.path / "rows.zarr"
        if not arr_path.exists():
            raise SAEDataError(f"{self.path}: activation store of site {store.site} has no rows.zarr (empty store)")
        try:
            self._arr = store.rows_array()  # shape and dtype cross-checked against meta.json
        except RunDirError as exc:
            raise SAEDataError(str(exc)) from exc
        if expected_dim is not None and expected_dim != self.dim:
            raise SAEDataError(f"{self.path}: site {store.site} has dimension {self.dim}, expected {expected_dim}")
        # Reads are aligned to the store's chunks: each read costs about one chunk decode.
        self.chunk = int(self._arr.chunks[0])
        self.block_rows = max(self.chunk, (block_rows or self.chunk) // self.chunk * self.chunk)
        self._mask_cache: tuple[int, int, np.ndarray] | None = None
        episodes = store.episodes()
        if not episodes:
            raise SAEDataError(f"{self.path}: the activation store of site {store.site} is empty (no committed episodes)")
        spans = []
        for ep in episodes:
            md = pq.read_metadata(self.path / "index" / episode_file(ep)).metadata
            spans.append(self._span(ep, int(md[b"row_start"]), int(md[b"row_stop"])))
        spans.sort(key=lambda s: s.start)
        if spans[-1].stop > self._arr.shape[0]:
            raise SAEDataError(f"{self.path}: index names rows up to {spans[-1].stop}, rows.zarr has {self._arr.shape[0]}")
        self.episode_spans = spans
        total = sum(s.n for s in spans)
        if total == 0:
            what = f" of token kind {token_kind!r}" if token_kind else ""
            raise SAEDataError(f"{self.path}: the activation store of site {store.site} has no rows{what}")

        rng = np.random.default_rng([self.seed, 0x5AE])
        order = rng.permutation(len(spans))
        if len(spans) >= 2:
            n_hold = min(len(spans) - 1, max(1, round(eval_fraction * len(spans))))
            held = [spans[i] for i in order[:n_hold]]
            train = sorted((spans[i] for i in order[n_hold:]), key=lambda s: s.start)
        else:  # one episode: hold out its last rows
            s = spans[0]
            cut = s.start + max(1, int(round((1 - eval_fraction) * (s.stop - s.start))))
            train, held = [self._span(s.episode, s.start, cut)], [self._span(s.episode, cut, s.stop)]
        self.eval_spans = [s for s in self._cap(held, max_eval_rows) if s.n > 0]
        self.train_spans = [s for s in train if s.n > 0]
        self.n_train = sum(s.n for s in self.train_spans)
        if self.n_train == 0 or not self.eval_spans:
            raise SAEDataError(f"{self.path}: too few rows to hold out evaluation rows "
                               f"({total} rows in {len(spans)} episodes)")
        self.n_eval = sum(s.n for s in self.eval_spans)
        self.blocks = self.make_blocks(self.train_spans, self.block_rows)
        self.calib_spans = self._calibration_spans(max_eval_rows)
        self.n_calib = sum(s.n for s in self.calib_spans)
        self.group_rows = max(1, shuffle_bytes // (4 * self.dim))
        self._epoch_cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._groups: dict[tuple[int, int], np.ndarray] = {}
        self._pool: ThreadPoolExecutor | None = None
        self._pending: dict[tuple[int, int], Future] = {}

    # ---- spans and raw reads -------------------------------------------------

    def _kind_mask(self, episode: int, start: int, stop: int) -> np.ndarray:
        """Boolean mask over rows [start, stop) of ``episode`` (all True without a filter)."""
        if self.token_kind is None:
            return np.ones(stop - start, dtype=bool)
        cached = self._mask_cache  # read once: the prefetch thread may replace it
        if cached is None or cached[0] != episode:
            path = self.path / "index" / episode_file(episode)
            cols = ["row"] + [c for c in token_set_columns(self.token_kind) if c in pq.read_schema(path).names]
            t = pq.read_table(path, columns=cols)
            rows = t.column("row").to_numpy()
            mask = token_set_mask(t, self.token_kind, where=str(path))
            order = np.argsort(rows, kind="stable")
            cached = (episode, int(rows.min()) if rows.size else 0, np.asarray(mask[order]))
            self._mask_cache = cached
        _, first, mask = cached
        return mask[start - first: stop - first]

    def _span(self, episode: int, start: int, stop: int) -> Span:
        n = stop - start if self.token_kind is None else int(self._kind_mask(episode, start, stop).sum())
        return Span(episode, start, stop, n)

    @staticmethod
    def _cap(spans: list[Span], max_rows: int) -> list[Span]:
        out, n = [], 0
        for s in spans:
            if n >= max_rows:
                break
            out.append(s)
            n += s.n
        return sorted(out, key=lambda s: s.start)

    def _calibration_spans(self, max_rows: int) -> list[Span]:
        """Training rows of whole blocks drawn in a seeded order until ``max_rows`` are reached
        (every training row when there are fewer), sorted by start."""
        order = np.random.default_rng([self.seed, 0xCA1]).permutation(len(self.blocks))
        out, n = [], 0
        for i in order:
            if n >= max_rows:
                break
            out.extend(self.blocks[i].parts)
            n += self.blocks[i].n
        return sorted((s for s in out if s.n), key=lambda s: s.start)

    def make_blocks(self, spans: list[Span], max_rows: int) -> list[Block]:
        """Cut spans (sorted by start) into reads: adjacent spans merge into runs, and a run is
        cut at chunk boundaries into blocks of at most ``max_rows`` rows (a multiple of the chunk)."""
        runs: list[list[Span]] = []
        for s in spans:
            if runs and runs[-1][-1].stop == s.start:
                runs[-1].append(s)
            else:
                runs.append([s])
        n_chunks = max(1, max_rows // self.chunk)
        out: list[Block] = []
        for run in runs:
            i, pos, stop = 0, run[0].start, run[-1].stop
            while pos < stop:
                cut = min(stop, (pos // self.chunk + n_chunks) * self.chunk)
                parts = []
                while i < len(run) and run[i].start < cut:
                    sp = run[i]
                    lo, hi = max(pos, sp.start), min(cut, sp.stop)
                    parts.append(sp if (lo, hi) == (sp.start, sp.stop) else self._span(sp.episode, lo, hi))
                    if sp.stop <= cut:
                        i += 1
                    else:
                        break
                n = sum(p.n for p in parts)
                if n:
                    out.append(Block(pos, cut, n, tuple(parts)))
                pos = cut
        return out

    def read_block(self, b: Block) -> tuple[np.ndarray, np.ndarray]:
        """(episode of each selected row [n], selected rows float32 [n, d]); error on NaN/inf."""
        rows = np.asarray(checked_read(self._arr, self.path / "rows.zarr", slice(b.start, b.stop)), dtype=np.float32)
        if len(b.parts) == 1 and b.parts[0].start == b.start and b.parts[0].stop == b.stop and self.token_kind is None:
            episodes = np.full(len(rows), b.parts[0].episode, dtype=np.int64)
            index = np.arange(b.start, b.stop)
        else:
            keep = np.zeros(b.stop - b.start, dtype=bool)
            ep_of = np.full(b.stop - b.start, -1, dtype=np.int64)
            for p in b.parts:
                keep[p.start - b.start:p.stop - b.start] = self._kind_mask(p.episode, p.start, p.stop)
                ep_of[p.start - b.start:p.stop - b.start] = p.episode
            rows, episodes, index = rows[keep], ep_of[keep], np.arange(b.start, b.stop)[keep]
        finite = np.isfinite(rows).all(axis=1)
        if not finite.all():
            bad = int(index[np.flatnonzero(~finite)[0]])
            raise SAEDataError(
                f"{self.path}: rows [{b.start}, {b.stop}) of site {self.store.site} hold NaN or inf "
                f"(first at row {bad}, episode {int(episodes[np.flatnonzero(~finite)[0]])}); re-record this site"
            )
        return episodes, rows

    def read_span(self, s: Span) -> np.ndarray:
        """The selected rows of one span as float32 [s.n, d]."""
        return self.read_block(Block(s.start, s.stop, s.n, (s,)))[1]

    def iter_spans(self, spans: list[Span], chunk_rows: int = 8192) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """(episode of each row [n], rows [n, d]) for the spans, in chunk-aligned reads of <= ~chunk_rows rows."""
        for b in self.make_blocks(sorted(spans, key=lambda s: s.start), max(self.chunk, chunk_rows)):
            yield self.read_block(b)

    # ---- the shuffled training stream ----------------------------------------

    def _epoch(self, epoch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(block order, group start index into the order, cumulative rows at each group start)."""
        val = self._epoch_cache.get(epoch)
        if val is None:
            rng = np.random.default_rng([self.seed, 1, epoch])
            order = rng.permutation(len(self.blocks))
            counts = np.array([self.blocks[i].n for i in order], dtype=np.int64)
            starts, cum, acc = [0], [0], 0
            for j, c in enumerate(counts):
                acc += int(c)
                if acc - cum[-1] >= self.group_rows and j + 1 < len(counts):
                    starts.append(j + 1)
                    cum.append(acc)
            starts.append(len(counts))
            cum.append(acc)
            # Keep this epoch and the previous one (the prefetch thread may be one epoch ahead).
            val = (order, np.array(starts), np.array(cum, dtype=np.int64))
            cache = {e: v for e, v in self._epoch_cache.items() if e == epoch - 1}
            cache[epoch] = val
            self._epoch_cache = cache
        return val

    def _load_group(self, epoch: int, g: int) -> np.ndarray:
        order, starts, _ = self._epoch(epoch)
        blocks = [self.blocks[i] for i in order[starts[g]:starts[g + 1]]]
        rows = np.concatenate([self.read_block(b)[1] for b in blocks]) if blocks else np.zeros((0, self.dim), np.float32)
        perm = np.random.default_rng([self.seed, 2, epoch, g]).permutation(len(rows))
        return rows[perm]

    def _group(self, epoch: int, g: int) -> np.ndarray:
        key = (epoch, g)
        if key not in self._groups:
            fut = self._pending.pop(key, None)
            rows = fut.result() if fut is not None else self._load_group(epoch, g)
            self._groups = {key: rows}  # keep only the current group
            self._prefetch(*self._next_group(epoch, g))
        return self._groups[key]

    def _next_group(self, epoch: int, g: int) -> tuple[int, int]:
        _, starts, _ = self._epoch(epoch)
        return (epoch, g + 1) if g + 2 < len(starts) else (epoch + 1, 0)

    def _prefetch(self, epoch: int, g: int) -> None:
        if (epoch, g) in self._pending:
            return
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sae-prefetch")
        for key in list(self._pending):  # forget stale prefetches
            self._pending.pop(key).cancel()
        self._pending[(epoch, g)] = self._pool.submit(self._load_group, epoch, g)

    def batch(self, step: int, batch_size: int) -> np.ndarray:
        """Training batch ``step`` as float32 [batch_size, d] (raw units)."""
        out = np.empty((batch_size, self.dim), dtype=np.float32)
        pos, filled = step * batch_size, 0
        while filled < batch_size:
            epoch, off = divmod(pos, self.n_train)
            _, _, cum = self._epoch(epoch)
            g = int(np.searchsorted(cum, off, side="right")) - 1
            rows = self._group(epoch, g)
            lo = off - int(cum[g])
            take = min(batch_size - filled, len(rows) - lo)
            out[filled:filled + take] = rows[lo:lo + take]
            filled += take
            pos += take
        return out

    def sample_rows(self, n: int) -> np.ndarray:
        """About ``n`` training rows from random blocks (seeded), float32 [<= n, d]."""
        rng = np.random.default_rng([self.seed, 3])
        got, total = [], 0
        for i in rng.permutation(len(self.blocks)):
            if total >= n:
                break
            rows = self.read_block(self.blocks[i])[1]
            got.append(rows)
            total += len(rows)
        rows = np.concatenate(got)
        if len(rows) > n:
            rows = rows[np.sort(rng.choice(len(rows), n, replace=False))]
        return rows

    def check_heldout(self) -> None:
        """Read every evaluation row once (NaN/inf errors before training starts)."""
        for _ in self.iter_spans(self.eval_spans, 65536):
            pass

    def close(self) -> None:
        if self._pool is not None:
            for fut in self._pending.values():
                fut.cancel()
            self._pool.shutdown(wait=True)
            self._pool = None
        self._pending = {}

    def summary(self) -> dict:
        return {
            "n_train_rows": self.n_train,
            "n_calib_rows": self.n_calib,
            "n_eval_rows": self.n_eval,
            "n_train_episodes": len({s.episode for s in self.train_spans}),
            "n_heldout_episodes": len({s.episode for s in self.eval_spans}),
            "n_blocks": len(self.blocks),
            "group_rows": self.group_rows,
        }

