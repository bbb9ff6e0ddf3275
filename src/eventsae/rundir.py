"""Run-directory bookkeeping shared by every stage.

Each stage writes ``<run>/<stage>/config.json`` holding the resolved config, the
package version, the git SHA and the format version. A stage re-run with the same
config resumes or skips; a stage whose directory was written by another version of
the on-disk format, or with a different config, is refused with an error naming the
directory and the differing keys. Files are written to a temporary name and renamed
so that a killed process never leaves a half-written file under its final name.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import subprocess
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator

from eventsae import __version__
from eventsae.io import atomic_write_json

if TYPE_CHECKING:
    from zarr.core.array_spec import ArrayConfigParams

FORMAT_VERSION = 1


class RunDirError(RuntimeError):
    """A run directory cannot be used as asked (other version, other config, corrupt)."""


class StageBusyError(RunDirError):
    """Another process holds the stage's lock (two writers on one stage would corrupt it)."""


LOCK_FILE = ".lock"
COMPLETE_FILE = "COMPLETE.json"  # the marker a stage writes last (:func:`mark_complete`)
STAGE_CONFIG = "config.json"  # the resolved config a stage writes first (:func:`prepare_stage`)


@dataclass
class _Lock:
    fd: int
    depth: int = 0  # open stage_lock blocks
    stage: bool = False  # held from prepare_stage until mark_complete


_held: dict[str, _Lock] = {}  # lock path -> lock: re-entrant within this process
_held_guard = threading.Lock()


def _lock_path(stage_dir: Path) -> str:
    stage_dir = Path(stage_dir)
    stage_dir.mkdir(parents=True, exist_ok=True)
    return str((stage_dir / LOCK_FILE).resolve())


def _acquire(stage_dir: Path) -> _Lock:
    """This process's lock of ``stage_dir`` (taken from the OS now if it holds none yet)."""
    path = _lock_path(stage_dir)
    with _held_guard:
        if path in _held:
            return _held[path]
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise StageBusyError(f"{Path(stage_dir)} is in use by pid {holder} (one writer per stage: wait for it "
                                 "to finish, or stop it)") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        lock = _held[path] = _Lock(fd)
        return lock


def _release_if_unused(stage_dir: Path) -> None:
    path = _lock_path(stage_dir)
    with _held_guard:
        lock = _held.get(path)
        if lock is None or lock.depth > 0 or lock.stage:
            return
        del _held[path]
        os.ftruncate(lock.fd, 0)
        fcntl.flock(lock.fd, fcntl.LOCK_UN)
        os.close(lock.fd)


@contextlib.contextmanager
def stage_lock(stage_dir: Path) -> Iterator[None]:
    """Hold an exclusive OS lock on ``stage_dir/.lock`` for the block.

    Another process that asks for the same lock gets :class:`StageBusyError` at once, naming the pid that
    holds it; the OS drops the lock with the process (a killed writer leaves none behind). Nested use in
    one process is allowed. :func:`prepare_stage` takes the same lock and :func:`mark_complete` drops it,
    so every stage holds it for its life.
    """
    lock = _acquire(stage_dir)
    lock.depth += 1
    try:
        yield
    finally:
        lock.depth -= 1
        _release_if_unused(stage_dir)


