"""A deleted or truncated chunk file fails with the file and the row range; it never reads as zeros."""

from __future__ import annotations

import numpy as np
import pytest

from eventsae.rundir import RunDirError
from eventsae.store import INDEX_COLUMNS, ActivationStore, ActivationWriter

SITE = "backbone.blocks.0.hook_resid_post"


def _index(n):
    cols = {k: np.zeros(n, np.int32) for k in INDEX_COLUMNS[2:]}
    cols["token_kind"] = np.array(["action"] * n)
    cols["predicts_action"] = np.ones(n, np.int8)
    return cols


@pytest.fixture
def store(tmp_path):
    """A site store of 3 episodes x 6 rows in chunks of 4 rows (chunk files c/0/0 .. c/4/0)."""
    w = ActivationWriter(tmp_path / "site", site=SITE, dim=5, dtype="float32", chunk_rows=4)
    rng = np.random.default_rng(0)
    for e in range(3):
        w.write_episode(e, rng.standard_normal((6, 5)).astype(np.float32), _index(6))
    return ActivationStore.open(tmp_path / "site")


def test_a_zero_chunk_is_written_so_its_absence_is_damage(tmp_path):
    w = ActivationWriter(tmp_path / "z", site=SITE, dim=3, dtype="float32", chunk_rows=2)
    w.write_episode(0, np.zeros((4, 3), np.float32), _index(4))
    s = ActivationStore.open(tmp_path / "z")
    assert (s.path / "rows.zarr" / "c" / "1" / "0").exists()
    np.testing.assert_array_equal(s.read(0, 4), 0.0)


@pytest.mark.parametrize("how", ["deleted", "truncated"])
def test_store_reads_refuse_a_damaged_chunk(store, how):
    chunk = store.path / "rows.zarr" / "c" / "2" / "0"  # rows 8..11
    if how == "deleted":
        chunk.unlink()
    else:
        chunk.write_bytes(chunk.read_bytes()[:7])
    np.testing.assert_array_equal(store.read(0, 8).shape, (8, 5))  # rows before the damage still read
    for read in (lambda: store.read(0, 18), lambda: store.read_rows(np.array([1, 9])),
                 lambda: list(store.iter_chunks(6))):
        with pytest.raises(RunDirError, match=r"rows \[\d+, \d+\)") as exc:
            read()
        assert "rows.zarr" in str(exc.value)


def test_rollout_frames_and_states_refuse_a_deleted_chunk(tmp_path):
    from eventsae.rollouts import STEP_COLUMNS, Rollouts, RolloutWriter

    w = RolloutWriter(tmp_path / "rollouts", frame_shape=(8, 8, 3), state_dim=4)
    T = 70  # frames are chunked 64 steps: two chunk files
    steps = {c: np.zeros(T, np.float32) for c in STEP_COLUMNS}
    steps.update(episode=np.zeros(T, np.int32), t=np.arange(T), task=["reach-v3"] * T, instruction=["reach"] * T,
                 variation=np.zeros(T, np.int32), seed=np.zeros(T, np.int32), success=np.zeros(T, bool),
                 action=np.zeros((T, 4), np.float32))
    w.write_episode(0, steps, np.zeros((T, 8, 8, 3), np.uint8), np.ones((T, 4)))
    r = Rollouts.open(tmp_path)
    assert r.frames(0).shape == (T, 8, 8, 3) and r.states(0).shape == (T, 4)
    (tmp_path / "rollouts" / "frames.zarr" / "episode_000000" / "c" / "1" / "0" / "0" / "0").unlink()
    with pytest.raises(RunDirError, match=r"frames.zarr/episode_000000: rows \[0, 70\)"):
        r.frames(0)
    (tmp_path / "rollouts" / "states.zarr" / "episode_000000" / "c" / "0" / "0").unlink()
    with pytest.raises(RunDirError, match="states.zarr"):
        r.states(0)


def _recorded_rollouts(tmp_path, lengths=(7, 5), state_dim=4):
    """Rollouts of len(lengths) episodes written by the recorder's own RolloutWriter."""
    from eventsae.rollouts import STEP_COLUMNS, Rollouts, RolloutWriter

    w = RolloutWriter(tmp_path / "rollouts", frame_shape=(8, 8, 3), state_dim=state_dim)
    for e, T in enumerate(lengths):
        steps: dict[str, np.ndarray | list] = {c: np.zeros(T, np.float32) for c in STEP_COLUMNS}
        steps.update(episode=np.full(T, e, np.int32), t=np.arange(T), task=["reach-v3"] * T, instruction=["reach"] * T,
                     variation=np.zeros(T, np.int32), seed=np.zeros(T, np.int32), success=np.zeros(T, bool),
                     action=np.zeros((T, 4), np.float32))
        w.write_episode(e, steps, np.zeros((T, 8, 8, 3), np.uint8), np.full((T, state_dim), float(e)))
    return Rollouts.open(tmp_path)


def _edit_zarr_json(path, **changes):
    import json

    meta = json.loads((path / "zarr.json").read_text())
    (path / "zarr.json").write_text(json.dumps(meta | changes))


def test_rollout_states_match_the_recorded_episode(tmp_path):
    r = _recorded_rollouts(tmp_path)
    assert r.episode_length(1) == 5 and r.states(1, state_dim=4).shape == (5, 4)
    np.testing.assert_array_equal(r.states(0), 0.0)
    with pytest.raises(RunDirError, match=r"states.zarr/episode_000001/zarr.json says dtype float64, shape \(5, 4\), but "
                                          r"the recording says \(5, 6\).* 6 state entries by the env's state_dim"):
        r.states(1, state_dim=6)


@pytest.mark.parametrize("changes, match", [
    ({"shape": [3, 4]}, r"shape \(3, 4\), but the recording says \(5, 4\): 5 steps in .*episodes/episode_000001.parquet"),
    ({"shape": [5, 3]}, r"shape \(5, 3\), but the recording says \(5, 4\).*4 state entries by its chunks \(5, 4\)"),
    ({"shape": [9, 4]}, r"shape \(9, 4\), but the recording says \(5, 4\)"),
    ({"data_type": "int64", "fill_value": 0}, r"says dtype int64, shape \(5, 4\); states are float64 \[T, S\]"),
])
def test_rollout_states_with_edited_metadata_are_refused(tmp_path, changes, match):
    r = _recorded_rollouts(tmp_path)
    where = tmp_path / "rollouts" / "states.zarr" / "episode_000001"
    _edit_zarr_json(where, **changes)
    assert r.states(0).shape == (7, 4)  # the other episode still reads
    with pytest.raises(RunDirError, match=match) as exc:
        r.states(1)
    assert str(where) in str(exc.value) and "\n" not in str(exc.value)


def test_rollout_states_of_a_changed_or_missing_episode_are_refused(tmp_path):
    import shutil

    r = _recorded_rollouts(tmp_path)
    states = tmp_path / "rollouts" / "states.zarr"
    shutil.rmtree(states / "episode_000000")
    shutil.copytree(states / "episode_000001", states / "episode_000000")  # another episode's states, 5 steps
    with pytest.raises(RunDirError, match=r"episode_000000/zarr.json says dtype float64, shape \(5, 4\), but the "
                                          r"recording says \(7, 4\)"):
        r.states(0)
    shutil.rmtree(states / "episode_000001")  # dropped from the states store, still in the step tables
    with pytest.raises(RunDirError, match=r"states.zarr/episode_000001 cannot be opened"):
        r.states(1)
    with pytest.raises(RunDirError, match=r"episode 2 is not recorded \(no episode_000002.parquet\)"):
        r.states(2)
