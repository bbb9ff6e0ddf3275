"""Per-token activation store: one folder per hook site.

Layout of ``<run>/activations/<site>/``::

    meta.json                 site, dim, dtype, policy, format version
    rows.zarr                 float16/float32 array [N, d], chunked along rows
    index/episode_XXXXXX.parquet   one index row per activation row of that episode

An episode's rows are appended to ``rows.zarr`` and flushed *before* its index
file is written (atomically), so an episode is visible exactly when its index file
exists. Rows past the last committed episode (a killed writer) are invisible and are
truncated when a writer reopens the store.

Index columns (all int32 unless noted):
    row            global row in rows.zarr (int64)
    episode        episode id of the run
    step           env step t of the forward call
    call           forward call within the env step (autoregressive position for the
                   token VLA; 0 for one-shot passes)
    denoise_step   flow-matching denoising step (-1 when not applicable)
    token_pos      position of the token in the sequence of that call
    token_kind     "image" | "text" | "state" | "action" | "pad" (string)
    action_offset  offset j inside an action chunk (-1 when not applicable)
    predicts_action  1 when the row's output predicts an action (an autoregressive position
                   whose next token is an action token, the prefix's last one included; an
                   action-expert token), 0 when not, -1 when the writer did not say (int8)
    aligned_step   env step the row describes: step + action_offset for action-expert
                   rows, else step
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import zarr

from eventsae.io import atomic_write_bytes, atomic_write_json
from eventsae.layout import RunLayout, episode_file, episode_ids
from eventsae.rundir import FORMAT_VERSION, ZARR_CONFIG, RunDirError, checked_read, read_json, read_tables

TOKEN_KINDS = ("image", "text", "state", "action", "pad")
"""``pad``: a position that holds no input (SmolVLA's prefix padded to ``prefix_length``, masked out of attention)."""
# Token sets a stage can select rows by: a token kind, or every row that predicts an action.
PREDICTS_ACTION = "predicts_action"
TOKEN_SETS = TOKEN_KINDS + (PREDICTS_ACTION,)
INDEX_COLUMNS = (
    "row",
    "episode",
    "step",
    "call",
    "denoise_step",
    "token_pos",
    "token_kind",
    "action_offset",
    "aligned_step",
    "predicts_action",
)


def token_set_columns(token_set: str | None) -> list[str]:
    """Index columns needed to select the rows of ``token_set`` (None: all rows)."""
    if token_set is None:
        return []
    return [PREDICTS_ACTION] if token_set == PREDICTS_ACTION else ["token_kind"]


def token_set_mask(index: "pd.DataFrame | pa.Table", token_set: str | None, where: str = "") -> np.ndarray:
    """Boolean mask over the rows of an index table selecting ``token_set``.

    ``token_set``: None (all rows), a token kind, or ``predicts_action``. A store recorded
    before the ``predicts_action`` column existed cannot answer the latter: RunDirError.
    """
    n = index.num_rows if isinstance(index, pa.Table) else len(index)
    if token_set is None:
        return np.ones(n, dtype=bool)
    if token_set not in TOKEN_SETS:
        raise ValueError(f"token set must be one of {TOKEN_SETS} or None (all rows), got {token_set!r}")
    col = PREDICTS_ACTION if token_set == PREDICTS_ACTION else "token_kind"
    names = index.column_names if isinstance(index, pa.Table) else list(index.columns)
    if col not in names:
        raise RunDirError(f"{where or 'activation index'}: no {col!r} column; re-record the site to select {token_set!r} rows")
    values = index.column(col).to_numpy(zero_copy_only=False) if isinstance(index, pa.Table) else index[col].to_numpy()
    if token_set == PREDICTS_ACTION:
        values = np.asarray(values)
        if (values < 0).any():
            raise RunDirError(f"{where or 'activation index'}: the recorder did not say which rows predict actions "
                              f"(predicts_action = -1); cannot select {token_set!r} rows")
        return values.astype(bool)
    return np.asarray(values) == token_set


@dataclass
class ActivationStore:
    """Read access to one site's rows. ``n_rows`` counts committed rows only."""

    path: Path
    meta: dict

    @classmethod
    def open(cls, path: Path) -> "ActivationStore":
        path = Path(path)
        meta_path = path / "meta.json"
        if not meta_path.exists():
            raise RunDirError(f"{path} is not an activation store (no meta.json)")
        meta = read_json(meta_path)
        if meta.get("format_version") != FORMAT_VERSION:
            raise RunDirError(f"{path}: activation store format {meta.get('format_version')}, expected {FORMAT_VERSION}")
        return cls(path=path, meta=meta)

    @property
    def site(self) -> str:
        return self.meta["site"]

    @property
    def dim(self) -> int:
        return int(self.meta["dim"])

    @property
    def dtype(self) -> str:
        return self.meta["dtype"]

    def episodes(self) -> list[int]:
        idx = self.path / "index"
        if not idx.exists():
            return []
        return episode_ids(idx)

    def index(self, episodes: list[int] | None = None, columns: list[str] | None = None) -> pd.DataFrame:
        """Index rows of the committed episodes (all, or those listed), sorted by row."""
        eps = self.episodes() if episodes is None else episodes
        if not eps:
            return pd.DataFrame({c: pd.Series(dtype="int64") for c in (columns or INDEX_COLUMNS)})
        df = read_tables([self.path / "index" / episode_file(e) for e in eps], columns).to_pandas()
        if "row" in df.columns:
            df = df.sort_values("row", kind="stable").reset_index(drop=True)
        return df

    @property
    def n_rows(self) -> int:
        """Committed rows: rows of committed episodes (contiguous from 0)."""
        return int(self.meta_rows()[1])

    def meta_rows(self) -> tuple[int, int]:
        eps = self.episodes()
        if not eps:
            return 0, 0
        stops = []
        for e in eps:
            path = self.path / "index" / episode_file(e)
            try:
                meta = pq.read_metadata(path).metadata or {}
                stops.append(int(meta[b"row_stop"]))
            except (OSError, pa.ArrowException, KeyError, ValueError) as exc:
                raise RunDirError(f"{path} has no readable row_stop in its metadata ({type(exc).__name__}: {exc}); the "
                                  "index file is damaged or was rewritten without it") from exc
        stop = max(stops)
        return len(eps), stop

    def rows_array(self) -> zarr.Array:
        """The rows array, cross-checked against meta.json (an edited zarr.json would reinterpret the bytes)."""
        where = self.path / "rows.zarr"
        try:
            arr = zarr.open_array(where, mode="r")
        except (FileNotFoundError, ValueError, KeyError, TypeError) as exc:
            raise RunDirError(f"{where} cannot be opened as a zarr array ({exc}); the store is damaged") from exc
        if str(arr.dtype) != str(self.dtype) or arr.ndim != 2 or int(arr.shape[1]) != self.dim:
            raise RunDirError(f"{where}/zarr.json says dtype {arr.dtype}, shape {tuple(arr.shape)}, but {self.path}/meta.json "
                              f"says dtype {self.dtype}, dim {self.dim}: the store's metadata was changed; restore it "
                              "or record again")
        return arr

    def read(self, start: int, stop: int) -> np.ndarray:
        """Rows [start, stop) as float32, shape (stop - start, d)."""
        n = self.n_rows
        if not 0 <= start <= stop <= n:
            raise IndexError(f"{self.path}: rows [{start}, {stop}) outside the committed range [0, {n})")
        return np.asarray(checked_read(self.rows_array(), self.path / "rows.zarr", slice(start, stop)), dtype=np.float32)

    def read_rows(self, rows: np.ndarray) -> np.ndarray:
        """Arbitrary rows (sorted or not) as float32, shape (len(rows), d)."""
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size == 0:
            return np.zeros((0, self.dim), np.float32)
        arr = self.rows_array()
        order = np.argsort(rows, kind="stable")
        srt = rows[order]
        out = np.empty((rows.size, self.dim), np.float32)
        lo, hi = int(srt[0]), int(srt[-1]) + 1
        # Read the covering block in pieces of at most 64k rows to bound memory.
        block = 65536
        pos = 0
        for b0 in range(lo, hi, block):
            b1 = min(b0 + block, hi)
            sel_end = np.searchsorted(srt, b1, side="left")
            if sel_end > pos:
                chunk = np.asarray(checked_read(arr, self.path / "rows.zarr", slice(b0, b1)), dtype=np.float32)
                out[order[pos:sel_end]] = chunk[srt[pos:sel_end] - b0]
                pos = sel_end
        return out

    def iter_chunks(self, chunk_rows: int = 65536) -> Iterator[tuple[int, np.ndarray]]:
        """Yield (start_row, float32 block) over the committed rows in order."""
        n = self.n_rows
        for s in range(0, n, chunk_rows):
            yield s, self.read(s, min(s + chunk_rows, n))


class ActivationWriter:
    """Appends whole episodes to one site's store. Safe to reopen after a kill."""

    def __init__(self, path: Path, *, site: str, dim: int, dtype: str = "float16", chunk_rows: int = 8192, extra_meta: dict | None = None):
        if dtype not in ("float16", "float32"):
            raise ValueError(f"activation dtype must be float16 or float32, got {dtype!r}")
        self.path = Path(path)
        meta = {"format_version": FORMAT_VERSION, "site": site, "dim": int(dim), "dtype": dtype, **(extra_meta or {})}
        meta_path = self.path / "meta.json"
        if meta_path.exists():
            old = read_json(meta_path)
            for key in ("format_version", "site", "dim", "dtype"):
                if old.get(key) != meta[key]:
                    raise RunDirError(f"{self.path}: existing store has {key}={old.get(key)!r}, this run wants {meta[key]!r}")
        else:
            self.path.mkdir(parents=True, exist_ok=True)
            atomic_write_json(meta_path, meta)
        (self.path / "index").mkdir(exist_ok=True)
        arr_path = self.path / "rows.zarr"
        if arr_path.exists():
            self._arr = zarr.open_array(arr_path, mode="r+").with_config(ZARR_CONFIG)
        else:
            self._arr = zarr.create_array(arr_path, shape=(0, dim), chunks=(chunk_rows, dim), dtype=dtype,
                                          config=ZARR_CONFIG)
        self.dim = int(dim)
        _, self.n_rows = ActivationStore(self.path, meta).meta_rows()
        if self._arr.shape[0] != self.n_rows:
            # Rows of an episode that never committed: drop them.
            self._arr.resize((self.n_rows, dim))

    def has_episode(self, episode: int) -> bool:
        return (self.path / "index" / episode_file(episode)).exists()

    def write_episode(self, episode: int, rows: np.ndarray, index: dict[str, np.ndarray]) -> None:
        """Append ``rows`` (n, d) for ``episode`` with its index columns (each length n)."""
        if self.has_episode(episode):
            raise RunDirError(f"{self.path}: episode {episode} is already recorded")
        rows = np.asarray(rows)
        if rows.ndim != 2 or rows.shape[1] != self.dim:
            raise ValueError(f"{self.path}: rows for episode {episode} have shape {rows.shape}, expected (n, {self.dim})")
        if not np.all(np.isfinite(rows)):
            bad = int(np.argwhere(~np.isfinite(rows).all(axis=1))[0, 0])
            raise ValueError(f"{self.path}: episode {episode} row {bad} is not finite")
        n = rows.shape[0]
        start = self.n_rows
        self._arr.resize((start + n, self.dim))
        self._arr[start : start + n] = rows.astype(self._arr.dtype)
        cols = {"row": np.arange(start, start + n, dtype=np.int64), "episode": np.full(n, episode, np.int32)}
        if PREDICTS_ACTION not in index:  # a writer that does not know: -1, which selecting predicts_action refuses
            index = {**index, PREDICTS_ACTION: np.full(n, -1, np.int8)}
        for name in INDEX_COLUMNS[2:]:
            if name not in index:
                raise ValueError(f"index for episode {episode} lacks column {name!r}")
            col = np.asarray(index[name])
            if len(col) != n:
                raise ValueError(f"index column {name!r} has {len(col)} entries for {n} rows")
            cols[name] = col.astype(str) if name == "token_kind" else col.astype(np.int8 if name == PREDICTS_ACTION else np.int32)
        table = pa.table(cols).replace_schema_metadata({"row_start": str(start), "row_stop": str(start + n)})
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink)
        atomic_write_bytes(self.path / "index" / episode_file(episode), sink.getvalue().to_pybytes())
        self.n_rows = start + n


def list_sites(run_dir: Path) -> list[str]:
    root = RunLayout(run_dir).activations_root
    if not root.exists():
        return []
    return sorted(p.name for p in root.iterdir() if (p / "meta.json").exists())


__all__ = ["ActivationStore", "ActivationWriter", "INDEX_COLUMNS", "TOKEN_KINDS", "TOKEN_SETS", "PREDICTS_ACTION",
           "token_set_mask", "token_set_columns", "list_sites"]
