"""The OpenVLA adapter on a tiny checkpoint in the released layout: files and tensor names, loading through the
adapter's loading path, ordered sites and shapes, OpenVLA's action arithmetic, batching, and the pipeline."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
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

    def sink(s, h, i) -> None:
        rec(s, h, i)
        infos.append((s, i))

    with capture(policy, policy.sites(), sink):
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


# --- the LIBERO evaluation protocol on a 7-d checkpoint (upstream: openvla/openvla run_libero_eval.py) ---

LIBERO_TASK = "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket"  # libero_10
Q01 = [-0.9, -0.8, -0.9, -0.1, -0.1, -0.2, 0.0]
Q99 = [0.9, 0.8, 0.9, 0.1, 0.1, 0.2, 1.0]


@pytest.fixture(scope="module")
def ckpt7(tmp_path_factory) -> Path:
    """A tiny 7-d LIBERO fine-tune: statistics under ``libero_10_no_noops`` with the gripper unmasked, as released."""
    return write_tiny_openvla(tmp_path_factory.mktemp("openvla7") / "tiny-openvla-7d", action_dim=7, seed=3,
                              norm_key="libero_10_no_noops", q01=Q01, q99=Q99, mask=[True] * 6 + [False])


@pytest.fixture(scope="module")
def policy7(ckpt7) -> OpenVLAPolicy:
    pol = open_policy(f"openvla:{ckpt7}")
    assert isinstance(pol, OpenVLAPolicy)
    return pol


def _libero_obs(B: int, seed: int = 0, task: str = LIBERO_TASK, view_size: int = 224):
    """A LIBERO observation as an env with the OpenVLA protocol builds it (views = the prepared agent view)."""
    from eventsae.envs.libero import LiberoObservation

    base = make_obs(B, seed)
    rng = np.random.default_rng(seed + 1)
    fields = {f: getattr(base, f) for f in ("image", "proprio", "ee_pos", "gripper", "obj_pos", "goal_pos", "success",
                                            "step")}
    return LiberoObservation(**fields, instruction=["put both the alphabet soup and the tomato sauce in the basket"] * B,
                             task=task, views=rng.integers(0, 255, (B, 1, view_size, view_size, 3), dtype=np.uint8),
                             state=np.zeros((B, 0), np.float32), view_keys=("image",))


def test_7d_policy_carries_the_libero_protocol_and_the_world_width(policy7, ckpt7):
    from eventsae.envs.worlds import policy_action_dim, spec_protocol
    from eventsae.policies.openvla.protocol import folder_protocol

    proto = policy7.eval_protocol("libero")
    assert proto.action_dim == 7 and proto.action_map == tuple(range(7)) and proto.refusals == ()
    assert proto.gripper.unit_to_signed and proto.gripper.binarize and proto.gripper.invert
    assert proto.images.center_crop_area == 0.9 and proto.unnorm_fallback == "_no_noops"
    # the crash: the env was built 7 wide while the policy sent 4 columns; now both come from the protocol
    assert policy_action_dim(policy7, "libero") == 7 and policy_action_dim(policy7, "metaworld") == 4
    assert folder_protocol(ckpt7, "libero") == proto == spec_protocol(f"openvla:{ckpt7}", "libero")
    assert folder_protocol(ckpt7, "metaworld") == policy7.eval_protocol("metaworld")


def test_7d_policy_acts_on_libero_by_upstreams_arithmetic(policy7):
    obs = _libero_obs(3, seed=4)
    obs.instruction = ["put both the alphabet soup and the tomato sauce in the basket", "open the drawer",
                       "push the puck to the goal"]
    got = policy7.act(obs)
    assert got.shape == (3, 7) and got.dtype == np.float32 and policy7.unnorm_key == "libero_10_no_noops"
    tokens = policy7.predict_tokens(obs, np.arange(3), images=obs.views[:, 0])
    V, centres = policy7.vocab, (np.linspace(-1, 1, 256)[:-1] + np.linspace(-1, 1, 256)[1:]) / 2
    a = centres[np.clip(V - tokens - 1, 0, 254)]
    q01, q99 = np.array(Q01), np.array(Q99)
    raw = np.concatenate([0.5 * (a[:, :6] + 1) * (q99[:6] - q01[:6]) + q01[:6], a[:, 6:]], axis=1)  # mask: not gripper
    want = raw.copy()
    want[:, 6] = -np.sign(2 * raw[:, 6] - 1)  # normalize_gripper_action(binarize=True), then invert_gripper_action
    np.testing.assert_allclose(got, np.clip(want, -1, 1), rtol=1e-6, atol=1e-7)
    assert set(np.unique(got[:, 6])) <= {-1.0, 1.0}
    # the images the model saw are the protocol's views, not the recorded frames
    other = _libero_obs(3, seed=4)
    other.instruction, other.image = obs.instruction, np.zeros_like(obs.image)
    np.testing.assert_array_equal(policy7.act(other), got)


def test_libero_refuses_what_upstream_never_ran(policy7, ckpt7, tmp_path):
    import shutil

    from eventsae.envs.libero_protocol import ProtocolError
    from eventsae.envs.worlds import policy_protocol, world_env_factory

    plain = make_obs(2)
    plain.task = LIBERO_TASK  # an env built without the protocol: no prepared views
    with pytest.raises(ProtocolError, match="no agent view prepared by the protocol"):
        policy7.act(plain)
    with pytest.raises(PolicyError, match="no action statistics for suite libero_goal"):
        policy7.act(_libero_obs(1, task="turn_on_the_stove"))
    with pytest.raises(ProtocolError, match="env takes 4-d actions but the protocol sends 7-d"):
        world_env_factory("libero", action_dim=4, protocol=policy_protocol(policy7, "libero"))
    four = tmp_path / "tiny-openvla-7d-map4"
    shutil.copytree(ckpt7, four)
    (four / "eventsae_adapter.json").write_text(json.dumps({"action_map": [0, 1, 2, 6]}))
    with pytest.raises(ProtocolError, match="action_map \\[0, 1, 2, 6\\] on LIBERO"):
        world_env_factory("libero", protocol=policy_protocol(open_policy(f"openvla:{four}"), "libero"))
    aug = tmp_path / "openvla-7b-finetuned-libero-10-image_aug"
    shutil.copytree(ckpt7, aug)
    (aug / "eventsae_adapter.json").write_text(json.dumps({"center_crop": False}))
    with pytest.raises(ProtocolError, match="image_aug.*center_crop is off"):
        world_env_factory("libero", protocol=policy_protocol(open_policy(f"openvla:{aug}"), "libero"))
    (aug / "eventsae_adapter.json").write_text(json.dumps({"centre_crop": False}))
    with pytest.raises(PolicyError, match="eventsae_adapter.json: unknown keys \\['centre_crop'\\]"):
        open_policy(f"openvla:{aug}")


def test_dataset_statistics_json_replaces_norm_stats(ckpt7, tmp_path):
    import shutil

    folder = tmp_path / "with-stats"
    shutil.copytree(ckpt7, folder)
    stats = {"libero_10": {"action": {"q01": [-2.0] * 7, "q99": [2.0] * 7, "mask": [True] * 6 + [False]}}}
    (folder / "dataset_statistics.json").write_text(json.dumps(stats))
    pol = open_policy(f"openvla:{folder}")
    assert isinstance(pol, OpenVLAPolicy) and set(pol.norm_stats) == {"libero_10"}
    pol.act(_libero_obs(1))
    assert pol.unnorm_key == "libero_10" and pol.q99[0] == 2.0  # the suite's own key, before any _no_noops


def test_the_processor_resizes_as_pil_does(policy7):
    from PIL import Image

    imgs = np.random.default_rng(0).integers(0, 255, (2, 64, 48, 3), dtype=np.uint8)
    got = policy7.pixels(imgs).numpy()
    size = policy7.ckpt.image_sizes[0]
    for tower, (mean, std) in enumerate(zip(policy7.ckpt.means, policy7.ckpt.stds)):
        for r in range(2):
            want = np.asarray(Image.fromarray(imgs[r]).resize((size, size), Image.Resampling.BICUBIC), np.float32)
            want = (want / 255.0 - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
            np.testing.assert_allclose(got[r, 3 * tower:3 * tower + 3], want.transpose(2, 0, 1), atol=1e-6)
    from eventsae.policies.openvla.adapter import letterbox

    boxed = np.asarray(letterbox(Image.fromarray(imgs[0]), (124, 116, 104)))
    assert boxed.shape == (64, 64, 3) and (boxed[:, :8] == (124, 116, 104)).all()
    np.testing.assert_array_equal(boxed[:, 8:56], imgs[0])


# --- devices: a CUDA policy's tensors, simulated (the CPU stands in; a device check catches host tensors) ---




def _sae(d: int = 8, m: int = 16):
    from eventsae.sae.model import BatchTopKSAE

    torch.manual_seed(0)
    sae = BatchTopKSAE(d, m, k=4, activation="topk")
    with torch.no_grad():
        for p in sae.parameters():
            p.normal_(0.0, 0.5)
    return sae


def test_a_cuda_hidden_state_is_copied_to_the_host_when_recorded(simulated_device):
    from eventsae.recording import SiteBuffers
    from eventsae.sites import ForwardInfo

    hidden = torch.randn(2, 3, 8).as_subclass(simulated_device.tensor)
    with pytest.raises(TypeError, match="can't convert"):
        hidden.detach().to(torch.float32).numpy()  # the old path: .numpy() on a device tensor
    bufs = SiteBuffers(["s"], None, np.dtype("float32"))
    info = ForwardInfo("backbone", 0, 0, np.array(["image", "text", "action"]), np.full(3, -1), np.arange(2))
    bufs("s", hidden, info)
    rows, ix = bufs.pop("s", 1)
    np.testing.assert_array_equal(rows, hidden.as_subclass(torch.Tensor)[1].numpy())


def test_edits_follow_the_policy_device_and_leave_the_sae_where_it_was(simulated_device):
    from eventsae.interventions import DecoderSteering, LatentEdit, Reconstruction, RedirectedEdit, SlotRouter
    from eventsae.sites import ForwardInfo

    sae = _sae()
    x = torch.randn(2, 3, 8)
    info = ForwardInfo("backbone", 0, 0, np.array(["image", "text", "action"]), np.full(3, -1), np.arange(2))
    with pytest.raises(RuntimeError, match="same device"):
        sae.encode(x.as_subclass(simulated_device.tensor))  # a host SAE on a device hidden state: what CUDA refuses
    edits = [LatentEdit(sae, [0, 3], 0.0), LatentEdit(sae, [1], 0.5, token_kind="action"), Reconstruction(sae),
             RedirectedEdit(sae, [2], 0.0, seed=1), DecoderSteering(sae, 4, 2.0, token_kind="text")]
    for edit in edits:
        want = edit(x, info)
        got = edit(x.as_subclass(simulated_device.tensor), info)
        assert isinstance(got, simulated_device.tensor), type(edit).__name__
        torch.testing.assert_close(got.as_subclass(torch.Tensor), want.as_subclass(torch.Tensor))
    router = SlotRouter([(0, 1, LatentEdit(sae, [0], 0.0)), (1, 1, LatentEdit(sae, [5], 0.0))])
    assert isinstance(router(x.as_subclass(simulated_device.tensor), info), simulated_device.tensor)
    assert not isinstance(sae.W_dec, simulated_device.tensor)  # the SAE passed in stays on the host (stored activations use it)
    assert sae.encode(x).shape == (2, 3, 16)


def test_a_llama_sentencepiece_tokenizer_gets_openvlas_prompt_and_space_token(tmp_path):
    """The released checkpoints' tokenizer is Llama 2's SentencePiece model (``tokenizer.model``): a tiny one trained
    here on the prompts. predict_action appends id 29871 (``▁``) when the prompt's last id is not it."""
    import io

    import sentencepiece as spm

    from eventsae.envs.libero_suites import LIBERO_TASKS
    from eventsae.envs.suites import all_instructions

    texts = [t for v in all_instructions().values() for t in v] + [d for s in LIBERO_TASKS.values() for _, d in s]
    prompts = [PROMPT.format(instruction=t.lower()) for t in texts]
    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(sentence_iterator=iter(prompts * 5), model_writer=buf, vocab_size=700,
                                   model_type="bpe", character_coverage=1.0, byte_fallback=True, hard_vocab_limit=False,
                                   unk_id=0, bos_id=1, eos_id=2, pad_id=-1, normalization_rule_name="identity",
                                   remove_extra_whitespaces=False, minloglevel=2)
    (tmp_path / "llama.model").write_bytes(buf.getvalue())
    sp = spm.SentencePieceProcessor(model_proto=buf.getvalue())
    folder = write_tiny_openvla(tmp_path / "tiny-openvla-llama", action_dim=7, seed=5, norm_key="libero_10_no_noops",
                                sentencepiece_model=tmp_path / "llama.model")
    assert (folder / "tokenizer.model").exists() or (folder / "tokenizer.json").exists()
    pol = open_policy(f"openvla:{folder}")
    assert isinstance(pol, OpenVLAPolicy)
    space = sp.piece_to_id("▁")
    assert pol.space_id == space and pol.vocab == sp.get_piece_size()
    text = "Put both the alphabet soup and the tomato sauce in the basket"
    ids = pol.prompt_ids([text])[0]
    want = [1] + sp.encode(PROMPT.format(instruction=text.lower()))
    assert want[-1] != space and ids == want + [space]
    obs = _libero_obs(2, seed=6)
    acts = pol.act(obs)
    assert acts.shape == (2, 7) and set(np.unique(acts[:, 6])) <= {-1.0, 1.0}


