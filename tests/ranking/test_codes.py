import numpy as np
import pytest
import torch

from eventsae import rundir
from eventsae.experiments.toy import ToySAE, signed_basis
from eventsae.layout import RunLayout
from eventsae.ranking.codes import AggregationConfig, CodesConfig, CodesStore, RawActivations, compute_codes
from eventsae.rundir import RunDirError
from eventsae.store import ActivationWriter

SITE = "expert.blocks.0.hook_resid_post"
D = 4


def _write_store(run, episodes):
    w = ActivationWriter(RunLayout(run).activations(SITE), site=SITE, dim=D, dtype="float32", chunk_rows=16)
    for e, (rows, idx) in episodes.items():
        w.write_episode(e, rows, idx)


def _episode(n_steps, chunk=2, n_prefix=2, seed=0):
    """Per step t: n_prefix 'text' rows (call 0) then `chunk` action rows with offsets j = 0..chunk-1."""
    rng = np.random.default_rng(seed)
    rows, cols = [], {k: [] for k in ("step", "call", "denoise_step", "token_pos", "token_kind", "action_offset", "aligned_step")}
    for t in range(n_steps):
        for p in range(n_prefix):
            rows.append(rng.normal(size=D))
            for k, v in zip(cols, (t, 0, -1, p, "text", -1, t)):
                cols[k].append(v)
        for j in range(chunk):
            rows.append(rng.normal(size=D))
            for k, v in zip(cols, (t, 0, 0, n_prefix + j, "action", j, t + j)):
                cols[k].append(v)
    return np.array(rows, np.float32), {k: np.array(v) for k, v in cols.items()}


def _sae():
    return ToySAE(signed_basis(D), threshold=0.0, site=SITE)  # m = 8: +e_k, -e_k


def _manual_codes(rows, idx, sae, pick, n_steps):
    z = sae.encode(torch.from_numpy(rows)).numpy()
    out = np.zeros((n_steps, z.shape[1]), np.float32)
    for t in range(n_steps):
        sel = pick(t)
        out[t] = z[sel].mean(axis=0)
    return out


def test_kind_mean_aligns_action_rows_by_t_plus_j(tmp_path):
    rows, idx = _episode(6, chunk=3)
    _write_store(tmp_path, {0: (rows, idx)})
    sae = _sae()
    out = compute_codes(tmp_path, sae, CodesConfig(site=SITE, read_rows=5, encode_batch=3), progress=False)
    cs = CodesStore(out)
    got = cs.episode_codes(0)
    kinds, aligned = idx["token_kind"], idx["aligned_step"]
    want = _manual_codes(rows, idx, sae, lambda t: (kinds == "action") & (aligned == t), 6)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    ep = cs.episodes.iloc[0]
    # offsets 1, 2 at step 5 and offset 2 at step 4 fall past the last step: dropped and counted
    assert ep["n_rows_dropped"] == 3 and ep["length"] == 6
    assert rundir.read_json(out / "COMPLETE.json")["n_rows_dropped"] == 3


def test_mean_all_and_step_alignment(tmp_path):
    rows, idx = _episode(4, chunk=2)
    _write_store(tmp_path, {3: (rows, idx)})
    sae = _sae()
    agg = AggregationConfig(mode="mean", token_kind=None, align="step")
    cs = CodesStore(compute_codes(tmp_path, sae, CodesConfig(site=SITE, aggregation=agg), progress=False))
    want = _manual_codes(rows, idx, sae, lambda t: idx["step"] == t, 4)
    np.testing.assert_allclose(cs.episode_codes(3), want, rtol=1e-6, atol=1e-6)


def test_last_token_mode(tmp_path):
    rows, idx = _episode(3, chunk=2)
    _write_store(tmp_path, {0: (rows, idx)})
    sae = _sae()
    agg = AggregationConfig(mode="last", token_kind=None, align="step")
    cs = CodesStore(compute_codes(tmp_path, sae, CodesConfig(site=SITE, aggregation=agg), progress=False))
    z = sae.encode(torch.from_numpy(rows)).numpy()
    last_rows = [np.flatnonzero(idx["step"] == t).max() for t in range(3)]
    np.testing.assert_allclose(cs.episode_codes(0), z[last_rows], rtol=1e-6)


