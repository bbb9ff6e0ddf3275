"""Derived defaults: tab:hparams-sae at paper scale, the documented small-data rules below it."""

import math

import pytest

from eventsae.sae import SAEConfigError, SAETrainConfig, resolve_config


def test_paper_scale_follows_tab_hparams_sae():
    big = 200_000_000
    ov = resolve_config(SAETrainConfig(), site="backbone.blocks.31.hook_resid_post", d_in=4096, n_train=big, policy="openvla-7b")
    assert (ov.preset, ov.d_sae, ov.k, ov.batch_size, ov.steps, ov.lr, ov.warmup_steps) == ("openvla", 32768, 64, 40000, 4000, 5e-5, 1000)
    assert ov.decay_start_step == 3200 and ov.dead_window_tokens == 10_000_000
    pg = resolve_config(SAETrainConfig(), site="backbone.blocks.11.hook_resid_post", d_in=2048, n_train=big, policy="pi05-flow")
    assert (pg.preset, pg.d_sae, pg.steps, pg.lr) == ("pi05_backbone", 2048, 10_000, 1e-4)
    ae = resolve_config(SAETrainConfig(), site="expert.blocks.5.hook_resid_post", d_in=1024, n_train=big)
    assert (ae.preset, ae.d_sae, ae.k) == ("pi05_expert", 1024, 64)


def test_small_data_rules():
    c = resolve_config(SAETrainConfig(), site="expert.blocks.0.hook_resid_post", d_in=128, n_train=300_000)
    assert (c.k, c.d_sae, c.batch_size) == (8, 1024, 1171)
    assert c.steps == math.ceil(10 * 300_000 / 1171) and c.warmup_steps == c.steps // 4
    assert c.lr == 4e-3  # d < 1024: one lr whatever the batch, steps and dictionary (docs/sae.md)
    assert c.dead_window_tokens == 150_000
    tiny = resolve_config(SAETrainConfig(), site="expert.blocks.0.hook_resid_post", d_in=64, n_train=5_000)
    assert (tiny.k, tiny.d_sae, tiny.batch_size, tiny.steps) == (8, 512, 1024, 200)
    assert tiny.lr == 4e-3
    ov = resolve_config(SAETrainConfig(d_sae=384, k=5, batch_size=2048, steps=1500), site="backbone.blocks.3.hook_resid_post",
                        d_in=96, n_train=3_000_000, policy="token-vla")
    assert ov.lr == 4e-3  # the sqrt rule gave 3.6e-4 here
    # d >= 1024 on less than paper-size data: sqrt scaling of the paper lr, at most 5e-3
    mid = resolve_config(SAETrainConfig(), site="expert.blocks.0.hook_resid_post", d_in=1024, n_train=1_000_000)
    assert mid.lr == pytest.approx(1e-4 * math.sqrt(40_000 * 10_000 / (mid.batch_size * mid.steps)))
    fewer = resolve_config(SAETrainConfig(steps=20), site="expert.blocks.0.hook_resid_post", d_in=1024, n_train=5_000)
    assert fewer.lr == 5e-3  # the ceiling
    assert resolve_config(SAETrainConfig(lr=1e-3), site="expert.blocks.0.hook_resid_post", d_in=64, n_train=5_000).lr == 1e-3
    with pytest.raises(SAEConfigError, match="k = 600 must be smaller"):
        resolve_config(SAETrainConfig(k=600), site="expert.blocks.0.hook_resid_post", d_in=64, n_train=5_000)
