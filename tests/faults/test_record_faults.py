"""The record stage over damaged, concurrent and mis-configured runs: never success over wrong data."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

from eventsae.recording import RecordConfig, record
from eventsae.rollouts import Rollouts
from eventsae.rundir import RunDirError
from eventsae.sites import SiteError
from eventsae.store import ActivationStore

SITES = ["backbone.blocks.0.hook_resid_post", "expert.blocks.1.hook_resid_post"]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    spec = importlib.util.spec_from_file_location("pol_conftest", Path(__file__).parents[1] / "policies" / "conftest.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    path = tmp_path_factory.mktemp("ckpt") / "tiny-flow"
    mod.tiny_policy("flow", seed=0).save(path)
    return path


def _cfg(ckpt, **over):
    base = dict(policy=str(ckpt), tasks=["reach-v3"], episodes_per_task=3, sites=SITES, batch_size=3, max_steps=6)
    return RecordConfig(**{**base, **over})


def _consistent(run: Path, n_episodes: int) -> None:
    """Every planned episode is on disk once, and each site's index names exactly the rows it holds."""
    assert sorted(Rollouts.open(run).episode_table()["episode"]) == list(range(n_episodes))
    for s in SITES:
        st = ActivationStore.open(run / "activations" / s)
        assert st.episodes() == list(range(n_episodes))
        assert int(st.index()["row"].max()) + 1 == st.n_rows


def test_a_deleted_episode_is_recorded_again_not_reported_done(tmp_path, ckpt):
    run = tmp_path / "run"
    record(run, _cfg(ckpt))
    (run / "rollouts" / "episodes" / "episode_000001.parquet").unlink()
    (run / "activations" / SITES[1] / "index" / "episode_000002.parquet").unlink()
    summary = record(run, _cfg(ckpt))
    assert summary["episodes"] == 3 and summary["new_episodes"] >= 1
    _consistent(run, 3)


def test_a_resume_with_another_batch_size_is_refused(tmp_path, ckpt):
    run = tmp_path / "run"
    record(run, _cfg(ckpt))
    with pytest.raises(RunDirError, match="keys differ: batch_size"):
        record(run, _cfg(ckpt, batch_size=1))


def test_a_failed_first_attempt_does_not_pin_its_config(tmp_path, ckpt):
    run = tmp_path / "run"
    with pytest.raises(SiteError, match="blocks.99"):
        record(run, _cfg(ckpt, sites=["backbone.blocks.99.hook_resid_post"]))  # refused before any rollout
    record(run, _cfg(ckpt, episodes_per_task=2))  # the corrected command runs
    _consistent(run, 2)


WRITER = """
import sys
from eventsae.recording import RecordConfig, record
cfg = RecordConfig(policy=sys.argv[2], tasks=["reach-v3"], episodes_per_task=4, sites={sites!r}, batch_size=int(sys.argv[3]),
                   max_steps=6)
print(record(sys.argv[1], cfg)["new_episodes"])
"""


def test_two_writers_on_one_run_one_is_refused(tmp_path, ckpt):
    run = tmp_path / "run"
    code = WRITER.format(sites=SITES)
    procs = [subprocess.Popen([sys.executable, "-c", code, str(run), str(ckpt), b], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for b in ("2", "1")]
    outs = [p.communicate(timeout=600) for p in procs]
    codes = [p.returncode for p in procs]
    assert sorted(codes) == [0, 1], outs
    loser = outs[codes.index(1)][1]
    assert "in use by pid" in loser, loser
    _consistent(run, 4)