def test_missing_steps_hold_or_error(tmp_path):
    # A policy that replans every 2 steps: forward calls only at t = 0, 2, 4 but the episode has 6 steps.
    rows, idx = _episode(6, chunk=1, n_prefix=1)
    keep = np.isin(idx["step"], [0, 2, 4]) | (idx["step"] == 5)
    keep &= ~((idx["step"] == 5) & (idx["token_kind"] == "action"))
    rows, idx = rows[keep], {k: v[keep] for k, v in idx.items()}
    _write_store(tmp_path, {0: (rows, idx)})
    sae = _sae()
    agg = AggregationConfig(mode="kind_mean", token_kind="action", align="step")
    cs = CodesStore(compute_codes(tmp_path, sae, CodesConfig(site=SITE, aggregation=agg), progress=False))
    z = cs.episode_codes(0)
    np.testing.assert_array_equal(z[1], z[0])
    np.testing.assert_array_equal(z[3], z[2])
    np.testing.assert_array_equal(z[5], z[4])
    assert int(cs.episodes.iloc[0]["n_steps_filled"]) == 3
    agg_err = AggregationConfig(mode="kind_mean", token_kind="action", align="step", missing="error")
    with pytest.raises(RunDirError, match=r"steps \[1, 3, 5\]"):
        compute_codes(tmp_path, sae, CodesConfig(site=SITE, aggregation=agg_err), progress=False)


def test_alive_counts_episodes_and_dtype(tmp_path):
    rng = np.random.default_rng(0)
    rows0, idx0 = _episode(5, seed=1)
    rows1, idx1 = _episode(5, seed=2)
    rows0[:, 3] = np.abs(rows0[:, 3]) + 0.1  # dim 3 positive in episode 0 only
    rows1[:, 3] = -np.abs(rows1[:, 3]) - 0.1
    _write_store(tmp_path, {0: (rows0, idx0), 1: (rows1, idx1)})
    sae = _sae()
    cs = CodesStore(compute_codes(tmp_path, sae, CodesConfig(site=SITE, dtype="float16"), progress=False))
    assert cs.array.dtype == np.float16
    assert cs.n_episodes_firing[6] == 1 and cs.n_episodes_firing[7] == 1  # +e3 fires only in ep 0, -e3 only in ep 1
    assert cs.alive.all()
    eps, means = cs.episode_means(feature_block=3)
    np.testing.assert_allclose(means[0], cs.episode_codes(0).mean(axis=0), rtol=1e-6)
    assert means[0, 7] == 0 and means[1, 6] == 0
    assert list(eps) == [0, 1]
    del rng


def test_rejects_mismatched_sae_and_other_config(tmp_path):
    rows, idx = _episode(3)
    _write_store(tmp_path, {0: (rows, idx)})
    with pytest.raises(ValueError, match="d_in=5"):
        compute_codes(tmp_path, ToySAE(signed_basis(5), site=SITE), CodesConfig(site=SITE), progress=False)
    with pytest.raises(ValueError, match="trained at site"):
        compute_codes(tmp_path, ToySAE(signed_basis(D), site="backbone.blocks.1.hook_resid_post"), CodesConfig(site=SITE),
                      progress=False)
    compute_codes(tmp_path, _sae(), CodesConfig(site=SITE), progress=False)
    with pytest.raises(RunDirError, match="different config"):
        compute_codes(tmp_path, _sae(), CodesConfig(site=SITE, dtype="float16"), progress=False)


def test_raw_activations_identity(tmp_path):
    rows, idx = _episode(3)
    _write_store(tmp_path, {0: (rows, idx)})
    agg = AggregationConfig(mode="mean", token_kind=None, align="step")
    cs = CodesStore(compute_codes(tmp_path, RawActivations(D, SITE), CodesConfig(site=SITE, aggregation=agg), progress=False))
    want = np.stack([rows[idx["step"] == t].mean(axis=0) for t in range(3)])
    np.testing.assert_allclose(cs.episode_codes(0), want, rtol=1e-6)


def test_aggregation_parse_and_tag():
    a = AggregationConfig.parse("kind_mean:action,align=step,denoise=last")
    assert a.mode == "kind_mean" and a.token_kind == "action" and a.align == "step" and a.denoise_step == "last"
    assert AggregationConfig.parse("mean").token_kind is None
    assert AggregationConfig.parse("kind_mean:image,denoise=3").denoise_step == 3
    assert a.tag == "kind_mean-action-step-dlast"
    with pytest.raises(ValueError):
        AggregationConfig.parse("kind_mean:pixels")


# ---------------------------------------------------------------------------------------
# A damaged or mismatched codes folder is refused on opening, naming the file; it never reads wrong rows

LENGTHS = {0: 5, 2: 3, 7: 4}  # 12 steps


def _written(tmp_path, dtype="float32"):
    from eventsae.ranking.codes import write_codes

    rng = np.random.default_rng(0)
    eps = {e: rng.random((n, 6)).astype(np.float32) for e, n in LENGTHS.items()}
    return write_codes(tmp_path / "codes", eps, dtype=dtype, step_chunk=4), eps


