"""Streaming rows from the activation store: splits, shuffling, determinism, token-kind filter, bounded memory."""

import tracemalloc

import numpy as np

from eventsae.layout import RunLayout
from eventsae.sae.data import SiteRows
from eventsae.store import ActivationStore


def _rows_with_ids(n: int, d: int = 8) -> np.ndarray:
    """Row i carries its own index in column 0, so a batch says which rows it holds."""
    x = np.random.default_rng(0).standard_normal((n, d)).astype(np.float32)
    x[:, 0] = np.arange(n)
    return x


def test_epoch_visits_every_training_row_once_and_splits_are_disjoint(tmp_path, make_store, site):
    x = _rows_with_ids(30_000)
    make_store(tmp_path, x, episode_len=700)
    rows = SiteRows(ActivationStore.open(RunLayout(tmp_path).activations(site)), shuffle_bytes=4 * 8 * 3000, seed=3)
    n, B = rows.n_train, 1000
    ids = np.concatenate([rows.batch(i, B)[:, 0] for i in range(-(-n // B))])[:n].astype(int)
    assert np.array_equal(np.sort(ids), np.sort(np.unique(ids)))  # no row twice within an epoch
    calib = np.concatenate([r[:, 0] for _, r in rows.iter_spans(rows.calib_spans)]).astype(int)
    evals = np.concatenate([r[:, 0] for _, r in rows.iter_spans(rows.eval_spans)]).astype(int)
    assert len(set(ids) | set(evals)) == 30_000 and not (set(ids) & set(evals))
    # held-out rows are whole episodes
    train_eps, eval_eps = set(ids // 700), set(evals // 700)
    assert not (train_eps & eval_eps)
    # the threshold is calibrated on training rows (here every one: fewer than max_eval_rows), never on evaluation rows
    assert set(calib) == set(ids) and len(calib) == rows.n_calib == n
    # shuffled: consecutive rows of a batch are not consecutive rows of the store
    assert np.mean(np.abs(np.diff(rows.batch(0, B)[:, 0])) == 1) < 0.05
    rows.close()


def test_batches_are_a_function_of_seed_and_step(tmp_path, make_store, site):
    make_store(tmp_path, _rows_with_ids(12_000), episode_len=500)
    store = ActivationStore.open(RunLayout(tmp_path).activations(site))
    a = SiteRows(store, shuffle_bytes=4 * 8 * 2500, seed=1)
    b = SiteRows(store, shuffle_bytes=4 * 8 * 2500, seed=1)
    c = SiteRows(store, shuffle_bytes=4 * 8 * 2500, seed=2)
    seq = [a.batch(i, 777) for i in range(40)]  # runs over several epochs and groups
    assert all(np.array_equal(b.batch(i, 777), seq[i]) for i in (37, 3, 20))  # any order, e.g. after a resume
    assert not np.array_equal(c.batch(3, 777), seq[3])
    for r in (a, b, c):
        r.close()


def test_token_kind_filter_keeps_only_that_kind(tmp_path, make_store, site):
    x = _rows_with_ids(9000)
    kinds = np.where(np.arange(9000) % 3 == 0, "action", "text")
    make_store(tmp_path, x, episode_len=450, kinds=kinds)
    rows = SiteRows(ActivationStore.open(RunLayout(tmp_path).activations(site)), token_kind="action", seed=0)
    assert rows.n_train + rows.n_eval == 3000 and rows.n_calib == rows.n_train
    got = np.concatenate([rows.batch(i, 256)[:, 0] for i in range(12)]).astype(int)
    assert np.all(got % 3 == 0)
    evals = np.concatenate([r[:, 0] for _, r in rows.iter_spans(rows.eval_spans)]).astype(int)
    assert np.all(evals % 3 == 0)
    rows.close()


def _peak_streaming(tmp_path, make_store, site, n: int) -> int:
    run = tmp_path / f"run{n}"
    make_store(run, np.random.default_rng(0).standard_normal((n, 32)).astype(np.float32), episode_len=5000)
    tracemalloc.start()
    rows = SiteRows(ActivationStore.open(RunLayout(run).activations(site)), shuffle_bytes=4 * 32 * 8192, seed=0)
    for i in range(-(-rows.n_train // 4096) + 3):  # a full epoch and a bit
        rows.batch(i, 4096)
    rows.close()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak


def test_peak_memory_does_not_grow_with_the_store(tmp_path, make_store, site):
    small = _peak_streaming(tmp_path, make_store, site, 40_000)
    large = _peak_streaming(tmp_path, make_store, site, 160_000)  # 20 MB of rows, 1 MB shuffle groups
    assert large < 1.5 * small + 2**20
    assert large < 160_000 * 32 * 4 / 2
