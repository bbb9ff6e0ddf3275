"""The trial database: ``<run>/experiments/trials.sqlite``.

One row per finished trial, keyed by (condition, task, seed, variation). The file is
in WAL mode and every batch of trials is written in one transaction, so a sweep killed
at any moment leaves only whole committed batches; a restart runs the rest. A
duplicate key raises instead of overwriting, so no trial is ever recorded twice.

Tables::

    meta(key, value)            format version, engine config (JSON) and its hash
    conditions(id, spec)        the JSON spec of each condition id
    trials(condition, task, seed, variation, success, steps, steps_to_success,
           final_ee_goal_dist, final_obj_goal_dist, ee_path BLOB float32 [T+1, 3],
           diagnostics JSON, batch, elapsed_s, actions BLOB float32 [T, action_dim], action_dim,
           phases_known, reached_step, grasped_step, lifted_step, placed_step)

``<phase>_step`` (one per :data:`eventsae.envs.base.PHASES`) is the first step the env reported the phase, NULL when
never; ``phases_known`` 0 marks trials of an env that reports no phases (every ``<phase>_step`` NULL: unknown, not
never). A database written before these columns gains them on open, its trials unknown (``phases_known`` NULL).

Opening a database written under a different engine config raises
:class:`~eventsae.rundir.RunDirError` naming the differing keys.
"""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
from pathlib import Path
from typing import Iterable

import numpy as np
import pandas as pd

from eventsae.envs.base import PHASES
from eventsae.experiments.engine.trials import Condition, EngineConfig, TrialResult
from eventsae.layout import RunLayout
from eventsae.rundir import RunDirError, diff_keys

DB_FORMAT = 2  # 2: the executed actions of every trial (actions, action_dim)
TABLE_COLUMNS = ["condition", "task", "seed", "variation", "success", "steps", "steps_to_success", "final_ee_goal_dist",
                 "final_obj_goal_dist", "diagnostics", "phases_known", *(f"{ph}_step" for ph in PHASES)]
PHASE_COLUMNS = {"phases_known": "INTEGER", **{f"{ph}_step": "INTEGER" for ph in PHASES}}
"""The trials table's columns added after format 2 came out (name -> SQL type): added on open when missing."""
INSERT_COLUMNS = ["condition", "task", "seed", "variation", "success", "steps", "steps_to_success", "final_ee_goal_dist",
                  "final_obj_goal_dist", "ee_path", "diagnostics", "batch", "elapsed_s", "actions", "action_dim",
                  *PHASE_COLUMNS]


def db_path(run_dir: Path) -> Path:
    return RunLayout(run_dir).trials_db


def config_hash(engine: EngineConfig) -> str:
    return hashlib.sha256(json.dumps(engine.model_dump(mode="json"), sort_keys=True).encode()).hexdigest()[:16]


def _content_view(engine: EngineConfig) -> dict:
    """The engine config with each SAE identity reduced to its content hash (``<folder>:<hash>`` -> ``<hash>``): a
    database stays valid when its run directory is copied or moved, or was written when identities held absolute
    folders."""
    d = engine.model_dump(mode="json")
    d["saes"] = {site: ident.rsplit(":", 1)[-1] for site, ident in d["saes"].items()}
    return d


OPEN_TIMEOUT_S = 10.0  # how long opening waits for another process's write transaction
WRITE_TIMEOUT_S = 60.0  # how long a batch's write waits for one


def _is_locked(exc: sqlite3.OperationalError) -> bool:
    return "locked" in str(exc) or "busy" in str(exc)


def _locked(path: Path, exc: Exception, waited: float) -> RunDirError:
    return RunDirError(f"{path} is locked by another process ({open_holders(path) or 'no pid found'}) for more than "
                       f"{waited:.0f} s ({exc}); let it finish, or stop it")


def open_holders(path: Path) -> str:
    """The pids of processes that have ``path`` (or its -wal/-shm files) open, read from /proc (Linux); "" elsewhere."""
    want = {str(Path(path).resolve()) + s for s in ("", "-wal", "-shm")}
    pids = set()
    for fd_dir in Path("/proc").glob("[0-9]*/fd"):
        try:
            for fd in fd_dir.iterdir():
                if os.readlink(fd) in want:
                    pids.add(int(fd_dir.parent.name))
                    break
        except OSError:
            continue
    pids.discard(os.getpid())
    return ", ".join(f"pid {p}" for p in sorted(pids))


def _stored_engine(path: Path, meta: dict) -> EngineConfig:
    """The engine config a database's meta table holds (RunDirError naming the file when it is not one)."""
    from pydantic import ValidationError

    try:
        return EngineConfig(**json.loads(meta["engine"]))
    except KeyError:
        raise RunDirError(f"{path}: the trial database's meta table has no engine config; use a new run "
                          "directory") from None
    except (json.JSONDecodeError, TypeError) as exc:
        raise RunDirError(f"{path}: the trial database's meta.engine is not a JSON object ({exc}); the file is "
                          "damaged") from exc
    except ValidationError as exc:
        raise RunDirError(f"{path}: the trial database's meta.engine is not an engine config "
                          f"({'; '.join(str(e.get('loc')) + ': ' + e.get('msg', '') for e in exc.errors()[:3])}); the "
                          "file is damaged or from another version") from exc