def test_the_device_option_is_checked_and_reaches_the_adapter(ckpt, tmp_path, capsys):
    from eventsae import devices
    from eventsae.cli import run as cli

    with pytest.raises(ValueError, match="device 'gpu'; valid: auto, cpu, cuda"):
        devices.resolve_device("gpu")
    with devices.using("cpu"):
        assert devices.requested_device() == "cpu"
    pol = devices.open_policy_on(f"openvla:{ckpt}", "cpu")
    assert isinstance(pol, OpenVLAPolicy) and pol.device.type == "cpu"
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="torch sees no CUDA device"):
            devices.resolve_device("cuda")
        assert cli(["record", "--run", str(tmp_path / "r"), "--policy", f"openvla:{ckpt}", "--tasks", "reach-v3",
                    "-n", "1", "--device", "cuda"]) != 0
        assert "torch sees no CUDA device" in capsys.readouterr().err
        assert cli(["policy", "eval", "--policy", f"openvla:{ckpt}", "--episodes", "1", "--device", "cuda"]) != 0
        assert "torch sees no CUDA device" in capsys.readouterr().err


def test_policy_eval_opens_the_policy_on_its_device(ckpt, monkeypatch, capsys):
    from eventsae import devices
    from eventsae.cli import run as cli
    from eventsae.policies.base import PolicyError

    seen = []

    def opened(spec, device):  # where the command opens its policy; stops it there
        seen.append((spec, device))
        raise PolicyError("opened")

    monkeypatch.setattr(devices, "open_policy_on", opened)
    assert cli(["policy", "eval", "--policy", f"openvla:{ckpt}", "--episodes", "1", "--device", "cpu"]) != 0
    assert seen == [(f"openvla:{ckpt}", "cpu")] and "opened" in capsys.readouterr().err
