"""The OpenVLA adapter on a tiny checkpoint in the released layout: files and tensor names, loading through the
adapter's loading path, ordered sites and shapes, OpenVLA's action arithmetic, batching, and the pipeline."""

import json
from pathlib import Path

import numpy as np
import pytest
from safetensors import safe_open

from eventsae.policies.base import PolicyError
from eventsae.policies.openvla import OpenVLAPolicy, write_tiny_openvla
from eventsae.policies.openvla.adapter import PROMPT
from eventsae.policies.resolve import open_policy
from eventsae.rollout_loop import take_rows
from eventsae.sites import SiteError, SiteRecorder, capture

from .conftest import make_obs
from .vla_pipeline import check_edits, run_pipeline


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    return write_tiny_openvla(tmp_path_factory.mktemp("openvla") / "tiny-openvla", action_dim=4, seed=3)


@pytest.fixture(scope="module")
def policy(ckpt) -> OpenVLAPolicy:
    pol = open_policy(f"openvla:{ckpt}")
    assert isinstance(pol, OpenVLAPolicy)
    return pol


def _keys(folder: Path) -> dict[str, tuple]:
    out = {}
    for f in folder.glob("model-*.safetensors"):
        with safe_open(str(f), framework="pt") as h:
            out.update({k: tuple(h.get_slice(k).get_shape()) for k in h.keys()})  # noqa: SIM118
    return out


def test_checkpoint_has_the_released_layout(ckpt):
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["model_type"] == "openvla" and cfg["architectures"] == ["OpenVLAForActionPrediction"]
    index = json.loads((ckpt / "model.safetensors.index.json").read_text())
    shards = sorted(set(index["weight_map"].values()))
    assert len(shards) > 1 and all((ckpt / s).exists() for s in shards)
    keys = _keys(ckpt)
    assert set(keys) == set(index["weight_map"])
    for k in ["language_model.model.embed_tokens.weight", "language_model.model.layers.1.mlp.down_proj.weight",
              "language_model.model.layers.0.self_attn.q_proj.weight", "language_model.model.norm.weight",
              "language_model.lm_head.weight", "projector.fc1.weight", "projector.fc3.bias",
              "vision_backbone.featurizer.patch_embed.proj.weight", "vision_backbone.featurizer.cls_token",
              "vision_backbone.featurizer.reg_token", "vision_backbone.featurizer.blocks.0.ls1.scale_factor",
              "vision_backbone.featurizer.blocks.1.attn.qkv.weight", "vision_backbone.featurizer.norm.weight",
              "vision_backbone.fused_featurizer.pos_embed", "vision_backbone.fused_featurizer.attn_pool.latent",
              "vision_backbone.fused_featurizer.attn_pool.kv.weight", "vision_backbone.fused_featurizer.attn_pool.mlp.fc2.bias"]:
        assert k in keys, k
    # patch-only position embeddings (DINOv2-reg), 4 register tokens, the fused projector's 4x width
    assert keys["vision_backbone.featurizer.pos_embed"] == (1, 4, 16)
    assert keys["vision_backbone.featurizer.reg_token"] == (1, 4, 16)
    assert keys["projector.fc1.weight"] == (4 * 40, 40)
    assert keys["language_model.model.embed_tokens.weight"][0] == cfg["text_config"]["vocab_size"]
    assert not any("fused_featurizer.cls_token" in k or "ls1" in k and "fused" in k for k in keys)


def test_loading_reads_every_tensor(ckpt, policy):
    state = policy.model.state_dict()
    for f in ckpt.glob("model-*.safetensors"):
        with safe_open(str(f), framework="pt") as h:
            for k in h.keys():  # noqa: SIM118
                assert np.array_equal(h.get_tensor(k).numpy(), state[k].numpy()), k


def test_broken_checkpoints_are_named(ckpt, tmp_path):
    import shutil

    from safetensors.torch import load_file, save_file

    bad = tmp_path / "bad"
    shutil.copytree(ckpt, bad)
    shard = sorted(bad.glob("model-*.safetensors"))[0]
    tensors = load_file(str(shard))
    name = next(iter(tensors))
    tensors[name] = tensors[name].flatten()[:1].clone()
    save_file(tensors, str(shard))
    with pytest.raises(PolicyError, match="shape mismatch"):
        open_policy(f"openvla:{bad}")
    shard.unlink()
    with pytest.raises(PolicyError, match="missing"):
        open_policy(f"openvla:{bad}")
    with pytest.raises(PolicyError, match="not a folder"):
        open_policy(f"openvla:{tmp_path / 'nope'}")
    with pytest.raises(PolicyError, match="give a folder"):
        open_policy("openvla:")


