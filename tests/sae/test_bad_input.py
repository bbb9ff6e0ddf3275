"""Bad input: clear errors that name what and where, and nothing overwritten."""

import numpy as np
import pytest
import zarr

from eventsae.layout import RunLayout
from eventsae.rundir import RunDirError
from eventsae.sae import CheckpointError, SAEConfigError, SAEDataError, SAETrainConfig, evaluate_site, train_site
from eventsae.store import ActivationWriter

SMALL = dict(d_sae=32, k=2, steps=20, batch_size=256, lr=5e-3, threads=1, checkpoint_every=10)


def _store(run, make_planted, make_store, n=3000, d=16):
    x, _, _ = make_planted(n, d, 24, 2, seed=0)
    return make_store(run, x, episode_len=300)


def _poison(store_path, row: int) -> None:
    arr = zarr.open_array(store_path / "rows.zarr", mode="r+")
    bad = np.asarray(arr[row:row + 1])
    bad[0, 3] = np.nan
    arr[row:row + 1] = bad


def test_a_deleted_chunk_fails_training_instead_of_reading_zeros(run_dir, make_planted, make_store, site):
    path = _store(run_dir, make_planted, make_store)
    chunks = sorted((path / "rows.zarr" / "c").iterdir(), key=lambda p: int(p.name))
    (chunks[len(chunks) // 2] / "0").unlink()
    with pytest.raises(RunDirError, match=r"rows \[\d+, \d+\) need chunk files that are missing"):
        train_site(run_dir, site, SAETrainConfig(**SMALL))
    assert not (run_dir / "sae" / site / "COMPLETE.json").exists()


def test_nan_rows_name_the_store_and_row_range(run_dir, make_planted, make_store, site):
    path = _store(run_dir, make_planted, make_store)
    _poison(path, 1234)
    with pytest.raises(SAEDataError) as err:
        train_site(run_dir, site, SAETrainConfig(**SMALL))
    msg = str(err.value)
    assert str(path) in msg and "NaN or inf" in msg and "first at row 1234" in msg
    assert "rows [" in msg
    assert not (run_dir / "sae" / site / "sae_weights.safetensors").exists()
    assert not (run_dir / "sae" / site / "checkpoint.pt").exists()


def test_rows_whose_width_does_not_match_the_site(run_dir, make_planted, make_store, site):
    path = _store(run_dir, make_planted, make_store)
    arr = zarr.open_array(path / "rows.zarr", mode="r+")
    arr.resize((arr.shape[0], 17))  # meta.json still says 16
    with pytest.raises(SAEDataError, match=r"rows.zarr/zarr.json says dtype float32, shape \(3000, 17\), but .*meta.json says dtype float32, dim 16"):
        train_site(run_dir, site, SAETrainConfig(**SMALL))


def test_site_re_recorded_with_another_width(run_dir, make_planted, make_store, site):
    _store(run_dir, make_planted, make_store)
    train_site(run_dir, site, SAETrainConfig(**SMALL))
    weights = (run_dir / "sae" / site / "sae_weights.safetensors").read_bytes()
    # the site's store is replaced by one of width 20
    import shutil

    shutil.rmtree(RunLayout(run_dir).activations(site))
    _store(run_dir, make_planted, make_store, d=20)
    with pytest.raises(SAEDataError, match="has dimension 20, expected 16"):
        evaluate_site(run_dir, site)
    with pytest.raises(RunDirError, match="d_in"):
        train_site(run_dir, site, SAETrainConfig(**SMALL))
    assert (run_dir / "sae" / site / "sae_weights.safetensors").read_bytes() == weights


def test_k_not_below_dictionary_size(run_dir, make_planted, make_store, site):
    _store(run_dir, make_planted, make_store)
    with pytest.raises(SAEConfigError, match="k = 32 must be smaller than the dictionary size d_sae = 32"):
        train_site(run_dir, site, SAETrainConfig(**{**SMALL, "k": 32}))
    assert not (run_dir / "sae").exists()


def test_empty_and_missing_stores(run_dir, site):
    with pytest.raises(SAEDataError, match="no activation store for site"):
        train_site(run_dir, site, SAETrainConfig(**SMALL))
    ActivationWriter(RunLayout(run_dir).activations(site), site=site, dim=16)
    with pytest.raises(SAEDataError, match="is empty"):
        train_site(run_dir, site, SAETrainConfig(**SMALL))
    assert not (run_dir / "sae").exists()


def test_corrupt_checkpoint_is_refused_and_kept(run_dir, make_planted, make_store, site):
    _store(run_dir, make_planted, make_store)

    def stop(step, stats):
        if step == 12:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_site(run_dir, site, SAETrainConfig(**SMALL), callback=stop)
    ckpt = run_dir / "sae" / site / "checkpoint.pt"
    data = bytearray(ckpt.read_bytes())
    data[len(data) // 2: len(data) // 2 + 64] = b"\xff" * 64
    ckpt.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"checkpoint.pt is damaged"):
        train_site(run_dir, site, SAETrainConfig(**SMALL))
    assert ckpt.read_bytes() == bytes(data)
    assert not (run_dir / "sae" / site / "sae_weights.safetensors").exists()
    ckpt.write_bytes(b"")
    with pytest.raises(CheckpointError, match="damaged"):
        train_site(run_dir, site, SAETrainConfig(**SMALL))


def test_changed_config_is_refused(run_dir, make_planted, make_store, site):
    _store(run_dir, make_planted, make_store)
    train_site(run_dir, site, SAETrainConfig(**SMALL))
    with pytest.raises(RunDirError, match=r"keys differ: .*steps"):
        train_site(run_dir, site, SAETrainConfig(**{**SMALL, "steps": 30}))