def git_sha() -> str | None:
    """The SHA of the eventsae checkout, or None when not run from a git checkout."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def read_json(path: Path) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise RunDirError(f"{path} is not valid JSON ({exc}); the file is corrupt") from exc
    except UnicodeDecodeError as exc:
        raise RunDirError(f"{path} is not UTF-8 text ({exc.reason}); the file is corrupt") from exc


def read_tables(paths: Iterable[Path], columns: list[str] | None = None, *, required: Iterable[str] = ()):
    """The parquet files ``paths`` read and concatenated (a pyarrow Table), every failure one RunDirError naming the
    file: unreadable or truncated, missing a ``required`` (or asked-for) column, or with a schema unlike the first."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    tables, first = [], None
    need = set(required) | set(columns or [])
    for path in map(Path, paths):
        try:
            schema = pq.read_schema(path)
        except (OSError, pa.ArrowException) as exc:
            raise RunDirError(f"{path} is not a readable parquet file ({exc}); the file is damaged") from exc
        missing = sorted(need - set(schema.names))
        if missing:
            raise RunDirError(f"{path} lacks the columns {missing} (has {schema.names}); the file is damaged or "
                              "from another version")
        try:
            table = pq.read_table(path, columns=columns)
        except (OSError, pa.ArrowException) as exc:
            raise RunDirError(f"{path} is not a readable parquet file ({exc}); the file is damaged") from exc
        if first is None:
            first = (path, table.schema)
        elif not table.schema.equals(first[1], check_metadata=False):
            diff = sorted({f"{f.name}: {f.type}" for f in table.schema} ^ {f"{f.name}: {f.type}" for f in first[1]})
            raise RunDirError(f"{path} has another schema than {first[0]} ({', '.join(diff[:4])}); the file is damaged "
                              "or from another run")
        tables.append(table)
    return pa.concat_tables(tables)


def read_stage_config(path: Path) -> dict[str, Any]:
    """A stage's ``config.json``: a mapping whose ``config`` is a mapping (RunDirError naming the file otherwise)."""
    meta = read_json(path)
    if not isinstance(meta, dict) or not isinstance(meta.get("config", {}), dict):
        what = type(meta).__name__ if not isinstance(meta, dict) else "a config that is not a mapping"
        raise RunDirError(f"{path} holds {what}, not a stage config; restore it, or delete the stage's folder to run it "
                          "again")
    return meta


def _empty(v: Any) -> bool:
    return v is None or v == [] or v == {}


def diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    """The dotted keys in which ``a`` (a stored config) and ``b`` (the new one) differ. A key only one side has
    counts unless its value there is empty (None, [], {}): a field added later with an empty default changes
    nothing a stored run did."""
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for key in sorted(set(a) | set(b)):
            sub = f"{prefix}.{key}" if prefix else str(key)
            if key not in a or key not in b:
                if not _empty(a[key] if key in a else b[key]):
                    out.append(sub)
            else:
                out.extend(diff_keys(a[key], b[key], sub))
        return out
    return [] if a == b else [prefix or "<root>"]


def prepare_stage(
    stage_dir: Path,
    config: dict[str, Any],
    *,
    ignore_keys: Iterable[str] = (),
    seeds: dict[str, int] | None = None,
    data: Iterable[Path] | None = None,
    upgrade: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
) -> bool:
    """Create or validate ``stage_dir/config.json``.

    Returns True when the directory already held a matching config (resume), False
    when it was new. Raises :class:`RunDirError` when it holds another format version
    or a config that differs in any key not listed in ``ignore_keys`` *and* the stage
    has written data: ``data`` names the stage's output paths (default: anything in
    ``stage_dir`` besides its config and lock). A config left by a run that failed before
    writing anything is replaced, so the corrected command is not refused. ``upgrade``: reads
    a stored config written in an earlier shape as this version writes it, before comparing.
    """
    stage_dir = Path(stage_dir)
    _acquire(stage_dir).stage = True  # until mark_complete (or the process ends)
    meta_path = stage_dir / STAGE_CONFIG
    ignore = set(ignore_keys)
    if meta_path.exists():
        meta = read_stage_config(meta_path)
        if meta.get("format_version") != FORMAT_VERSION:
            raise RunDirError(
                f"{stage_dir} was written by eventsae format version {meta.get('format_version')} "
                f"(package {meta.get('eventsae_version')}); this is format {FORMAT_VERSION}. "
                "Use a new run directory."
            )
        stored = meta.get("config", {})
        old = {k: v for k, v in (upgrade(stored) if upgrade else stored).items() if k not in ignore}
        new = {k: v for k, v in json.loads(json.dumps(config, default=str)).items() if k not in ignore}
        diff = diff_keys(old, new)
        if diff and not _holds_data(stage_dir, data):
            meta_path.unlink()  # a config pinned by a run that wrote nothing: the corrected command replaces it
            return prepare_stage(stage_dir, config, ignore_keys=ignore_keys, seeds=seeds, data=data, upgrade=upgrade)
        if diff:
            raise RunDirError(
                f"{stage_dir} was written with a different config (keys differ: {', '.join(diff)}). "
                "Use a new run directory or the original config."
            )
        return True
    atomic_write_json(
        meta_path,
        {
            "format_version": FORMAT_VERSION,
            "eventsae_version": __version__,
            "git_sha": git_sha(),
            "config": config,
            "seeds": seeds or {},
        },
    )
    return False


