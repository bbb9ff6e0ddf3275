"""One writer per stage: a second process on a stage another one holds is refused, naming the holder's pid."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from eventsae.rundir import StageBusyError, mark_complete, prepare_stage, stage_lock

HOLD = """
import sys, time
from eventsae.rundir import prepare_stage
prepare_stage(sys.argv[1], {"a": 1})
print("held", flush=True)
time.sleep(60)
"""


@pytest.fixture
def holder(tmp_path):
    """A process that prepared (and so holds) the stage ``tmp_path/stage``."""
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path / "stage")], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
    yield proc
    proc.kill()
    proc.wait()


def test_a_second_process_is_refused_naming_the_holder(tmp_path, holder):
    with pytest.raises(StageBusyError, match=f"in use by pid {holder.pid}"):
        prepare_stage(tmp_path / "stage", {"a": 1})
    with pytest.raises(StageBusyError, match=f"pid {holder.pid}"):
        with stage_lock(tmp_path / "stage"):
            pass


def test_a_killed_holder_leaves_no_lock(tmp_path, holder):
    holder.kill()
    holder.wait()
    assert prepare_stage(tmp_path / "stage", {"a": 1}) is True


def test_one_process_may_nest_and_complete_releases(tmp_path):
    stage = tmp_path / "stage"
    prepare_stage(stage, {"a": 1})
    with stage_lock(stage):
        with stage_lock(stage):
            pass
    prepare_stage(stage, {"a": 1})  # a resume in the same process
    probe = subprocess.run([sys.executable, "-c", "import sys; from eventsae.rundir import stage_lock\n"
                            "with stage_lock(sys.argv[1]): pass", str(stage)], capture_output=True, text=True)
    assert probe.returncode != 0 and f"pid {os.getpid()}" in probe.stderr
    mark_complete(stage)
    deadline = time.time() + 30
    probe = subprocess.run([sys.executable, "-c", "import sys; from eventsae.rundir import stage_lock\n"
                            "with stage_lock(sys.argv[1]): print('ok')", str(stage)], capture_output=True, text=True,
                           timeout=deadline - time.time())
    assert probe.returncode == 0 and probe.stdout.strip() == "ok", probe.stderr
