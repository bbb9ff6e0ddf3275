"""Run-directory bookkeeping and the activation store."""

import json

import numpy as np
import pytest

from eventsae.rundir import RunDirError, prepare_stage
from eventsae.store import INDEX_COLUMNS, ActivationStore, ActivationWriter


def _index(n, kind="image"):
    cols = {k: np.zeros(n, np.int32) for k in INDEX_COLUMNS[2:]}
    cols["token_kind"] = np.array([kind] * n)
    return cols


def test_prepare_stage_resume_and_refusals(tmp_path):
    assert prepare_stage(tmp_path / "s", {"a": 1, "b": {"c": 2}}) is False
    assert prepare_stage(tmp_path / "s", {"a": 1, "b": {"c": 2}}) is True
    (tmp_path / "s" / "part.bin").write_bytes(b"data")  # the stage wrote something: its config is pinned
    with pytest.raises(RunDirError, match="keys differ: b.c"):
        prepare_stage(tmp_path / "s", {"a": 1, "b": {"c": 3}})
    meta = json.loads((tmp_path / "s" / "config.json").read_text())
    meta["format_version"] = 999
    (tmp_path / "s" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(RunDirError, match="format version 999"):
        prepare_stage(tmp_path / "s", {"a": 1, "b": {"c": 2}})
    (tmp_path / "s" / "config.json").write_text("{not json")
    with pytest.raises(RunDirError, match="corrupt"):
        prepare_stage(tmp_path / "s", {"a": 1})


def test_a_config_with_no_data_behind_it_is_replaced(tmp_path):
    stage, out = tmp_path / "s", tmp_path / "out"
    assert prepare_stage(stage, {"episodes": -3}, data=[out]) is False  # a run that failed before writing
    assert prepare_stage(stage, {"episodes": 4}, data=[out]) is False  # the corrected command is not refused
    assert json.loads((stage / "config.json").read_text())["config"] == {"episodes": 4}
    out.mkdir()
    (out / "episode_0.parquet").write_bytes(b"x")
    with pytest.raises(RunDirError, match="keys differ: episodes"):
        prepare_stage(stage, {"episodes": 5}, data=[out])


def test_store_roundtrip_and_uncommitted_rows_are_dropped(tmp_path):
    rng = np.random.default_rng(0)
    w = ActivationWriter(tmp_path / "site", site="backbone.blocks.0.hook_resid_post", dim=6, dtype="float32", chunk_rows=4)
    data = {e: rng.standard_normal((3 + e, 6)).astype(np.float32) for e in range(3)}
    for e, rows in data.items():
        w.write_episode(e, rows, _index(len(rows)))
    # A writer killed after appending rows but before committing the index: rows past the commit.
    w._arr.resize((w.n_rows + 5, 6))
    w._arr[w.n_rows:] = 1.0
    s = ActivationStore.open(tmp_path / "site")
    assert s.n_rows == 3 + 4 + 5 and s.episodes() == [0, 1, 2]
    w2 = ActivationWriter(tmp_path / "site", site="backbone.blocks.0.hook_resid_post", dim=6, dtype="float32")
    assert w2._arr.shape[0] == 12
    np.testing.assert_array_equal(s.read(0, 12), np.concatenate([data[0], data[1], data[2]]))
    idx = s.index([1])
    np.testing.assert_array_equal(s.read_rows(idx.row.values[::-1]), data[1][::-1])
    with pytest.raises(IndexError, match="outside the committed range"):
        s.read(0, 13)


def test_store_bad_input(tmp_path):
    w = ActivationWriter(tmp_path / "site", site="s", dim=4)
    with pytest.raises(ValueError, match="expected \\(n, 4\\)"):
        w.write_episode(0, np.zeros((3, 5)), _index(3))
    bad = np.zeros((3, 4))
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="episode 0 row 1 is not finite"):
        w.write_episode(0, bad, _index(3))
    w.write_episode(0, np.zeros((3, 4)), _index(3))
    with pytest.raises(RunDirError, match="already recorded"):
        w.write_episode(0, np.zeros((3, 4)), _index(3))
    with pytest.raises(RunDirError, match="dim=4"):
        ActivationWriter(tmp_path / "site", site="s", dim=8)


def test_predicts_action_token_set_is_stored_and_refused_when_unknown(tmp_path):
    import numpy as np
    import pytest

    from eventsae.rundir import RunDirError
    from eventsae.store import ActivationStore, ActivationWriter, token_set_mask

    w = ActivationWriter(tmp_path / "s", site="backbone.blocks.0.hook_resid_post", dim=2, dtype="float32")
    base = {"step": np.zeros(3), "call": np.zeros(3), "denoise_step": np.full(3, -1), "token_pos": np.arange(3),
            "token_kind": np.array(["image", "state", "action"]), "action_offset": np.full(3, -1),
            "aligned_step": np.zeros(3)}
    w.write_episode(0, np.ones((3, 2)), {**base, "predicts_action": np.array([0, 1, 1])})
    w.write_episode(1, np.ones((3, 2)), base)  # a writer that does not say which rows predict
    idx = ActivationStore.open(tmp_path / "s").index()
    e0, e1 = idx[idx.episode == 0], idx[idx.episode == 1]
    assert token_set_mask(e0, "predicts_action").tolist() == [False, True, True]
    assert token_set_mask(e0, "action").tolist() == [False, False, True]
    assert token_set_mask(e1, None).all()
    with pytest.raises(RunDirError, match="did not say which rows predict"):
        token_set_mask(e1, "predicts_action")
    with pytest.raises(ValueError, match="token set must be one of"):
        token_set_mask(e0, "bogus")


def test_config_diff_ignores_a_field_added_later_with_an_empty_default():
    from eventsae.rundir import diff_keys

    old = {"experiments": {"primary": {"policy": "p", "site": "s"}, "k": 2}}
    assert diff_keys(old, {"experiments": {"primary": {"policy": "p", "site": "s", "replicates": []}, "k": 2}}) == []
    assert diff_keys(old, {"experiments": {"primary": {"policy": "p", "site": "s", "replicates": ["q"]}, "k": 2}}) == [
        "experiments.primary.replicates"]
    assert diff_keys(old, {"experiments": {"primary": None, "k": 2}}) == ["experiments.primary"]
    assert diff_keys({"a": 1}, {"a": 1, "b": 0}) == ["b"]  # a new field with a value that acts still counts