def _edit_episodes(path, edit):
    import pyarrow.parquet as pq

    from eventsae.io import atomic_write_parquet

    df = pq.read_table(path / "episodes.parquet").to_pandas()
    atomic_write_parquet(path / "episodes.parquet", edit(df).reset_index(drop=True))


def test_an_intact_codes_folder_opens_and_matches_its_recording(tmp_path):
    path, eps = _written(tmp_path)
    cs = CodesStore(path, recorded=dict(LENGTHS))
    assert cs.n_steps == 12 and cs.n_features == 6
    np.testing.assert_array_equal(cs.episode_codes(2), eps[2])


def test_codes_cut_short_are_refused(tmp_path):
    import zarr

    path, _ = _written(tmp_path)
    zarr.open_array(path / "codes.zarr", mode="r+").resize((10, 6))  # the last episode's last 2 steps are gone
    with pytest.raises(RunDirError, match=r"codes.zarr/zarr.json says dtype float32, shape \(10, 6\), but "
                                          r".*COMPLETE.json \(and config.json\) records 12 steps x 6 features"):
        CodesStore(path)


@pytest.mark.parametrize("edit, match", [
    (lambda m: m | {"data_type": "float16"}, r"says dtype float16, shape \(12, 6\), but .* of dtype float32"),
    (lambda m: m | {"shape": [12, 5]}, r"shape \(12, 5\), but .*records 12 steps x 6 features"),
    (lambda m: m | {"data_type": "int32", "fill_value": 0}, r"says dtype int32.*codes are float16\|float32 \[n_steps"),
    (lambda m: m | {"shape": [12]}, r"codes.zarr cannot be opened as a zarr array"),
])
def test_an_edited_codes_zarr_json_is_refused(tmp_path, edit, match):
    import json

    path, _ = _written(tmp_path)
    zjson = path / "codes.zarr" / "zarr.json"
    zjson.write_text(json.dumps(edit(json.loads(zjson.read_text()))))
    with pytest.raises(RunDirError, match=match) as exc:
        CodesStore(path)
    assert str(path / "codes.zarr") in str(exc.value) and "\n" not in str(exc.value)


def test_an_edited_complete_marker_is_refused(tmp_path):
    from eventsae.io import atomic_write_json

    path, _ = _written(tmp_path)
    atomic_write_json(path / "COMPLETE.json", rundir.read_json(path / "COMPLETE.json") | {"n_steps": 14})
    with pytest.raises(RunDirError, match=r"shape \(12, 6\), but .*COMPLETE.json \(and config.json\) records 14 steps"):
        CodesStore(path)


@pytest.mark.parametrize("edit, match", [
    (lambda df: df[df["episode"] != 2], r"a gap: episode 7 starts at step 8, not 5"),  # an episode dropped
    (lambda df: df[df["episode"] != 7], r"episodes that end at step 8, but the codes array has 12 steps"),
    (lambda df: df.assign(start=[0, 4, 8]), r"an overlap: episode 2 starts at step 4, not 5"),
    (lambda df: df.assign(length=[5, 3, 5]), r"episodes that end at step 13, but the codes array has 12 steps"),
    (lambda df: df.assign(episode=[0, 2, 2]), r"episode 2 more than once"),
    (lambda df: df.assign(start=[0, 5, 5], length=[5, 0, 7]), r"episode 2 with length 0"),
    (lambda df: df.iloc[[1, 0, 2]], r"an? (gap|overlap): episode 2 starts at step 5, not 0"),
    (lambda df: df.iloc[:0], r"holds no episodes"),
    (lambda df: df.drop(columns=["length"]), r"lacks the columns \['length'\]"),
])
def test_an_edited_episode_table_is_refused(tmp_path, edit, match):
    path, _ = _written(tmp_path)
    _edit_episodes(path, edit)
    with pytest.raises(RunDirError, match=match) as exc:
        CodesStore(path)
    assert str(path / "episodes.parquet") in str(exc.value)