def config_differs(stage_dir: Path, config: dict[str, Any], ignore_keys: Iterable[str] = ()) -> list[str]:
    """The keys in which ``stage_dir/config.json`` differs from ``config`` (all of them when there is none)."""
    meta_path = Path(stage_dir) / STAGE_CONFIG
    if not meta_path.exists():
        return ["<no config.json>"]
    ignore = set(ignore_keys)
    old = {k: v for k, v in read_stage_config(meta_path).get("config", {}).items() if k not in ignore}
    new = {k: v for k, v in json.loads(json.dumps(config, default=str)).items() if k not in ignore}
    return diff_keys(old, new)


def _holds_data(stage_dir: Path, data: Iterable[Path] | None) -> bool:
    """Whether any of ``data`` (default: ``stage_dir``'s own entries besides config and lock) exists with content."""
    if data is None:
        return any(p.name not in (STAGE_CONFIG, LOCK_FILE) for p in stage_dir.iterdir())
    for p in map(Path, data):
        if p.is_file() or (p.is_dir() and any(p.iterdir())):
            return True
    return False


FINGERPRINTS = "verified"  # the key of COMPLETE.json holding the fingerprints of a stage's outputs and inputs
_WHOLE = 1 << 16  # files up to this size are hashed whole; larger ones by size, head and tail


def fingerprint(path: Path) -> dict[str, Any] | None:
    """A cheap fingerprint of a file or folder (None when it is not there): for a file its size and a hash of its
    content (whole up to 64 KiB, else its first and last 64 KiB); for a folder the hash of every file's relative
    path and fingerprint. It changes when a file is deleted, added, truncated or extended, or when a small file
    (metadata: zarr.json, meta.json, config files) or the header or tail of a large one changes."""
    import hashlib

    path = Path(path)
    if path.is_file():
        size = path.stat().st_size
        h = hashlib.sha256()
        with path.open("rb") as f:
            if size <= 2 * _WHOLE:
                h.update(f.read())
            else:
                h.update(f.read(_WHOLE))
                f.seek(size - _WHOLE)
                h.update(f.read(_WHOLE))
        return {"size": size, "sha256": h.hexdigest()[:32]}
    if path.is_dir():
        h = hashlib.sha256()
        entries: dict[str, str] = {}
        size = 0
        for sub in sorted(q for q in path.rglob("*") if q.is_file() and q.name not in (LOCK_FILE, COMPLETE_FILE)):
            fp = fingerprint(sub)
            if fp is None:
                continue
            rel = sub.relative_to(path).as_posix()
            entries[rel] = f"{fp['size']}:{fp['sha256']}"
            h.update(f"{rel}\0{entries[rel]}\n".encode())
            size += fp["size"]
        return {"size": size, "files": len(entries), "sha256": h.hexdigest()[:32], "entries": entries}
    return None


def _folder_changes(path: Path, want: dict[str, Any], got: dict[str, Any]) -> str:
    """The files of folder ``path`` that were deleted, added or changed between two fingerprints (the first few)."""
    a, b = want.get("entries") or {}, got.get("entries") or {}
    parts = [f"{path / k} is missing" for k in sorted(set(a) - set(b))]
    parts += [f"{path / k} changed (size {a[k].split(':')[0]} -> {b[k].split(':')[0]})" for k in sorted(set(a) & set(b))
              if a[k] != b[k]]
    parts += [f"{path / k} was added" for k in sorted(set(b) - set(a))]
    more = f" and {len(parts) - 3} more" if len(parts) > 3 else ""
    return ", ".join(parts[:3]) + more


