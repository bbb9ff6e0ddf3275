"""Training on planted dictionaries: recovery, fidelity, threshold, AuxK, normalisation, outputs."""

import json

import numpy as np
import pytest
import torch

from eventsae.sae import SAETrainConfig, load_sae, train_site
from eventsae.sae.config import resolve_config
from eventsae.sae.training import BatchTopKTrainer, geometric_median

SITE = "backbone.blocks.1.hook_resid_post"
D_IN, M_PLANTED, K = 64, 96, 4


@pytest.fixture(scope="module")
def planted_run(tmp_path_factory, make_planted, make_store):
    """A store of x = codes @ D + offset + noise (96 unit directions in 64 dims, 4 active per row), trained once."""
    run = tmp_path_factory.mktemp("planted") / "run"
    x, D, _ = make_planted(12_000, D_IN, M_PLANTED, K, noise=0.02, offset=0.5, seed=0)
    make_store(run, 3.0 * x, episode_len=200)  # raw scale 3: the normalisation must undo it
    cfg = SAETrainConfig(d_sae=2 * M_PLANTED, k=K, steps=400, batch_size=1024, lr=8e-3, threads=1, seed=0)
    diag = train_site(run, SITE, cfg)
    return run, diag, D, x


def test_planted_directions_are_recovered_with_high_fve_and_calibrated_l0(planted_run):
    run, diag, D, _ = planted_run
    sae = load_sae(run / "sae" / SITE)
    cos = (torch.from_numpy(D) @ sae.W_dec.T).max(1).values
    assert float((cos > 0.9).float().mean()) >= 0.9
    assert diag["fve"] > 0.95
    assert abs(diag["l0_inference"] - K) <= 0.1 * K
    assert diag["l0_train"] == pytest.approx(K)
    torch.testing.assert_close(sae.W_dec.norm(dim=1), torch.ones(sae.d_sae))


def test_saved_sae_reproduces_diagnostics_on_raw_rows(planted_run):
    run, diag, _, x = planted_run
    sae = load_sae(run / "sae" / SITE)
    assert sae.site == SITE and sae.k == K and sae.metadata["policy"] == "token-vla"
    raw = torch.from_numpy(3.0 * x[:4000])
    x_hat = sae.decode(sae.encode(raw))
    fve = 1 - float(((x_hat - raw) ** 2).sum() / ((raw - raw.mean(0)) ** 2).sum())
    assert fve > 0.95  # raw units in, raw units out: no normalisation left outside the weights
    assert float((sae.encode(raw) > 0).sum(1).float().mean()) == pytest.approx(K, rel=0.1)


def test_outputs_and_diagnostics_keys(planted_run):
    run, diag, _, _ = planted_run
    out = run / "sae" / SITE
    for name in ("cfg.json", "sae_weights.safetensors", "checkpoint.pt", "diagnostics.json", "training_curve.png",
                 "train_log.jsonl", "train.log", "feature_stats.parquet", "config.json", "COMPLETE.json"):
        assert (out / name).exists(), name
    on_disk = json.loads((out / "diagnostics.json").read_text())
    for key in ("site", "d_in", "d_sae", "k", "fve", "alive_fraction", "l0_train", "l0_inference", "dead_fraction",
                "n_train_rows", "n_eval_rows"):
        assert key in on_disk, key
    assert on_disk["site"] == SITE and (on_disk["d_in"], on_disk["d_sae"]) == (D_IN, 2 * M_PLANTED)
    assert on_disk["n_train_rows"] + on_disk["n_eval_rows"] == 12_000 and 0 < on_disk["n_calib_rows"] <= on_disk["n_train_rows"]
    # 96 planted features in a 192-wide dictionary: about half the latents stay unused
    assert 0.4 <= on_disk["alive_fraction"] <= 0.75
    assert on_disk["alive_fraction"] <= on_disk["alive_fraction_batch_topk"] <= 1.0
    import pandas as pd

    stats = pd.read_parquet(out / "feature_stats.parquet")
    assert len(stats) == 2 * M_PLANTED
    assert (stats["fire_count"] > 0).mean() == pytest.approx(on_disk["alive_fraction"])
    assert (stats["episodes_fired"] <= on_disk["n_episodes"]).all()
    hist = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert hist[-1]["step"] == 400 and hist[-1]["fve"] > hist[0]["fve"]
    assert (out / "training_curve.png").read_bytes()[:4] == b"\x89PNG"
    # a second run finds the stage complete and returns the same diagnostics without training
    again = train_site(run, SITE, SAETrainConfig(d_sae=2 * M_PLANTED, k=K, steps=400, batch_size=1024, lr=8e-3, threads=1))
    assert again["fve"] == on_disk["fve"]