def _add_missing_columns(conn: sqlite3.Connection) -> None:
    """Give a trials table written before :data:`PHASE_COLUMNS` those columns (NULL in its rows: unknown)."""
    have = {r[1] for r in conn.execute("PRAGMA table_info(trials)").fetchall()}
    for col, typ in PHASE_COLUMNS.items():
        if col in have:
            continue
        try:
            conn.execute(f"ALTER TABLE trials ADD COLUMN {col} {typ}")
        except sqlite3.OperationalError as exc:
            if "duplicate column" in str(exc):  # another process added it first
                continue
            if "readonly" not in str(exc):  # a read-only file: trials() reads the missing columns as NULL
                raise


def _phase_cells(r: TrialResult) -> list:
    """``phases_known`` and one ``<phase>_step`` per PHASES (None: never seen, or unknown) of a result."""
    if r.phase_steps is None:
        return [0] + [None] * len(PHASES)
    steps = [r.phase_steps.get(ph) for ph in PHASES]
    return [1] + [None if s is None else int(s) for s in steps]


class TrialDB:
    def __init__(self, path: Path, conn: sqlite3.Connection, engine: EngineConfig):
        self.path, self.conn, self.engine = Path(path), conn, engine

    @classmethod
    def open(cls, path: Path, engine: EngineConfig | None = None) -> "TrialDB":
        """Open (creating when ``engine`` is given and the file is new) and validate the config."""
        path = Path(path)
        if not path.exists() and engine is None:
            raise RunDirError(f"{path}: no trial database (run an experiment first)")
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            return cls._open(path, engine)
        except sqlite3.OperationalError as exc:
            if _is_locked(exc):
                raise _locked(path, exc, OPEN_TIMEOUT_S) from exc
            raise RunDirError(f"{path} is not a readable trial database ({exc}); restore it or use a new run "
                              "directory") from exc
        except sqlite3.DatabaseError as exc:
            raise RunDirError(f"{path} is not a readable trial database ({exc}); restore it or use a new run "
                              "directory") from exc

    @classmethod
    def _open(cls, path: Path, engine: EngineConfig | None) -> "TrialDB":
        conn = sqlite3.connect(str(path), timeout=OPEN_TIMEOUT_S, isolation_level=None)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=NORMAL")
        conn.execute("CREATE TABLE IF NOT EXISTS meta(key TEXT PRIMARY KEY, value TEXT NOT NULL)")
        conn.execute("CREATE TABLE IF NOT EXISTS conditions(id TEXT PRIMARY KEY, spec TEXT NOT NULL)")
        conn.execute(
            "CREATE TABLE IF NOT EXISTS trials(condition TEXT NOT NULL, task TEXT NOT NULL, seed INTEGER NOT NULL, "
            "variation INTEGER NOT NULL, success INTEGER NOT NULL, steps INTEGER NOT NULL, steps_to_success INTEGER, "
            "final_ee_goal_dist REAL, final_obj_goal_dist REAL, ee_path BLOB, diagnostics TEXT, batch TEXT, elapsed_s REAL, "
            "actions BLOB, action_dim INTEGER, "
            + "".join(f"{c} {t}, " for c, t in PHASE_COLUMNS.items())
            + "PRIMARY KEY(condition, task, seed, variation))"
        )
        _add_missing_columns(conn)
        meta = dict(conn.execute("SELECT key, value FROM meta").fetchall())
        if meta:
            if int(meta.get("format", -1)) != DB_FORMAT:
                raise RunDirError(f"{path}: trial database format {meta.get('format')}, expected {DB_FORMAT} "
                                  "(written by an older eventsae; run the experiments in a new run directory)")
            stored = _stored_engine(path, meta)
            n_trials = conn.execute("SELECT COUNT(*) FROM trials").fetchone()[0]
            if engine is not None and _content_view(stored) != _content_view(engine) and n_trials == 0:
                # a database that holds no trial pins nothing: the new engine config replaces the old one
                with conn:
                    conn.execute("BEGIN")
                    conn.executemany("UPDATE meta SET value = ? WHERE key = ?", [
                        (json.dumps(engine.model_dump(mode="json"), sort_keys=True), "engine"),
                        (config_hash(engine), "engine_hash")])
                stored = engine
            if engine is not None and _content_view(stored) != _content_view(engine):
                diff = diff_keys(_content_view(stored), _content_view(engine))
                raise RunDirError(f"{path} was written with a different engine config (keys differ: {', '.join(diff)}); "
                                  "use a new run directory or the original config")
            engine = engine if engine is not None else stored
        elif engine is None:
            raise RunDirError(f"{path}: trial database has no engine config")
        else:
            with conn:
                conn.execute("BEGIN")
                conn.executemany("INSERT INTO meta VALUES (?, ?)", [("format", str(DB_FORMAT)),
                                                                   ("engine", json.dumps(engine.model_dump(mode="json"), sort_keys=True)),
                                                                   ("engine_hash", config_hash(engine))])
        if engine is not None:  # a writer: find out now, not at the first batch, whether it can write
            conn.execute("BEGIN IMMEDIATE")
            conn.execute("COMMIT")
        conn.execute(f"PRAGMA busy_timeout = {int(WRITE_TIMEOUT_S * 1000)}")  # once open, writes wait longer
        return cls(path, conn, engine)

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> "TrialDB":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def register(self, conditions: Iterable[Condition]) -> None:
        rows = [(c.id, c.spec()) for c in conditions]
        existing = dict(self.conn.execute("SELECT id, spec FROM conditions").fetchall())
        for cid, spec in rows:
            if cid in existing and existing[cid] != spec:
                raise RunDirError(f"{self.path}: condition {cid!r} is recorded with spec {existing[cid]}, now {spec}")
        self.conn.execute("BEGIN")
        self.conn.executemany("INSERT OR IGNORE INTO conditions VALUES (?, ?)", rows)
        self.conn.execute("COMMIT")

    def conditions(self) -> dict[str, Condition]:
        return {cid: Condition(**json.loads(spec)) for cid, spec in self.conn.execute("SELECT id, spec FROM conditions")}

    def done_keys(self) -> set[tuple[str, str, int, int]]:
        return set(self.conn.execute("SELECT condition, task, seed, variation FROM trials").fetchall())

    def write(self, results: list[TrialResult]) -> None:
        """Insert a batch of results in one transaction (all or nothing)."""
        rows = [(r.condition, r.task, int(r.seed), int(r.variation), int(bool(r.success)), int(r.steps),
                 None if r.steps_to_success is None else int(r.steps_to_success), float(r.final_ee_goal_dist),
                 float(r.final_obj_goal_dist), np.asarray(r.ee_path, np.float32).tobytes(),
                 json.dumps(r.diagnostics, sort_keys=True), r.batch, float(r.elapsed_s),
                 None if r.actions is None else np.asarray(r.actions, np.float32).tobytes(),
                 None if r.actions is None else (int(np.shape(r.actions)[1]) if np.ndim(r.actions) == 2 else 0),
                 *_phase_cells(r))
                for r in results]
        try:
            self.conn.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as exc:
            if _is_locked(exc):
                raise _locked(self.path, exc, WRITE_TIMEOUT_S) from exc
            raise
        try:
            self.conn.executemany(f"INSERT INTO trials ({', '.join(INSERT_COLUMNS)}) "
                                  f"VALUES ({', '.join('?' * len(INSERT_COLUMNS))})", rows)
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise
        self.conn.execute("COMMIT")

    def mean_elapsed(self, conditions: Iterable[str]) -> float:
        """The mean wall time of one trial (its group's wall time over its trials: ``elapsed_s``) of ``conditions``,
        NaN when none has run."""
        conds = list(conditions)
        row = self.conn.execute(f"SELECT AVG(elapsed_s) FROM trials WHERE condition IN ({', '.join('?' * len(conds))})",
                                conds).fetchone()
        return float(row[0]) if row and row[0] is not None else float("nan")

    def trials(self, conditions: Iterable[str] | None = None, *, with_paths: bool = False) -> pd.DataFrame:
        """Trial rows (sorted by condition, task, seed, variation); with ``with_paths``, ``ee_path`` as [T+1, 3]
        and ``actions`` as [T, action_dim] arrays (None for trials recorded without them). ``phases_known`` is bool
        (False for trials recorded before phases were); ``<phase>_step`` float, NaN when never seen or unknown."""
        cols = TABLE_COLUMNS + (["ee_path", "actions", "action_dim"] if with_paths else [])
        have = {r[1] for r in self.conn.execute("PRAGMA table_info(trials)").fetchall()}
        sql = f"SELECT {', '.join(c if c in have else f'NULL AS {c}' for c in cols)} FROM trials"
        params: list = []
        if conditions is not None:
            conds = list(conditions)
            sql += f" WHERE condition IN ({', '.join('?' * len(conds))})"
            params = conds
        sql += " ORDER BY condition, task, seed, variation"
        df = pd.read_sql_query(sql, self.conn, params=params)
        df["success"] = df["success"].astype(bool)
        df["phases_known"] = df["phases_known"].fillna(0).astype(bool)
        for ph in PHASES:
            df[f"{ph}_step"] = df[f"{ph}_step"].astype(float)
        df["diagnostics"] = df["diagnostics"].map(lambda s: json.loads(s) if s else {})
        if with_paths:
            df["ee_path"] = df["ee_path"].map(lambda b: np.frombuffer(b, np.float32).reshape(-1, 3))
            df["actions"] = [None if b is None else np.frombuffer(b, np.float32).reshape(-1, max(int(a or 1), 1))
                             for b, a in zip(df["actions"], df["action_dim"])]
            df = df.drop(columns=["action_dim"])
        return df

    def count(self) -> int:
        return int(self.conn.execute("SELECT COUNT(*) FROM trials").fetchone()[0])


__all__ = ["TrialDB", "db_path", "config_hash", "DB_FORMAT", "TABLE_COLUMNS", "PHASE_COLUMNS"]