def _rel(stage_dir: Path, path: Path) -> str:
    return os.path.relpath(Path(path).absolute(), Path(stage_dir).absolute())


def mark_complete(stage_dir: Path, summary: dict[str, Any] | None = None, *, outputs: Iterable[Path] = (),
                  inputs: Iterable[Path] = ()) -> None:
    """Write ``stage_dir/COMPLETE.json`` and drop the stage's lock. ``outputs`` (what the stage wrote) and ``inputs``
    (what it read from other stages) are fingerprinted into the marker (paths relative to ``stage_dir``, so a moved
    run still verifies): :func:`completion_problem` then calls the stage complete only while all of them match."""
    summary = dict(summary or {})
    outs, ins = list(outputs), list(inputs)
    if outs or ins:
        missing = [str(p) for p in outs if not Path(p).exists()]
        if missing:
            raise RunDirError(f"{stage_dir}: the stage is finishing without its outputs {', '.join(missing)}")
        summary[FINGERPRINTS] = {"outputs": {_rel(stage_dir, p): fingerprint(p) for p in outs},
                                 "inputs": {_rel(stage_dir, p): fingerprint(p) for p in ins}}
    atomic_write_json(marker(stage_dir), summary)
    lock = _held.get(_lock_path(stage_dir))
    if lock is not None:
        lock.stage = False
        _release_if_unused(stage_dir)


def completion_problem(stage_dir: Path) -> str | None:
    """Why ``stage_dir`` is not a complete stage (None when it is): no COMPLETE.json, an unreadable one, or an output
    or input fingerprinted there that is missing or changed since (each named, with the sizes)."""
    stage_dir = Path(stage_dir)
    mark = marker(stage_dir)
    if not mark.exists():
        return f"{stage_dir} is not complete (no COMPLETE.json)"
    try:
        done = json.loads(mark.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, OSError) as exc:
        return f"{mark} is unreadable ({exc})"
    prints = done.get(FINGERPRINTS) if isinstance(done, dict) else None
    if not isinstance(prints, dict):
        return None  # a stage that fingerprints nothing: the marker alone
    problems = []
    for kind in ("outputs", "inputs"):
        for rel, want in (prints.get(kind) or {}).items():
            path = (stage_dir / rel).resolve()
            got = fingerprint(path)
            if got is None:
                problems.append(f"{'output' if kind == 'outputs' else 'input'} {path} is missing")
            elif got != want:
                what = "output" if kind == "outputs" else "input"
                if want and "entries" in want and "entries" in got:
                    problems.append(f"{what} {path} changed since the stage completed: {_folder_changes(path, want, got)}")
                    continue
                how = f"size {want.get('size')} -> {got['size']}" if want and want.get("size") != got["size"] else "content"
                problems.append(f"{what} {path} changed since the stage completed ({how})")
    return "; ".join(problems) or None


def marker(stage_dir: Path) -> Path:
    """The COMPLETE marker of ``stage_dir`` (``<stage>/COMPLETE.json``; it may not exist)."""
    return Path(stage_dir) / COMPLETE_FILE


def read_marker(stage_dir: Path) -> Any:
    """The summary in ``stage_dir``'s COMPLETE marker (RunDirError naming the file when it is unreadable)."""
    return read_json(marker(stage_dir))


def is_complete(stage_dir: Path) -> bool:
    """Whether ``stage_dir`` holds a COMPLETE marker whose fingerprinted outputs and inputs all still match."""
    return completion_problem(stage_dir) is None