def test_threshold_is_calibrated_on_every_task_not_on_the_held_out_episode(tmp_path, make_store):
    """Two tasks with their own 24 atoms, 6 active per row at exponential magnitudes (no gap between the
    k = 3 strongest and the rest, as in recorded activations), task B at raw scale 2, in alternating episodes;
    the seeded split holds out one episode of task B.

    Calibrated on that episode, the threshold follows task B: the mean L0 over the training rows was 2.2 for
    k = 3 (task A rows 1.5). Calibrated on training rows of both tasks it is k."""
    rng = np.random.default_rng(0)
    D = rng.standard_normal((48, 32))
    D /= np.linalg.norm(D, axis=1, keepdims=True)

    def task_rows(atoms: np.ndarray, scale: float) -> np.ndarray:
        idx = np.argsort(rng.random((500, len(atoms))), axis=1)[:, :6]
        codes = np.zeros((500, len(atoms)))
        np.put_along_axis(codes, idx, rng.exponential(0.5, (500, 6)), axis=1)
        return (scale * codes @ atoms + 0.01 * rng.standard_normal((500, 32))).astype(np.float32)

    x = np.concatenate([task_rows(D[24:], 2.0) if e % 2 == 0 else task_rows(D[:24], 1.0) for e in range(12)])
    run = tmp_path / "run"
    make_store(run, x, episode_len=500)
    diag = train_site(run, SITE, SAETrainConfig(d_sae=96, k=3, steps=400, batch_size=512, lr=8e-3, threads=1, seed=0))
    from eventsae.sae.training import open_site, site_rows

    split = site_rows(open_site(run, SITE), SAETrainConfig())
    train_eps = {s.episode for s in split.train_spans}
    held = {s.episode for s in split.eval_spans}
    calib_eps = {s.episode for s in split.calib_spans}
    split.close()
    assert held == {0} and calib_eps == train_eps and diag["n_calib_rows"] == diag["n_train_rows"]
    sae = load_sae(run / "sae" / SITE)
    episode = np.repeat(np.arange(12), 500)
    train = np.isin(episode, sorted(train_eps))
    with torch.no_grad():
        l0 = (sae.encode(torch.from_numpy(x)) > 0).sum(1).float().numpy()
    assert abs(l0[train].mean() - 3) <= 0.15
    assert l0[train & (episode % 2 == 1)].mean() >= 2.0  # task A keeps most of its k features


def _trainer(x: np.ndarray, *, d_sae: int, k: int, steps: int, aux_coef: float, **kw) -> BatchTopKTrainer:
    cfg = resolve_config(SAETrainConfig(d_sae=d_sae, k=k, steps=steps, batch_size=1024, lr=5e-3, aux_coef=aux_coef, **kw),
                         site=SITE, d_in=x.shape[1], n_train=len(x))
    X = torch.from_numpy(x)
    scale = float(X.pow(2).sum(1).mean().div(x.shape[1]).sqrt())
    return BatchTopKTrainer(cfg, scale=scale, b_dec_init=geometric_median(X[:4096] / scale))


@pytest.mark.parametrize("aux_coef", [1 / 32, 0.0])
def test_auxk_revives_latents_dead_at_initialisation(aux_coef, make_planted):
    torch.set_num_threads(1)
    x, D, _ = make_planted(20_000, 64, 64, 4, noise=0.02, offset=0.5, seed=1)
    tr = _trainer(x, d_sae=64, k=4, steps=400, aux_coef=aux_coef, dead_window_tokens=5 * 1024)
    killed = torch.arange(64) < 32
    with torch.no_grad():  # half the latents can never enter the top-k: zero encoder rows, negative bias
        tr.params["W_enc"][killed] = 0.0
        tr.params["b_enc"][killed] = -0.5
    g = torch.Generator().manual_seed(0)
    X = torch.from_numpy(x)
    fired = torch.zeros(64, dtype=torch.bool)
    for _ in range(400):
        stats = tr.step(X[torch.randint(0, len(x), (1024,), generator=g)])
    sae = tr.export(tr.threshold_ema)
    z = sae.encode(X[:4000])
    fired = (z > 0).any(0)
    revived = int(fired[killed].sum())
    if aux_coef > 0:
        assert revived >= 24, revived
        assert stats["fve"] > 0.9
    else:
        assert revived == 0
        assert stats["fve"] < 0.8


