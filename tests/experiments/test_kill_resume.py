"""Kill a sweep with SIGKILL in the middle, restart it, and compare with an uninterrupted sweep."""

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd

from eventsae.experiments.engine.db import TrialDB, db_path

SWEEP = r"""
import json, sys
from eventsae.experiments.engine.db import db_path
from eventsae.experiments.engine.runner import run_trials
from eventsae.experiments.toy import TOY_SITE, toy_engine, toy_factories
from eventsae.experiments.engine.trials import Condition
run, delay = sys.argv[1], float(sys.argv[2])
engine = toy_engine(n_seeds=8, tasks=("reach-right", "reach-up"), batch_size=4, group_rows=12)
conds = [Condition(kind="latent_edit", site=TOY_SITE, features=(f,), alpha=a, token_kind="action")
         for f in (0, 2, 7) for a in (0.0, 0.5)]
s = run_trials(db_path(run), engine, conds, progress=False, **toy_factories(step_delay=delay))
print(json.dumps(s.__dict__))
"""
# 7 conditions x 2 tasks x 2 batches of 4 seeds = 28 batches, 112 trials, run in groups of up to 3 batches.
N_TRIALS = 112


def _run(run: Path, delay: float) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2] / "src"))
    return subprocess.Popen([sys.executable, "-c", SWEEP, str(run), str(delay)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _count(path: Path) -> int:
    if not path.exists():
        return 0
    try:
        with sqlite3.connect(str(path), timeout=5) as c:
            return int(c.execute("SELECT COUNT(*) FROM trials").fetchone()[0])
    except sqlite3.OperationalError:
        return 0


def _table(run: Path) -> pd.DataFrame:
    with TrialDB.open(db_path(run)) as db:
        df = db.trials(with_paths=True)
    df["ee_path"] = df["ee_path"].map(lambda a: a.tobytes())
    df["diagnostics"] = df["diagnostics"].map(lambda d: sorted(d.items()))
    return df


def test_sigkill_mid_sweep_then_restart_matches_uninterrupted(tmp_path):
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    proc = _run(killed, delay=0.01)
    deadline = time.time() + 120
    while _count(db_path(killed)) < 12 and time.time() < deadline:  # a few batches committed
        time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    before = _count(db_path(killed))
    assert 12 <= before < N_TRIALS and before % 4 == 0  # whole batches only (groups commit at once)
    restart = _run(killed, delay=0.0)
    out, err = restart.communicate(timeout=300)
    assert restart.returncode == 0, err
    import json

    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["n_done_before"] == before and summary["n_run"] == N_TRIALS - before  # nothing lost, nothing repeated
    exec(compile(SWEEP.replace("sys.argv[1], float(sys.argv[2])", f"{str(clean)!r}, 0.0"), "sweep", "exec"), {})  # in-process
    a, b = _table(killed), _table(clean)
    assert len(a) == N_TRIALS
    cols = [c for c in a.columns]
    pd.testing.assert_frame_equal(a[cols].reset_index(drop=True), b[cols].reset_index(drop=True))