def test_an_index_that_disagrees_with_the_episodes_is_refused(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from eventsae.io import atomic_write_parquet

    path, _ = _written(tmp_path)
    index = pq.read_table(path / "index.parquet")
    t = index.column("t").to_numpy().copy()
    t[6] = 0  # step 6 is t = 1 of episode 2
    atomic_write_parquet(path / "index.parquet", index.set_column(2, "t", pa.array(t)))
    with pytest.raises(RunDirError, match=r"index.parquet row 6 says \(row 6, episode 2, t 0\), but .*episode 2, t 1"):
        CodesStore(path)
    atomic_write_parquet(path / "index.parquet", index.slice(0, 11))
    with pytest.raises(RunDirError, match=r"index.parquet has 11 rows, but .*episodes.parquet covers 12 steps"):
        CodesStore(path)


def test_a_features_file_of_another_width_is_refused(tmp_path):
    from eventsae.io import atomic_write_npz

    path, _ = _written(tmp_path)
    atomic_write_npz(path / "features.npz", n_episodes_firing=np.zeros(5, np.int32), alive=np.zeros(5, bool))
    with pytest.raises(RunDirError, match=r"features.npz holds n_episodes_firing \(5,\), alive \(5,\), but the codes "
                                          r"array has 6 features"):
        CodesStore(path)


@pytest.mark.parametrize("recorded, match", [
    ({0: 5, 2: 3, 7: 4, 9: 2}, r"no codes for recorded episodes \[9\]"),
    ({0: 5, 2: 3}, r"codes for episodes \[7\] that the recording does not have"),
    ({0: 5, 2: 4, 7: 4}, r"episode 2 has 3 steps of codes but 4 recorded steps"),
])
def test_codes_of_another_recording_are_refused(tmp_path, recorded, match):
    path, _ = _written(tmp_path)
    with pytest.raises(RunDirError, match=rf"episodes.parquet does not match the recording: {match}"):
        CodesStore(path, recorded=recorded)
    CodesStore(path)  # without the recording, the folder itself is consistent


def test_computed_codes_match_the_recorded_rollouts(tmp_path):
    """Codes made by compute_codes over a recorded run pass the check against that run's rollouts (recorded_lengths)."""
    from eventsae.ranking.codes import recorded_lengths

    rows, idx = _episode(4, chunk=2)
    _write_store(tmp_path, {0: (rows, idx)})
    out = compute_codes(tmp_path, _sae(), CodesConfig(site=SITE), progress=False)
    assert recorded_lengths(tmp_path) == {}  # no rollouts here: nothing recorded to pass
    CodesStore(out, recorded={0: 4})
    with pytest.raises(RunDirError, match=r"episode 0 has 4 steps of codes but 6 recorded steps"):
        CodesStore(out, recorded={0: 6})


def test_codes_encoded_on_a_device_come_back_to_the_host_unchanged(tmp_path, simulated_device, monkeypatch):
    """--device cuda, simulated (tests/conftest.py): the SAE's copy and each batch on the device, the codes on the
    host and equal to the CPU's; the SAE passed in stays on the host; the device is not part of the codes' config."""
    from eventsae import devices

    rows, idx = _episode(6, chunk=3)
    _write_store(tmp_path / "cpu", {0: (rows, idx)})
    _write_store(tmp_path / "dev", {0: (rows, idx)})
    sae = _sae()
    cpu = CodesStore(compute_codes(tmp_path / "cpu", sae, CodesConfig(site=SITE, device="cpu"), progress=False))
    monkeypatch.setattr(devices, "resolve_device", lambda name=None: simulated_device.device if name == "cuda" else "cpu")
    encoded = []
    real_encode = type(sae).encode

    def encode(self, x):
        encoded.append((self is sae, isinstance(x, simulated_device.tensor), isinstance(self.W_dec, simulated_device.tensor)))
        return real_encode(self, x)

    monkeypatch.setattr(type(sae), "encode", encode)
    out = compute_codes(tmp_path / "dev", sae, CodesConfig(site=SITE, device="cuda", encode_batch=5), progress=False)
    assert encoded and all(e == (False, True, True) for e in encoded)  # a device copy of the SAE, device batches
    np.testing.assert_array_equal(CodesStore(out).episode_codes(0), cpu.episode_codes(0))
    assert not isinstance(sae.W_dec, simulated_device.tensor)
    assert "device" not in rundir.read_stage_config(out / "config.json")["config"]
    with pytest.raises(ValueError, match="device"):
        CodesConfig(site=SITE, device="gpu")


@pytest.mark.parametrize("command", ["codes", "rank"])
def test_codes_and_rank_refuse_an_absent_gpu_naming_the_option(tmp_path, monkeypatch, capsys, command):
    from eventsae.cli import run as cli

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    rows, idx = _episode(4)
    _write_store(tmp_path, {0: (rows, idx)})
    assert cli([command, "--run", str(tmp_path), "--site", SITE, "--device", "cuda", "--no-progress"]) != 0
    err = capsys.readouterr().err
    assert "--device" in err and "no CUDA device" in err