def test_normalisation_is_folded_into_the_exported_weights(make_planted):
    x, _, _ = make_planted(4096, 32, 48, 3, seed=2)
    x = 7.0 * x + 2.0
    tr = _trainer(x, d_sae=96, k=3, steps=30, aux_coef=1 / 32)
    X = torch.from_numpy(x)
    for step in range(30):
        tr.step(X[(step * 512) % 4096:][:1024])
    s = tr.scale
    assert abs(float((X / s).pow(2).sum(1).mean()) - 32) < 1e-2 * 32  # E||x_n||^2 = d
    theta = 0.05
    sae = tr.export(theta)
    p = {n: t.data for n, t in tr.params.items()}
    xn = X[:500] / s
    pre_n = (xn - p["b_dec"]) @ p["W_enc"].T + p["b_enc"]
    z_n = pre_n * (pre_n > theta)
    xhat_n = z_n @ p["W_dec"] + p["b_dec"]
    z = sae.encode(X[:500])
    torch.testing.assert_close(z, s * z_n, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(sae.decode(z), s * xhat_n, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(sae.W_dec, p["W_dec"])  # decoder rows stay unit directions in raw units


def test_default_lr_recovers_a_planted_dictionary(tmp_path, make_planted, make_store):
    """resolve_config's lr (the user sets d_sae, k, batch and steps only) trains a planted dictionary to recovery.

    128 unit directions in d = 64, 4 active per row, 30k rows, d_sae 256, k 4, 300 steps of 1024.
    Measured: lr 4e-3 recovers 95% at FVE 0.94; the old rule (paper lr * sqrt(paper rows / rows seen), 1.1e-3
    here) recovered 73% at FVE 0.76, so this fails under it."""
    run = tmp_path / "run"
    x, D, _ = make_planted(30_000, 64, 128, 4, noise=0.01, seed=0)
    make_store(run, x)
    cfg = SAETrainConfig(d_sae=256, k=4, batch_size=1024, steps=300, threads=1)
    diag = train_site(run, SITE, cfg)
    sae = load_sae(run / "sae" / SITE)
    default = resolve_config(cfg, site=SITE, d_in=64, n_train=diag["n_train_rows"], policy="token-vla")
    assert sae.metadata["config"]["lr"] == default.lr
    recovered = float(((torch.from_numpy(D) @ sae.W_dec.T).max(1).values > 0.9).float().mean())
    assert recovered >= 0.85, recovered
    assert diag["fve"] >= 0.90, diag["fve"]


def test_alive_under_batch_topk_counts_the_features_shuffled_batches_select(tmp_path, make_store):
    """Planted: five episodes of type A rows (latent 0 at 1.0, latent 1 at 0.9) to one of type B rows (latent 2
    or latent 3 at 0.3, alternating), twice over. Shuffled training batches (B = 100, k = 1) hold far more than
    50 A rows, whose two latents fill all 100 slots: latents 2 and 3 are never selected. Store-order batches of
    one episode would select latent 0 (A) and latents 2 and 3 (B) instead: 3/4. The global threshold 0.95 keeps
    latent 0 only. alive_fraction = 1/4, alive_fraction_batch_topk = 2/4."""
    from eventsae.sae.data import SiteRows
    from eventsae.sae.diagnostics import evaluate
    from eventsae.sae.model import BatchTopKSAE
    from eventsae.store import ActivationStore

    a = np.tile(np.array([1.0, 0.9, 0.0, 0.0], np.float32), (100, 1))
    b = np.tile(np.array([[0.0, 0.0, 0.3, 0.0], [0.0, 0.0, 0.0, 0.3]], np.float32), (50, 1))
    store_dir = make_store(tmp_path / "run", np.concatenate(2 * [a, a, a, a, a, b]), episode_len=100)
    sae = BatchTopKSAE(4, 4, k=1, metadata={"site": SITE})
    with torch.no_grad():
        sae.W_enc.copy_(torch.eye(4))
        sae.W_dec.copy_(torch.eye(4))
        sae.b_enc.zero_()
        sae.b_dec.zero_()
        sae.threshold.fill_(0.95)
    store = ActivationStore.open(store_dir)
    rows = SiteRows(store)
    train_episodes = {s.episode for s in rows.train_spans}
    assert train_episodes & {5, 11}, "a B episode must be among the training rows for the check to bite"
    cfg = resolve_config(SAETrainConfig(d_sae=4, k=1, batch_size=100, steps=1), site=SITE, d_in=4, n_train=rows.n_train)
    diag = evaluate(sae, rows, cfg, store)
    rows.close()
    assert diag["alive_fraction"] == pytest.approx(1 / 4)
    assert diag["alive_fraction_batch_topk"] == pytest.approx(2 / 4)
