"""A stage is done only while what it wrote and what it read are those its COMPLETE marker fingerprinted.

Each case damages a copy of the toy sub-run (or a file the case makes) the way a user would (a deleted or
truncated output, an SAE trained again with another width, a recording left unfinished) and checks that the
stage runs again, or refuses naming the file and the command, instead of skipping.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from eventsae import rundir
from eventsae.layout import RunLayout
from eventsae.rundir import RunDirError

SMALL_SAE = dict(d_sae=32, k=2, steps=20, batch_size=64, lr=5e-3, threads=1, checkpoint_every=10, max_eval_rows=2000,
                 norm_sample_rows=512)


# ---------------------------------------------------------------------------------------
# The marker itself


def test_fingerprint_sees_deletion_truncation_and_metadata_edits(tmp_path):
    d = tmp_path / "store"
    (d / "chunks").mkdir(parents=True)
    (d / "zarr.json").write_text(json.dumps({"dtype": "float16"}))
    (d / "chunks" / "0").write_bytes(np.arange(100_000, dtype=np.float32).tobytes())  # large: head + tail hashed
    fp = rundir.fingerprint(d)
    assert fp == rundir.fingerprint(d) and fp["files"] == 2
    (d / "zarr.json").write_text(json.dumps({"dtype": "int16  "}))  # same size, other content
    assert rundir.fingerprint(d) != fp
    (d / "zarr.json").write_text(json.dumps({"dtype": "float16"}))
    assert rundir.fingerprint(d) == fp
    with (d / "chunks" / "0").open("r+b") as f:
        f.truncate(1000)
    assert rundir.fingerprint(d)["size"] < fp["size"]
    assert rundir.fingerprint(tmp_path / "nothing") is None


def test_marker_verifies_outputs_and_inputs_and_names_what_changed(tmp_path):
    stage, upstream = tmp_path / "stage", tmp_path / "up.parquet"
    stage.mkdir()
    upstream.write_bytes(b"x" * 50)
    (stage / "out.bin").write_bytes(b"y" * 50)
    rundir.mark_complete(stage, {"n": 1}, outputs=[stage / "out.bin"], inputs=[upstream])
    assert rundir.is_complete(stage) and json.loads((stage / "COMPLETE.json").read_text())["n"] == 1
    upstream.write_bytes(b"x" * 49)
    assert rundir.completion_problem(stage) == f"input {upstream.resolve()} changed since the stage completed (size 50 -> 49)"
    upstream.write_bytes(b"x" * 50)
    (stage / "out.bin").unlink()
    assert "output" in rundir.completion_problem(stage) and "out.bin is missing" in rundir.completion_problem(stage)
    with pytest.raises(RunDirError, match=r"out.bin is missing; run `eventsae thing` first"):
        rundir.require_complete(stage, "`eventsae thing`")
    # reopening removes the stale marker and the outputs named, so the stage runs from scratch
    (stage / "out.bin").write_bytes(b"z")
    assert "out.bin" in rundir.reopen_stage(stage, [stage / "out.bin"])
    assert not (stage / "COMPLETE.json").exists() and not (stage / "out.bin").exists()
    assert rundir.reopen_stage(stage) is None  # nothing to reopen
    # a stage cannot claim an output it did not write
    with pytest.raises(RunDirError, match="without its outputs"):
        rundir.mark_complete(stage, outputs=[stage / "never.bin"])


def test_a_moved_run_still_verifies(tmp_path):
    run = tmp_path / "a"
    (run / "stage").mkdir(parents=True)
    (run / "input.txt").write_text("in")
    (run / "stage" / "out.txt").write_text("out")
    rundir.mark_complete(run / "stage", outputs=[run / "stage" / "out.txt"], inputs=[run / "input.txt"])
    shutil.move(run, tmp_path / "b")
    assert rundir.is_complete(tmp_path / "b" / "stage")


# ---------------------------------------------------------------------------------------
# Stages on the toy sub-run


def test_a_truncated_sae_is_trained_again_not_skipped(toy_copy, toy_site, caplog):
    from eventsae.pipeline import SAEStageConfig, get_stage
    from eventsae.sae.config import SAETrainConfig
    from eventsae.sae.training import train_site

    shutil.rmtree(RunLayout(toy_copy).sae(toy_site), ignore_errors=True)
    cfg = SAETrainConfig(**SMALL_SAE)
    train_site(toy_copy, toy_site, cfg, progress=False)
    weights = RunLayout(toy_copy).sae(toy_site) / "sae_weights.safetensors"
    size = weights.stat().st_size
    stage = get_stage("sae")
    stage_cfg = SAEStageConfig(sites=[toy_site], train=cfg)
    assert stage.is_done(RunLayout(toy_copy), stage_cfg)
    with weights.open("r+b") as f:
        f.truncate(size // 2)
    assert not stage.is_done(RunLayout(toy_copy), stage_cfg)
    with caplog.at_level(logging.WARNING, logger="eventsae.sae"):
        train_site(toy_copy, toy_site, cfg, progress=False)
    assert "training again from scratch" in caplog.text and "sae_weights.safetensors changed" in caplog.text
    assert weights.stat().st_size == size and stage.is_done(RunLayout(toy_copy), stage_cfg)


def test_codes_and_rankings_follow_a_retrained_sae(toy_copy, toy_site):
    """After the SAE is trained again with another width, codes and rankings are made again from it (they were
    reused, from the old SAE, before)."""
    from eventsae.experiments.context import ensure_codes
    from eventsae.ranking.codes import AggregationConfig
    from eventsae.ranking.scoring import RankConfig, rank
    from eventsae.sae.config import SAETrainConfig
    from eventsae.sae.training import train_site

    agg = AggregationConfig()
    for d_sae in (32, 48):
        shutil.rmtree(RunLayout(toy_copy).sae(toy_site), ignore_errors=True)
        train_site(toy_copy, toy_site, SAETrainConfig(**{**SMALL_SAE, "d_sae": d_sae}), progress=False)
        codes = ensure_codes(toy_copy, toy_site, agg, progress=False)
        assert codes.n_features == d_sae
        assert not rundir.is_complete(RunLayout(toy_copy).rankings(toy_site))  # made from the codes before
        out = rank(toy_copy, RankConfig(site=toy_site, k=1), codes=codes, progress=False)
        with np.load(out / "scores.npz") as f:
            assert f["R_task"].shape == (d_sae,)


def test_deleted_ranking_inputs_make_the_ranking_stale(toy_copy, toy_site):
    lay = RunLayout(toy_copy)
    assert rundir.is_complete(lay.rankings(toy_site))
    labels = json.loads(lay.labels.read_text())
    labels[next(iter(labels))]["phrase"] = "another phrase"
    lay.labels.write_text(json.dumps(labels))
    assert "labels.json changed" in rundir.completion_problem(lay.rankings(toy_site))


def test_an_unfinished_recording_is_refused_downstream(toy_copy, toy_site):
    """A killed record leaves no COMPLETE marker: SAE training and codes refuse, naming the command that finishes
    it (they ran on the episodes there so far, and were later skipped with the rest left out, before)."""
    from eventsae.events.keyframes import KeyframesConfig, run_keyframes
    from eventsae.experiments.context import ensure_codes
    from eventsae.ranking.codes import AggregationConfig
    from eventsae.sae.config import SAETrainConfig
    from eventsae.sae.training import train_site

    lay = RunLayout(toy_copy)
    (lay.rollouts / "COMPLETE.json").unlink()
    shutil.rmtree(lay.root / "codes")
    want = rf"{lay.rollouts} is not complete .*eventsae record --run {toy_copy}"
    with pytest.raises(RunDirError, match=want):
        train_site(toy_copy, toy_site, SAETrainConfig(**SMALL_SAE), progress=False)
    with pytest.raises(RunDirError, match=want):
        ensure_codes(toy_copy, toy_site, AggregationConfig(), progress=False)
    shutil.rmtree(lay.events_stage("keyframes"))
    with pytest.raises(RunDirError, match=want):
        run_keyframes(toy_copy, KeyframesConfig(eta=0.01))


def test_record_re_records_a_missing_episode_and_refuses_a_damaged_one(tmp_path, caplog):
    """A deleted episode is recorded again; a file changed under a complete recording (which rows are right cannot
    be told) is refused naming the file, instead of being skipped as complete."""
    import importlib.util

    from eventsae.recording import RecordConfig, record

    spec = importlib.util.spec_from_file_location("policies_conftest_vs", Path(__file__).parents[1] / "policies" / "conftest.py")
    pol = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(pol)
    ckpt = tmp_path / "tiny-token"
    pol.tiny_policy("token", seed=1).save(ckpt)
    run = tmp_path / "run"
    cfg = RecordConfig(policy=str(ckpt), tasks=["reach-v3"], episodes_per_task=2, batch_size=2, max_steps=6,
                       sites=["backbone.blocks.1.hook_resid_post"])
    record(run, cfg)
    lay = RunLayout(run)
    assert rundir.is_complete(lay.rollouts)
    first = sorted(lay.episodes.glob("*.parquet"))[0]
    good = first.read_bytes()
    first.unlink()
    with caplog.at_level(logging.WARNING, logger="eventsae"):
        record(run, cfg)
    assert "recording them again" in caplog.text and first.exists() and rundir.is_complete(lay.rollouts)
    first.write_bytes(good[: len(good) - 9])
    assert not rundir.is_complete(lay.rollouts)
    with pytest.raises(RunDirError, match=rf"changed since the stage completed: {first} changed \(size \d+ -> \d+\).*the "
                                          "recording is damaged"):
        record(run, cfg)
    first.write_bytes(good)  # restored: complete again
    assert rundir.is_complete(lay.rollouts)
    assert record(run, cfg)["new_episodes"] == 0  # a skipped record says it recorded nothing (it said "(2 new)")


def test_store_metadata_is_cross_checked_against_meta_json(toy_copy, toy_site):
    """rows.zarr/zarr.json edited from float32 to int32 (same width: the bytes would be reinterpreted): reads, codes
    and SAE training refuse, naming both files (they ran on the reinterpreted bits before)."""
    from eventsae.sae.data import SAEDataError, SiteRows
    from eventsae.store import ActivationStore

    zjson = RunLayout(toy_copy).activations(toy_site) / "rows.zarr" / "zarr.json"
    meta = json.loads(zjson.read_text())
    assert meta["data_type"] == "float32"
    meta["data_type"] = "int32"
    zjson.write_text(json.dumps(meta))
    store = ActivationStore.open(RunLayout(toy_copy).activations(toy_site))
    with pytest.raises(RunDirError, match=r"zarr.json says dtype int32.*meta.json says dtype float32"):
        store.read(0, 4)
    with pytest.raises(SAEDataError, match="metadata was changed"):
        SiteRows(store)


# ---------------------------------------------------------------------------------------
# Library errors as one line naming the file


def _rewrite_parquet(path: Path, change) -> None:
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    pq.write_table(change(table), path)


def test_a_table_of_another_schema_or_without_its_metadata_is_named(toy_copy, toy_site):
    """An episode table with a column of another type, an index file rewritten without its row metadata or without
    the row column: one RunDirError naming the file (ArrowInvalid 'Schema at index 3 was different', KeyError
    b'row_start' and 'No match for FieldRef' before)."""
    import pyarrow as pa

    from eventsae.layout import episode_file
    from eventsae.rollouts import Rollouts
    from eventsae.store import ActivationStore

    lay = RunLayout(toy_copy)
    ep = sorted(lay.episodes.glob("*.parquet"))[3]
    _rewrite_parquet(ep, lambda t: t.set_column(t.schema.get_field_index("t"), "t", pa.array(
        [float(x) for x in t.column("t").to_pylist()])))
    with pytest.raises(RunDirError, match=rf"{ep} has another schema than .*t: double"):
        Rollouts.open(toy_copy).steps()
    store = ActivationStore.open(RunLayout(toy_copy).activations(toy_site))
    idx = store.path / "index" / episode_file(store.episodes()[2])
    _rewrite_parquet(idx, lambda t: t.replace_schema_metadata(None))
    with pytest.raises(RunDirError, match=rf"{idx} has no readable row_stop"):
        _ = store.n_rows
    _rewrite_parquet(idx, lambda t: t.drop_columns(["row"]))
    with pytest.raises(RunDirError, match=rf"{idx} lacks the columns \['row'\]"):
        store.index(columns=["row", "step"])


def test_a_stage_config_that_is_not_a_mapping_is_named(toy_copy, toy_site):
    """`echo [] > rollouts/config.json`, and a config.json that is not UTF-8: one line naming the file (an
    AttributeError before)."""
    from eventsae.ranking.scoring import RankConfig, rank

    cfg = RunLayout(toy_copy).rankings(toy_site) / "config.json"
    cfg.write_text("[]")
    with pytest.raises(RunDirError, match=rf"{cfg} holds list, not a stage config"):
        rank(toy_copy, RankConfig(site=toy_site, k=3), progress=False)
    cfg.write_bytes(b"\xff\xfe{")
    with pytest.raises(RunDirError, match=rf"{cfg} is not UTF-8"):
        rank(toy_copy, RankConfig(site=toy_site, k=3), progress=False)


def test_a_frames_array_with_another_dtype_is_named(toy_copy):
    from eventsae.layout import episode_name
    from eventsae.rollouts import Rollouts

    zjson = RunLayout(toy_copy).rollouts / "frames.zarr" / episode_name(2) / "zarr.json"
    meta = json.loads(zjson.read_text())
    meta["data_type"] = "int8"
    zjson.write_text(json.dumps(meta))
    rollouts = Rollouts.open(toy_copy)
    assert rollouts.frames(1).dtype == np.uint8
    with pytest.raises(RunDirError, match=rf"{zjson.parent}/zarr.json says dtype int8.*frames are uint8"):
        rollouts.frames(2)


def test_record_warns_when_the_disk_may_not_hold_the_frames(tmp_path, monkeypatch, caplog):
    import shutil as sh

    import eventsae.recording as recording
    from eventsae.recording import RecordConfig, episode_plan, frame_bytes_bound

    cfg = RecordConfig(suite="default", tasks=["reach-v3"], episodes_per_task=3, image_size=32)
    plan = episode_plan(cfg, ["reach-v3"])
    assert frame_bytes_bound(cfg, plan) == 3 * 32 * 32 * 3 * 130  # reach-v3's 130 steps, uncompressed
    monkeypatch.setattr(sh, "disk_usage", lambda path: sh._ntuple_diskusage(10**9, 10**9 - 1000, 1000))
    with caplog.at_level(logging.WARNING, logger="eventsae"):
        recording._warn_if_the_disk_may_not_hold(tmp_path, cfg, plan)
    assert "may need up to 0.0 GB" in caplog.text and "0.0 GB free" in caplog.text


def test_the_disk_estimate_uses_the_horizon_the_envs_will_run(tmp_path, monkeypatch):
    """On LIBERO a real VLA's protocol sets the episode length per suite (LeRobot's 280 steps on libero_spatial, where
    the table says OpenVLA's 220): the estimate counts those; a --max-steps cap counts instead; record() passes the
    policy's protocol."""
    import eventsae.recording as recording
    from eventsae.envs.libero_suites import LIBERO_TASKS
    from eventsae.envs.worlds import spec_protocol
    from eventsae.recording import RecordConfig, episode_plan, frame_bytes_bound

    task = LIBERO_TASKS["libero_spatial"][0][0]
    cfg = RecordConfig(world="libero", suite="libero_spatial", tasks=[task], episodes_per_task=2, image_size=32)
    plan = episode_plan(cfg, [task])
    lerobot, openvla = spec_protocol("lerobot:pi0", "libero"), None
    assert lerobot is not None and lerobot.horizons["libero_spatial"] == 280
    frame = 32 * 32 * 3
    assert frame_bytes_bound(cfg, plan, openvla) == 2 * frame * 220  # the table's horizon
    assert frame_bytes_bound(cfg, plan, lerobot) == 2 * frame * 280  # the protocol's, as the env runs it
    capped = cfg.model_copy(update={"max_steps": 50})
    assert frame_bytes_bound(capped, plan, lerobot) == 2 * frame * 50
    mw = RecordConfig(tasks=["reach-v3"], episodes_per_task=1, image_size=32)  # Meta-World applies no protocol
    assert frame_bytes_bound(mw, episode_plan(mw, ["reach-v3"]), lerobot) == frame * 130

    seen = []

    def bound(cfg, plan, protocol=None):
        seen.append(protocol)
        raise RuntimeError("stop here")

    class Policy:  # stands in for a real VLA: record() reads its protocol before the estimate
        def eval_protocol(self, world):
            return lerobot

    import eventsae.policies.resolve as resolve

    monkeypatch.setattr(resolve, "open_policy", lambda spec: Policy())
    monkeypatch.setattr(resolve, "policy_label", lambda policy, spec: "stand-in")
    monkeypatch.setattr(recording, "_check_inputs", lambda cfg, policy: None)
    monkeypatch.setattr(recording, "frame_bytes_bound", bound)
    with pytest.raises(RuntimeError, match="stop here"):
        recording.record(tmp_path / "run", cfg)
    assert seen == [lerobot]
