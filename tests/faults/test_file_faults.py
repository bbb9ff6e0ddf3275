"""Deleted, truncated and corrupt files of each store, read by the next stage's command: one line naming the
file, exit code 1, and nothing reported as done."""

from __future__ import annotations

import errno

import pytest

from eventsae.cli import run


def _one_line_error(capsys, argv, code=1) -> str:
    rc = run(argv)
    err = capsys.readouterr().err.strip()
    assert rc == code, (rc, err)
    assert err.startswith("error:") and "\n" not in err, err
    return err


def _truncate(path, keep=10):
    path.write_bytes(path.read_bytes()[:keep])


def test_report_over_a_truncated_keyframes_table(toy_copy, capsys):
    _truncate(toy_copy / "events" / "keyframes.parquet")
    assert "keyframes.parquet" in _one_line_error(capsys, ["report", "--run", str(toy_copy)])


def test_report_over_corrupt_labels(toy_copy, capsys):
    (toy_copy / "events" / "labels.json").write_text("{not json")
    assert "labels.json" in _one_line_error(capsys, ["report", "--run", str(toy_copy)])


def test_experiments_over_a_corrupt_rankings_json(toy_copy, toy_site):
    from eventsae.ranking.scoring import RankingResult
    from eventsae.rundir import RunDirError

    (toy_copy / "rankings" / toy_site / "rankings.json").write_text("{not json")
    with pytest.raises(RunDirError, match="rankings.json"):
        RankingResult.open(toy_copy / "rankings" / toy_site)


def test_rank_without_clusters(toy_copy, capsys, toy_site):
    (toy_copy / "events" / "clusters.parquet").unlink()
    import shutil

    shutil.rmtree(toy_copy / "rankings")
    err = _one_line_error(capsys, ["rank", "--run", str(toy_copy), "--site", toy_site])
    assert "clusters.parquet" in err
    assert not (toy_copy / "rankings" / toy_site / "COMPLETE.json").exists()


def test_rank_over_a_truncated_clusters_table(toy_copy, capsys, toy_site):
    import shutil

    shutil.rmtree(toy_copy / "rankings")
    _truncate(toy_copy / "events" / "clusters.parquet")
    err = _one_line_error(capsys, ["rank", "--run", str(toy_copy), "--site", toy_site])
    assert "clusters.parquet" in err


def test_events_without_keyframes(toy_copy, capsys):
    (toy_copy / "events" / "keyframes.parquet").unlink()
    assert "keyframes.parquet" in _one_line_error(capsys, ["events", "--run", str(toy_copy)])


def test_keyframes_of_a_run_that_does_not_exist(tmp_path, capsys):
    missing = tmp_path / "nope"
    err = _one_line_error(capsys, ["keyframes", "--run", str(missing)])
    assert str(missing) in err
    assert not missing.exists()


def _codes_error(sub, site) -> str:
    """The one line `eventsae codes` prints when computing the toy SAE's codes fails."""
    from eventsae.cli import describe_error
    from eventsae.experiments.toy import toy_sae
    from eventsae.ranking.codes import CodesConfig, compute_codes

    with pytest.raises(Exception) as exc:  # noqa: B017 - whatever it is, it must map to one line
        compute_codes(sub, toy_sae(site), CodesConfig(site=site), progress=False)
    described = describe_error(exc.value)
    assert described is not None, f"a traceback: {exc.value!r}"
    return described[0]


def test_codes_over_a_truncated_activation_index(toy_copy, capsys, toy_site):
    import shutil

    shutil.rmtree(toy_copy / "codes")
    index = sorted((toy_copy / "activations" / toy_site / "index").glob("*.parquet"))[1]
    _truncate(index)
    assert index.name in _codes_error(toy_copy, toy_site)


def test_codes_over_a_deleted_activation_chunk(toy_copy, capsys, toy_site):
    import shutil

    shutil.rmtree(toy_copy / "codes")
    chunk = next((toy_copy / "activations" / toy_site / "rows.zarr" / "c").rglob("0"))
    if chunk.is_dir():
        chunk = next(p for p in chunk.rglob("*") if p.is_file())
    chunk.unlink()
    err = _codes_error(toy_copy, toy_site)
    assert "rows.zarr" in err and "missing" in err
    assert not any((toy_copy / "codes").rglob("COMPLETE.json"))


def test_report_over_a_garbage_trial_database(toy_copy, capsys):
    (toy_copy / "experiments" / "trials.sqlite").write_bytes(b"this is not a database" * 100)
    from eventsae.experiments.engine.db import TrialDB
    from eventsae.rundir import RunDirError

    with pytest.raises(RunDirError, match="trials.sqlite is not a readable trial database"):
        TrialDB.open(toy_copy / "experiments" / "trials.sqlite")


def test_a_read_only_disk_is_one_line_and_no_complete(toy_copy, capsys, toy_site, monkeypatch):
    import shutil
    import tempfile

    shutil.rmtree(toy_copy / "rankings")

    def read_only(*args, dir=None, **kw):  # noqa: A002 - tempfile's own keyword
        raise OSError(errno.EROFS, "Read-only file system", str(dir))

    monkeypatch.setattr(tempfile, "mkstemp", read_only)
    err = _one_line_error(capsys, ["rank", "--run", str(toy_copy), "--site", toy_site])
    assert "Read-only file system" in err
    assert not (toy_copy / "rankings" / toy_site / "COMPLETE.json").exists()


def test_a_full_disk_is_one_line_and_no_complete(toy_copy, capsys, toy_site, monkeypatch):
    import os
    import shutil

    shutil.rmtree(toy_copy / "rankings")
    real_fsync = os.fsync

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    try:
        err = _one_line_error(capsys, ["rank", "--run", str(toy_copy), "--site", toy_site])
    finally:
        monkeypatch.setattr(os, "fsync", real_fsync)
    assert "No space left on device" in err
    assert not (toy_copy / "rankings" / toy_site / "COMPLETE.json").exists()
    assert not list((toy_copy / "rankings" / toy_site).glob(".*.tmp")), "a temporary file was left behind"


def test_k_above_the_rankings_top_k_is_refused_before_any_trial(toy_copy, capsys, toy_site):
    db = toy_copy / "experiments" / "trials.sqlite"
    before = db.stat().st_size
    err = _one_line_error(capsys, ["evaluate", "zero-out", "--world", "toy", "--run", str(toy_copy), "--site", toy_site,
                                   "--k", "9", "--episodes", "2"])
    assert "top-9" in err and "top-3" in err
    assert db.stat().st_size == before