def require_complete(stage_dir: Path, command: str, *, if_started: bool = False) -> None:
    """Refuse to run on an upstream stage that is not complete (RunDirError naming it and ``command``, the command
    that finishes or re-runs it). ``if_started``: only when the stage's folder exists (inputs made outside the
    pipeline, with no stage folder, pass)."""
    if if_started and not Path(stage_dir).exists():
        return
    problem = completion_problem(stage_dir)
    if problem is not None:
        raise RunDirError(f"{problem}; run {command} first")


def require_recording(run_dir: Path) -> None:
    """Refuse to work on a run whose recording was started and not finished (a killed ``eventsae record``): its
    activations and episodes would be a silent subset. Episodes not made by ``record`` (no rollouts/config.json:
    a served run, whose episodes keep coming, or a store written directly) pass."""
    from eventsae.layout import RunLayout

    lay = RunLayout(run_dir)
    if lay.rollouts_config.exists():
        require_complete(lay.rollouts, f"`eventsae record --run {run_dir}` (with its original options) to finish it")


def reopen_stage(stage_dir: Path, outputs: Iterable[Path] = (), *, force: str | None = None) -> str | None:
    """For a stage about to run: when ``stage_dir`` has a COMPLETE marker that no longer verifies (or ``force``, the
    reason it is stale, is given), remove the marker and ``outputs`` (the stage's own products, made from what
    changed) so the stage runs again from scratch. Returns the reason, or None when there was nothing to reopen."""
    import shutil

    stage_dir = Path(stage_dir)
    if not marker(stage_dir).exists():
        return None
    problem = force or completion_problem(stage_dir)
    if problem is None:
        return None
    for p in map(Path, outputs):
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()
    marker(stage_dir).unlink()
    return problem


# ---------------------------------------------------------------------------------------
# Chunked arrays: a deleted or damaged chunk file must fail, never read as zeros

# Arrays are created with this config so that a chunk of fill values is still written (zarr skips such
# chunks by default, which would make a deleted chunk indistinguishable from a zero one).
ZARR_CONFIG: ArrayConfigParams = {"write_empty_chunks": True}


def missing_chunks(arr, where: Path, lo: int, hi: int) -> list[str]:
    """Chunk files of zarr array ``arr`` (stored at ``where``) covering rows [lo, hi) that are not on disk."""
    encoding = getattr(arr.metadata, "chunk_key_encoding", None)
    if encoding is None or hi <= lo:  # a zarr v2 array, or nothing to read
        return []
    import itertools

    step = int(arr.chunks[0])
    folder = str(where)
    grids = [range(lo // step, (hi - 1) // step + 1)] + [range(int(n)) for n in arr.cdata_shape[1:]]
    keys = (encoding.encode_chunk_key(c) for c in itertools.product(*grids))
    return [k for k in keys if not os.path.exists(os.path.join(folder, k))]


def checked_read(arr, where: Path, rows, cols=None):
    """``arr[rows]`` (``rows``: a slice, or sorted int rows read by orthogonal selection; ``cols``: a slice of the
    second axis), refusing with :class:`RunDirError` when a chunk file is missing or cannot be decoded."""
    import numpy as np

    if isinstance(rows, slice):
        lo, hi = int(rows.start or 0), int(arr.shape[0] if rows.stop is None else rows.stop)
    else:
        rows = np.asarray(rows)
        lo, hi = (int(rows[0]), int(rows[-1]) + 1) if rows.size else (0, 0)
    gone = missing_chunks(arr, where, lo, hi)
    if gone:
        more = f" and {len(gone) - 3} more" if len(gone) > 3 else ""
        raise RunDirError(f"{where}: rows [{lo}, {hi}) need chunk files that are missing ({', '.join(gone[:3])}{more}); "
                          "the store is damaged (re-record it, or restore the files)")
    try:
        if isinstance(rows, slice):
            return arr[rows] if cols is None else arr[rows, cols]
        return arr.get_orthogonal_selection((rows, slice(None) if cols is None else cols))
    except Exception as exc:
        raise RunDirError(f"{where}: rows [{lo}, {hi}) cannot be read ({type(exc).__name__}: {exc}); "
                          "a chunk file is damaged (re-record it, or restore the files)") from exc
