"""Writing files and formatting numbers, once for the whole project.

* atomic writes: every file of a run is written to a temporary file in its folder and renamed, so a
  reader (or a resumed stage) never sees half a file;
* Markdown tables (GitHub style) and "estimate [lo, hi]" interval strings, as every table of the
  report and of the CLI prints them.

Import it as ``from eventsae.io import ...`` (the module name shadows the standard library's ``io`` only
for a bare ``import io`` inside this package, which nothing does).
"""

from __future__ import annotations

import io as _stdio
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

# ---------------------------------------------------------------------------------------
# Atomic writes


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder, fsync and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_json(path: Path, obj: Any) -> None:
    """JSON with sorted keys and an indent (non-JSON values through ``str``)."""
    atomic_write_bytes(Path(path), (json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n").encode())


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(Path(path), text.encode())


def atomic_write_parquet(path: Path, data, metadata: dict[str, str] | None = None) -> None:
    """A pandas DataFrame (its index dropped) or a pyarrow Table as one parquet file.

    ``metadata``: extra key/value pairs in the file's schema metadata.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = data if isinstance(data, pa.Table) else pa.Table.from_pandas(data, preserve_index=False)
    if metadata:
        table = table.replace_schema_metadata({**(table.schema.metadata or {}), **metadata})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    atomic_write_bytes(Path(path), sink.getvalue().to_pybytes())


def atomic_write_npz(path: Path, *, compressed: bool = False, **arrays: np.ndarray) -> None:
    """Named arrays as one ``.npz`` (``np.savez``, or ``np.savez_compressed`` with ``compressed``)."""
    bio = _stdio.BytesIO()
    # the checker matches **arrays against savez's allow_pickle keyword too
    (np.savez_compressed if compressed else np.savez)(bio, **arrays)  # pyright: ignore[reportArgumentType]
    atomic_write_bytes(Path(path), bio.getvalue())


# ---------------------------------------------------------------------------------------
# Tables and intervals


def markdown_table(df, floatfmt: str | None = ".1f", *, right_align_numbers: bool = False) -> str:
    """A GitHub-style Markdown table of a DataFrame.

    Floats go through ``format(v, floatfmt)`` (``floatfmt=None``: ``str``); ``|`` and newlines inside
    cells are escaped; ``right_align_numbers`` right-aligns the numeric columns.
    """
    import pandas as pd

    def esc(v) -> str:
        return str(v).replace("|", "\\|").replace("\n", " ")

    def cell(v) -> str:
        if floatfmt is not None and isinstance(v, (float, np.floating)):
            return format(float(v), floatfmt)
        return esc(v)

    cols = list(df.columns)
    sep = ["---:" if right_align_numbers and pd.api.types.is_numeric_dtype(df[c]) else "---" for c in cols]
    lines = ["| " + " | ".join(esc(c) for c in cols) + " |", "|" + "|".join(sep) + "|"]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join(lines) + "\n"


def format_interval(est, lo=None, hi=None, *, delta: bool = False, scale: float = 100.0, unit: str = "",
                    missing: str = "n/a") -> str:
    """``"est[unit] [lo, hi]"`` with one decimal, e.g. ``"36.7 [21.9, 54.5]"`` or ``"-13.3 pp [-30.1, +3.3]"``.

    Values are multiplied by ``scale`` (fractions -> %); ``delta`` gives them a sign. A non-finite
    estimate prints ``missing``; non-finite bounds print the estimate alone.
    """
    if est is None or not np.isfinite(est):
        return missing
    spec = "+.1f" if delta else ".1f"
    text = f"{format(scale * est, spec)}{unit}"
    if lo is None or hi is None or not (np.isfinite(lo) and np.isfinite(hi)):
        return text
    return f"{text} [{format(scale * lo, spec)}, {format(scale * hi, spec)}]"
