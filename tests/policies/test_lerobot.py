"""The LeRobot SmolVLA adapter on a tiny random SmolVLA built with LeRobot's own classes (runs in the LeRobot
environment, scripts/lerobot_env.sh; skipped where LeRobot is not installed)."""

from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("lerobot.policies.smolvla.modeling_smolvla", reason="LeRobot is not installed (scripts/lerobot_env.sh)")

from eventsae.policies.lerobot.adapter import LeRobotPolicy  # noqa: E402
from eventsae.policies.lerobot.tiny import write_tiny_smolvla  # noqa: E402
from eventsae.policies.resolve import open_policy  # noqa: E402
from eventsae.sites import SiteRecorder, capture  # noqa: E402

from .conftest import make_obs  # noqa: E402
from .vla_pipeline import check_edits, run_pipeline  # noqa: E402


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    return write_tiny_smolvla(tmp_path_factory.mktemp("smolvla") / "tiny-smolvla", seed=2)


@pytest.fixture(scope="module")
def policy(ckpt) -> LeRobotPolicy:
    pol = open_policy(f"lerobot:{ckpt}")
    assert isinstance(pol, LeRobotPolicy)
    return pol


def test_sites_in_order_with_their_shapes_and_forward_info(policy):
    V = "model.vlm_with_expert"
    assert policy.sites() == ([f"backbone.blocks.{L}.{h}" for L in range(3) for h in ("hook_resid_post", "hook_mlp_out")]
                              + [f"expert.blocks.{L}.{h}" for L in range(4) for h in ("hook_resid_post", "hook_mlp_out")])
    assert policy.site_module_path("backbone.blocks.2.hook_resid_post") == f"{V}.vlm.model.text_model.layers.2.eventsae_resid_post"
    assert policy.site_module_path("expert.blocks.0.hook_mlp_out") == f"{V}.lm_expert.layers.0.eventsae_mlp_out"
    assert (policy.site_dim("backbone.blocks.0.hook_resid_post"), policy.site_dim("expert.blocks.3.hook_mlp_out")) == (32, 16)
    obs = make_obs(3)
    policy.reset(3, seeds=[0, 1, 2])
    rec, infos = SiteRecorder(), []
    with capture(policy, policy.sites(), lambda s, h, i: (rec(s, h, i), infos.append(i))):
        policy.act(obs)
    P = 4 + 6 + 1  # 4 image tokens (32 px, patch 8, pixel shuffle 2), the tokenized task (longest row), 1 state token
    n_text = int((infos[0].token_kinds == "text").sum())
    assert list(infos[0].token_kinds) == ["image"] * 4 + ["text"] * n_text + ["state"]
    P = 4 + n_text + 1
    expect = [(f"backbone.blocks.{L}.{h}", (3, P, 32), -1) for L in range(3) for h in ("hook_mlp_out", "hook_resid_post")]
    for k in range(3):
        expect += [(f"expert.blocks.{L}.{h}", (3, 4, 16), k) for L in range(4) for h in ("hook_mlp_out", "hook_resid_post")]
    assert [(f.site, f.shape, f.denoise_step) for f in rec.fired] == expect
    last = infos[-1]
    assert last.stream == "expert" and list(last.token_kinds) == ["action"] * 4 and list(last.action_offsets) == [0, 1, 2, 3]
    assert list(last.token_positions) == list(range(P, P + 4)) and last.predicts_action.all() and last.step == 0


def test_chunks_replan_per_slot_and_align_to_env_steps(policy):
    policy.reset(2, seeds=[0, 1])
    steps = []
    with capture(policy, ["expert.blocks.0.hook_resid_post"], lambda s, h, i: steps.append((i.step, i.denoise_step))):
        for t in range(5):
            policy.act(make_obs(2, seed=t, step=t))
    # n_action_steps = 2: chunks at t = 0, 2, 4 (t_env = t_chunk + r for offset r), 3 denoising steps each
    assert steps == [(t, k) for t in (0, 2, 4) for k in range(3)]


def test_the_taps_are_the_residual_stream(policy):
    root = policy.root_module()
    got, inputs = {}, {}
    handles = []

    def keep(key, x):  # first firing only; returns None so that no hook changes what the model computes
        if key not in inputs:
            inputs[key] = x.clone()

    for stream in ("backbone", "expert"):
        layers = policy.layers[stream]
        for L, layer in enumerate(layers):
            handles.append(layer.input_layernorm.register_forward_pre_hook(
                lambda m, a, _k=(stream, L): keep(_k, a[0])))
            handles.append(layer.mlp.register_forward_hook(lambda m, a, o, _k=("mlp", stream, L): keep(_k, o)))
        norm = root.get_submodule(policy.paths[stream] + ".norm")
        handles.append(norm.register_forward_pre_hook(lambda m, a, _k=(stream, "norm"): keep(_k, a[0])))
    sites = [s for s in policy.sites() if s.startswith("backbone") or ".blocks." in s]
    policy.reset(2, seeds=[0, 1])
    try:
        with capture(policy, sites, lambda s, h, i: None if s in got else got.__setitem__(s, h.clone())):
            policy.act(make_obs(2))
    finally:
        for h in handles:
            h.remove()
    for stream, n in (("backbone", 3), ("expert", 4)):
        for L in range(n):
            nxt = inputs[(stream, L + 1)] if L + 1 < len(policy.layers[stream]) else inputs[(stream, "norm")]
            assert torch.equal(got[f"{stream}.blocks.{L}.hook_resid_post"], nxt), (stream, L)
            assert torch.equal(got[f"{stream}.blocks.{L}.hook_mlp_out"], inputs[("mlp", stream, L)]), (stream, L)


def test_actions_are_lerobots_own(ckpt, policy):
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    plain = SmolVLAPolicy.from_pretrained(str(ckpt)).eval()
    obs = make_obs(2, seed=4)
    policy.reset(2, seeds=[5, 6])
    ours = policy.sample_chunks(obs, np.array([0, 1]))
    policy.reset(2, seeds=[5, 6])
    noise = torch.stack([torch.randn((4, 8), generator=torch.Generator().manual_seed(s + 7919)) for s in (5, 6)])
    plain.reset()
    with torch.no_grad():
        theirs = policy.post(plain.predict_action_chunk(policy.pre(policy.batch(obs)), noise=noise)).numpy()
    np.testing.assert_allclose(ours, theirs, atol=1e-6)
    assert ours.shape == (2, 4, 4)


def test_edits_change_actions_and_exact_reconstruction_does_not(policy):
    check_edits(policy, "expert.blocks.1.hook_resid_post", atol=1e-4)
    check_edits(policy, "backbone.blocks.1.hook_resid_post", atol=1e-4)
    check_edits(policy, "expert.blocks.3.hook_mlp_out", atol=1e-4)


def test_pipeline_record_sae_codes_rank_zero_out(ckpt, tmp_path):
    site = "expert.blocks.1.hook_resid_post"
    out = run_pipeline(tmp_path / "run", f"lerobot:{ckpt}", site, aggregation="kind_mean:action")
    assert "baseline" in out["conditions"] and any(c != "baseline" for c in out["conditions"])
    assert len(out["rankings"]["event_aligned"]) == 2


def test_a_tiny_type_opens_without_a_folder():
    pol = open_policy("lerobot:smolvla")
    assert pol.sites()[0] == "backbone.blocks.0.hook_resid_post"
