"""The trial database: one writer at a time, and a second one is refused with the holder's pid."""

from __future__ import annotations

import subprocess
import sys

import pytest

from eventsae.experiments.db import db_path
from eventsae.experiments.runner import run_trials
from eventsae.experiments.toy import FEATURE_PLUS_X, TOY_SITE, toy_engine, toy_factories
from eventsae.experiments.trials import Condition
from eventsae.rundir import StageBusyError

SWEEP = """
import sys
from eventsae.experiments.runner import run_trials
from eventsae.experiments.toy import FEATURE_PLUS_X, TOY_SITE, toy_engine, toy_factories
from eventsae.experiments.trials import Condition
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
