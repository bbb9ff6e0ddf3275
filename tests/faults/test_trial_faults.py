"""The trial database: one writer at a time, and a second one is refused with the holder's pid."""

from __future__ import annotations

import subprocess
import sys

import pytest

from eventsae.experiments.engine.db import db_path
from eventsae.experiments.engine.runner import run_trials
from eventsae.experiments.engine.trials import Condition
from eventsae.experiments.toy import FEATURE_PLUS_X, TOY_SITE, toy_engine, toy_factories
from eventsae.rundir import StageBusyError

SWEEP = """
import sys
from eventsae.experiments.engine.runner import run_trials
from eventsae.experiments.toy import FEATURE_PLUS_X, TOY_SITE, toy_engine, toy_factories
from eventsae.experiments.engine.trials import Condition
from eventsae.rundir import stage_lock
from pathlib import Path
path = Path(sys.argv[1])
with stage_lock(path.parent):  # as a sweep in progress holds it
    print("held", flush=True)
    sys.stdin.readline()
"""


def _zero(f):
    return Condition(kind="latent_edit", site=TOY_SITE, features=(f,), alpha=0.0, token_kind="action")


def test_a_second_sweep_on_one_database_is_refused(tmp_path):
    path = db_path(tmp_path)
    holder = subprocess.Popen([sys.executable, "-c", SWEEP, str(path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        with pytest.raises(StageBusyError, match=f"in use by pid {holder.pid}"):
            run_trials(path, toy_engine(n_seeds=4, batch_size=4), [_zero(FEATURE_PLUS_X)], progress=False,
                       **toy_factories())
    finally:
        holder.communicate("\n", timeout=60)
    s = run_trials(path, toy_engine(n_seeds=4, batch_size=4), [_zero(FEATURE_PLUS_X)], progress=False, **toy_factories())
    assert s.n_run > 0


HOLD_WRITE = """
import sqlite3, sys
conn = sqlite3.connect(sys.argv[1], isolation_level=None)
conn.execute("BEGIN EXCLUSIVE")  # a write transaction left open, as a sqlite3 shell or a stuck program would
print("held", flush=True)
sys.stdin.readline()
"""


def test_a_database_locked_by_another_process_names_it_and_its_pid(tmp_path, monkeypatch):
    """A trial database held by another process: refused within the open timeout, naming the file and the pid
    (69 s of silence and a bare 'database is locked' before)."""
    import eventsae.experiments.engine.db as db
    from eventsae.experiments.engine.db import TrialDB
    from eventsae.rundir import RunDirError

    monkeypatch.setattr(db, "OPEN_TIMEOUT_S", 0.5)
    path = db_path(tmp_path)
    TrialDB.open(path, toy_engine(n_seeds=2, batch_size=2)).close()
    holder = subprocess.Popen([sys.executable, "-c", HOLD_WRITE, str(path)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        with pytest.raises(RunDirError, match=rf"{path} is locked by another process \(pid {holder.pid}\)"):
            TrialDB.open(path, toy_engine(n_seeds=2, batch_size=2))
    finally:
        holder.communicate("\n", timeout=60)


def test_a_damaged_engine_config_is_named_and_an_empty_database_pins_nothing(tmp_path):
    import sqlite3

    from eventsae.experiments.engine.db import TrialDB
    from eventsae.rundir import RunDirError

    path = db_path(tmp_path)
    TrialDB.open(path, toy_engine(n_seeds=2, batch_size=2)).close()
    # no trial yet: another engine config replaces the stored one (it was refused, naming keys, before)
    TrialDB.open(path, toy_engine(n_seeds=3, batch_size=3)).close()
    assert TrialDB.open(path).engine == toy_engine(n_seeds=3, batch_size=3)
    run_trials(path, toy_engine(n_seeds=3, batch_size=3), [_zero(FEATURE_PLUS_X)], progress=False, **toy_factories())
    with pytest.raises(RunDirError, match="different engine config"):  # with trials, it pins
        TrialDB.open(path, toy_engine(n_seeds=2, batch_size=2))
    for value, match in (("{not json", "is not a JSON object"), ('{"colour": 1}', "is not an engine config")):
        conn = sqlite3.connect(str(path), isolation_level=None)
        conn.execute("UPDATE meta SET value = ? WHERE key = 'engine'", (value,))
        conn.close()
        with pytest.raises(RunDirError, match=rf"{path}: the trial database's meta.engine {match}"):
            TrialDB.open(path)
