"""The study never skips a stage over outputs made with other settings."""

from __future__ import annotations

import pytest

from eventsae import rundir
from eventsae.config import RecordSettings
from eventsae.layout import RunLayout
from eventsae.pipeline import get_stage
from eventsae.recording import pinned_config
from eventsae.rundir import RunDirError
from eventsae.study import profile_config, stage_done


def _fake_complete(stage_dir, config: dict, ignore=()) -> None:
    rundir.prepare_stage(stage_dir, config, ignore_keys=ignore)
    (stage_dir / "part").write_text("data")
    rundir.mark_complete(stage_dir, {})


def test_a_recording_made_with_other_settings_is_not_skipped(tmp_path):
    cfg = profile_config("quick")
    plan = cfg.policies[0]
    st = get_stage("record")
    lay = RunLayout(tmp_path).sub_run(plan.name)
    recorded = pinned_config(st.configure(cfg, plan)) | {"policy_name": "token-vla"}  # what record writes
    _fake_complete(lay.rollouts, recorded)
    assert stage_done(tmp_path, cfg, plan, "record")
    edited = cfg.model_copy(update={"record": RecordSettings(episodes_per_task=3, batch_size=8)})
    assert not stage_done(tmp_path, edited, plan, "record")
    # running it then refuses, naming the key, instead of mixing the recordings
    with pytest.raises(RunDirError, match="keys differ: episodes_per_task"):
        rundir.prepare_stage(lay.rollouts, pinned_config(st.configure(edited, plan)), ignore_keys=("threads", "policy_name"))


@pytest.mark.parametrize("stage,field,value", [("keyframes", "eta", 0.123), ("events", "clip_radius", 3)])
def test_event_stages_made_with_other_settings_are_not_skipped(tmp_path, stage, field, value):
    cfg = profile_config("quick")
    plan = cfg.policies[1]
    st = get_stage(stage)
    lay = RunLayout(tmp_path).sub_run(plan.name)
    _fake_complete(lay.events_stage(stage), st.configure(cfg, plan).model_dump())
    lay.keyframes.parent.mkdir(parents=True, exist_ok=True)
    lay.keyframes.write_bytes(b"")
    assert stage_done(tmp_path, cfg, plan, stage)
    section = dict(getattr(cfg, stage)) | {field: value}
    assert not stage_done(tmp_path, cfg.model_copy(update={stage: section}), plan, stage)