def test_sites_in_order_with_their_shapes(policy):
    assert policy.sites() == [f"backbone.blocks.{L}.{h}" for L in range(2) for h in ("hook_resid_post", "hook_mlp_out")]
    assert policy.site_module_path("backbone.blocks.1.hook_resid_post") == "language_model.model.layers.1"
    assert policy.site_module_path("backbone.blocks.0.hook_mlp_out") == "language_model.model.layers.0.mlp"
    with pytest.raises(SiteError):
        policy.site_module_path("expert.blocks.0.hook_resid_post")
    obs = make_obs(3)
    obs.instruction = ["reach the goal", "push the puck to the goal", "open the drawer"]
    rec, infos = SiteRecorder(), []
    with capture(policy, policy.sites(), lambda s, h, i: (rec(s, h, i), infos.append((s, i)))):
        policy.act(obs)
    n_text = max(len(r) for r in policy.prompt_ids(obs.instruction)) - 1
    S = 1 + 4 + n_text  # BOS, 4 patches (28 px, patch 14; the two towers' features side by side), the prompt
    order = [(f.site, f.shape, f.call) for f in rec.fired]
    expect = []
    for call in range(4):
        for L in range(2):
            shape = (3, S if call == 0 else 1, 32)
            expect += [(f"backbone.blocks.{L}.hook_mlp_out", shape, call), (f"backbone.blocks.{L}.hook_resid_post", shape, call)]
    assert order == expect
    first = infos[0][1]
    assert list(first.token_kinds[:6]) == ["text"] + ["image"] * 4 + ["text"]
    assert first.predicts_action.sum() == 1 and first.predicts_action[-1]
    later = infos[-1][1]
    assert list(later.token_kinds) == ["action"] and later.predicts_action.all() and later.token_positions[0] == S + 2


def test_prompt_and_action_arithmetic(policy):
    ids = policy.prompt_ids(["Reach The Goal"])[0]
    tok = policy.tokenizer
    assert ids[0] == tok.bos_token_id and ids[-1] == tok.convert_tokens_to_ids("▁")
    assert tok.decode(ids[1:-1]).split() == tok.decode(tok(PROMPT.format(instruction="reach the goal"))["input_ids"][1:]).split()
    V = policy.vocab
    # predict_action: bins = clip(V - id - 1, 0, 254) -> centres of 256 edges over [-1, 1] -> q01/q99 where masked
    policy_q = (policy.q01.copy(), policy.q99.copy(), policy.mask.copy())
    try:
        policy.q01, policy.q99 = np.array([0.0, -2.0, 0.0, 0.0]), np.array([1.0, 2.0, 1.0, 1.0])
        policy.mask = np.array([True, True, True, False])
        centres = (np.linspace(-1, 1, 256)[:-1] + np.linspace(-1, 1, 256)[1:]) / 2
        got = policy.tokens_to_actions(np.array([[V - 1, V - 128, V - 256, V - 10]]))[0]
        want = [0.5 * (centres[0] + 1), 0.5 * (centres[127] + 1) * 4 - 2, 0.5 * (centres[254] + 1), centres[9]]
        np.testing.assert_allclose(got, want)
    finally:
        policy.q01, policy.q99, policy.mask = policy_q


def test_a_batch_acts_as_its_rows_one_by_one(policy):
    obs = make_obs(4, seed=5)
    obs.instruction = ["reach the goal", "push the puck to the goal", "open the drawer", "press the button"]
    whole = policy.act(obs)
    rows = np.stack([policy.act(take_rows(obs, [i]))[0] for i in range(4)])
    np.testing.assert_allclose(whole, rows, atol=1e-6)
    assert whole.shape == (4, 4) and whole.dtype == np.float32 and len(np.unique(whole, axis=0)) > 1


def test_edits_change_actions_and_exact_reconstruction_does_not(policy):
    check_edits(policy, "backbone.blocks.0.hook_resid_post", atol=0.0)
    check_edits(policy, "backbone.blocks.1.hook_mlp_out", atol=0.0)


def test_pipeline_record_sae_codes_rank_zero_out(ckpt, tmp_path):
    site = "backbone.blocks.1.hook_resid_post"
    out = run_pipeline(tmp_path / "run", f"openvla:{ckpt}", site, aggregation="kind_mean:action")
    assert "baseline" in out["conditions"] and any(c != "baseline" for c in out["conditions"])
    assert len(out["rankings"]["event_aligned"]) == 2
