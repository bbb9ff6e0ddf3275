"""The LeRobot adapter on tiny random SmolVLA, pi0 and pi0.5 models built with LeRobot's own classes (runs in the
LeRobot environment, scripts/lerobot_env.sh; skipped where LeRobot is not installed)."""

from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("lerobot.policies.smolvla.modeling_smolvla", reason="LeRobot is not installed (scripts/lerobot_env.sh)")

from eventsae.policies.lerobot.adapter import LeRobotPolicy  # noqa: E402
from eventsae.policies.lerobot.tiny import write_tiny_smolvla  # noqa: E402
from eventsae.policies.lerobot.tiny_pi import read_shim, tiny_pi_shim, write_tiny_pi  # noqa: E402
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

    def sink(site, hidden, info) -> None:
        rec(site, hidden, info)
        infos.append(info)

    with capture(policy, policy.sites(), sink):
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


def test_a_padded_prefix_gives_every_position_a_kind(tmp_path):
    """SmolVLA with prefix_length > 0 pads its prefix with zero embeddings: the pad positions are 'pad' tokens, and
    the expert's positions follow the padded prefix (tests/policies/test_lerobot_adapter.py checks the same on a
    stand-in without LeRobot)."""
    pol = open_policy(f"lerobot:{write_tiny_smolvla(tmp_path / 'padded', seed=2, prefix_length=40)}")
    pol.reset(2, seeds=[0, 1])
    got = {}
    with capture(pol, ["backbone.blocks.0.hook_resid_post", "expert.blocks.0.hook_resid_post"],
                 lambda s, h, i: got.setdefault(i.stream, (tuple(h.shape), i))):
        pol.act(make_obs(2))
    (shape, back), (_, expert) = got["backbone"], got["expert"]
    n_text = int((back.token_kinds == "text").sum())
    assert shape[1] == 40 == len(back.token_kinds)
    assert list(back.token_kinds) == ["image"] * 4 + ["text"] * n_text + ["state"] + ["pad"] * (40 - 5 - n_text)
    assert list(expert.token_positions) == list(range(40, 44))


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
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy  # pyright: ignore[reportMissingImports]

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
    assert isinstance(pol, LeRobotPolicy) and pol.action_dim == 7 and pol.state_width == 8  # LeRobot's LIBERO layout
    assert pol.eval_protocol("libero").refusals == ()


# --- LeRobot's LIBERO protocol on a model with the features of a LIBERO fine-tune ---

LIBERO_TASK = "turn_on_the_stove"  # libero_goal


def _libero_obs(B: int, seed: int = 0, size: int = 64):
    from eventsae.envs.libero import LiberoObservation

    base = make_obs(B, seed)
    rng = np.random.default_rng(seed + 1)
    fields = {f: getattr(base, f) for f in ("image", "proprio", "ee_pos", "gripper", "obj_pos", "goal_pos", "success",
                                            "step")}
    return LiberoObservation(**fields, instruction=["turn on the stove"] * B, task=LIBERO_TASK,
                             views=rng.integers(0, 255, (B, 2, size, size, 3), dtype=np.uint8),
                             state=rng.normal(size=(B, 8)).astype(np.float32),
                             view_keys=("observation.images.image", "observation.images.image2"))


def test_libero_protocol_feeds_both_cameras_and_the_state_and_sends_7_dims(tmp_path):
    from eventsae.envs.worlds import policy_action_dim
    from eventsae.policies.lerobot.tiny import LIBERO_LAYOUT

    folder = write_tiny_smolvla(tmp_path / "tiny-smolvla-libero", seed=4, **LIBERO_LAYOUT)
    pol = open_policy(f"lerobot:{folder}")
    assert isinstance(pol, LeRobotPolicy)
    proto = pol.eval_protocol("libero")
    assert proto.refusals == () and proto.action_dim == 7 and proto.state == "libero_eef_axisangle_gripper"
    assert policy_action_dim(pol, "libero") == 7 and policy_action_dim(pol, "metaworld") == 4
    obs = _libero_obs(2, seed=3)
    batch = pol.batch(obs)
    np.testing.assert_allclose(batch["observation.images.image"].numpy(), obs.views[:, 0].transpose(0, 3, 1, 2) / 255.0)
    np.testing.assert_allclose(batch["observation.images.image2"].numpy(), obs.views[:, 1].transpose(0, 3, 1, 2) / 255.0)
    np.testing.assert_array_equal(batch["observation.state"].numpy(), obs.state)
    pol.reset(2, seeds=[0, 1])
    chunks = pol.sample_chunks(obs, np.arange(2))
    pol.reset(2, seeds=[0, 1])
    acts = pol.act(obs)
    assert acts.shape == (2, 7)
    np.testing.assert_allclose(acts, np.clip(chunks[:, 0], -1, 1), rtol=1e-6)  # LeRobot sends the action as it is
    plain = make_obs(2)
    plain.task = LIBERO_TASK
    from eventsae.policies.base import PolicyError

    pol.reset(2, seeds=[0, 1])  # empty queues: the next act computes a chunk from the observation
    with pytest.raises(PolicyError, match="no view for 'observation.images.image'"):
        pol.act(plain)


# --- pi0 / pi0.5: LeRobot's PI0Policy / PI05Policy at tiny sizes (eventsae.policies.lerobot.tiny_pi's shim) ---

PI_KINDS = ("pi0", "pi05")
W = "model.paligemma_with_expert"


@pytest.fixture(scope="module", params=PI_KINDS)
def pi_ckpt(request, tmp_path_factory) -> tuple[str, Path]:
    return request.param, write_tiny_pi(tmp_path_factory.mktemp(request.param) / f"tiny-{request.param}", request.param,
                                        seed=3)


@pytest.fixture(scope="module")
def pi_policy(pi_ckpt) -> LeRobotPolicy:
    pol = open_policy(f"lerobot:{pi_ckpt[1]}")
    assert isinstance(pol, LeRobotPolicy) and pol.config_type == pi_ckpt[0]
    return pol


def test_pi_sites_in_order_with_their_shapes_and_forward_info(pi_ckpt, pi_policy):
    kind, policy = pi_ckpt[0], pi_policy
    assert policy.sites() == ([f"backbone.blocks.{L}.{h}" for L in range(3) for h in ("hook_resid_post", "hook_mlp_out")]
                              + [f"expert.blocks.{L}.{h}" for L in range(4) for h in ("hook_resid_post", "hook_mlp_out")])
    assert (policy.site_module_path("backbone.blocks.2.hook_resid_post")
            == f"{W}.paligemma.model.language_model.layers.2.eventsae_resid_post")
    assert policy.site_module_path("expert.blocks.0.hook_mlp_out") == f"{W}.gemma_expert.model.layers.0.eventsae_mlp_out"
    assert (policy.site_dim("backbone.blocks.0.hook_resid_post"), policy.site_dim("expert.blocks.3.hook_mlp_out")) == (32, 16)
    policy.reset(3, seeds=[0, 1, 2])
    rec, infos = SiteRecorder(), []

    def sink(site, hidden, info) -> None:
        rec(site, hidden, info)
        infos.append(info)

    with capture(policy, policy.sites(), sink):
        policy.act(make_obs(3))
    n_text = 16 if kind == "pi0" else 24  # the prompt padded to tokenizer_max_length
    P = 16 + n_text  # 16 image tokens (32 px, patch 8)
    assert list(infos[0].token_kinds) == ["image"] * 16 + ["text"] * n_text
    n_suffix = 5 if kind == "pi0" else 4  # pi0: the state token, then the 4 action tokens
    expect = [(f"backbone.blocks.{L}.{h}", (3, P, 32), -1) for L in range(3) for h in ("hook_mlp_out", "hook_resid_post")]
    for k in range(3):
        expect += [(f"expert.blocks.{L}.{h}", (3, n_suffix, 16), k) for L in range(4)
                   for h in ("hook_mlp_out", "hook_resid_post")]
    assert [(f.site, f.shape, f.denoise_step) for f in rec.fired] == expect
    last = infos[-1]
    head = ["state"] if kind == "pi0" else []
    assert last.stream == "expert" and list(last.token_kinds) == head + ["action"] * 4
    assert list(last.action_offsets) == [-1] * len(head) + [0, 1, 2, 3]
    assert list(last.predicts_action) == [False] * len(head) + [True] * 4
    assert list(last.token_positions) == list(range(P, P + n_suffix)) and last.step == 0


def test_pi_chunks_replan_per_slot_and_align_to_env_steps(pi_policy):
    pi_policy.reset(2, seeds=[0, 1])
    steps = []
    with capture(pi_policy, ["expert.blocks.0.hook_resid_post"], lambda s, h, i: steps.append((i.step, i.denoise_step))):
        for t in range(5):
            pi_policy.act(make_obs(2, seed=t, step=t))
    assert steps == [(t, k) for t in (0, 2, 4) for k in range(3)]  # t_env = t_chunk + r, n_action_steps = 2


def test_pi_taps_are_the_residual_stream_gate_included(pi_ckpt, pi_policy):
    """Each resid tap is the next layer's input (the final norm's after the last layer); each MLP tap is the MLP's
    output times the post-attention norm's gate: pi0.5's expert has an adaRMS gate, which the tap must include."""
    kind, policy = pi_ckpt[0], pi_policy
    root = policy.root_module()
    got, seen = {}, {}
    handles = []

    def keep(key, x):  # first firing only; returns None so that no hook changes what the model computes
        if key not in seen:
            seen[key] = x if x is None else x.clone()

    for stream in ("backbone", "expert"):
        for L, layer in enumerate(policy.layers[stream]):
            handles.append(layer.register_forward_pre_hook(lambda m, a, _k=(stream, L): keep(_k, a[0])))
            handles.append(layer.mlp.register_forward_hook(lambda m, a, o, _k=("mlp", stream, L): keep(_k, o)))
            handles.append(layer.post_attention_layernorm.register_forward_hook(
                lambda m, a, o, _k=("gate", stream, L): keep(_k, o[1])))
        norm = root.get_submodule(policy.paths[stream] + ".norm")
        handles.append(norm.register_forward_pre_hook(lambda m, a, _k=(stream, "norm"): keep(_k, a[0])))
    policy.reset(2, seeds=[0, 1])
    try:
        with capture(policy, policy.sites(), lambda s, h, i: None if s in got else got.__setitem__(s, h.clone())):
            policy.act(make_obs(2))
    finally:
        for h in handles:
            h.remove()
    for stream, n in (("backbone", 3), ("expert", 4)):
        for L in range(n):
            nxt = seen[(stream, L + 1)] if L + 1 < len(policy.layers[stream]) else seen[(stream, "norm")]
            assert torch.equal(got[f"{stream}.blocks.{L}.hook_resid_post"], nxt), (stream, L)
            gate, mlp = seen[("gate", stream, L)], seen[("mlp", stream, L)]
            gated = stream == "expert" and kind == "pi05"
            assert (gate is not None) == gated, (stream, L)
            want = mlp if gate is None else mlp * gate
            assert torch.equal(got[f"{stream}.blocks.{L}.hook_mlp_out"], want), (stream, L)
            if gated:  # the gate matters: the ungated MLP output is not what reaches the residual stream
                assert (got[f"{stream}.blocks.{L}.hook_mlp_out"] - mlp).abs().max() > 1e-3


def test_pi_actions_are_lerobots_own(pi_ckpt, pi_policy):
    from lerobot.policies.factory import get_policy_class  # pyright: ignore[reportMissingImports]

    kind, ckpt = pi_ckpt
    shim = read_shim(ckpt)
    assert shim is not None and shim["vocab_size"] < 1000  # the tiny sizes travel with the checkpoint
    with tiny_pi_shim(shim):
        plain = get_policy_class(kind).from_pretrained(str(ckpt)).eval()
    obs = make_obs(2, seed=4)
    pi_policy.reset(2, seeds=[5, 6])
    ours = pi_policy.sample_chunks(obs, np.array([0, 1]))
    noise = torch.stack([torch.randn((4, 8), generator=torch.Generator().manual_seed(s + 7919)) for s in (5, 6)])
    plain.reset()
    with torch.no_grad():
        theirs = pi_policy.post(plain.predict_action_chunk(pi_policy.pre(pi_policy.batch(obs)), noise=noise)).numpy()
    np.testing.assert_allclose(ours, theirs, atol=1e-6)
    assert ours.shape == (2, 4, 4) and np.abs(ours[0] - ours[1]).max() > 1e-4


def test_pi_edits_change_actions_and_exact_reconstruction_does_not(pi_policy):
    check_edits(pi_policy, "expert.blocks.1.hook_resid_post", atol=1e-4)
    check_edits(pi_policy, "backbone.blocks.1.hook_resid_post", atol=1e-4)
    check_edits(pi_policy, "expert.blocks.3.hook_mlp_out", atol=1e-4)  # pi0.5: the gated MLP contribution


def test_pi_pipeline_record_sae_codes_rank_zero_out(pi_ckpt, tmp_path):
    site = "expert.blocks.1.hook_resid_post"
    out = run_pipeline(tmp_path / "run", f"lerobot:{pi_ckpt[1]}", site, aggregation="kind_mean:action")
    assert "baseline" in out["conditions"] and any(c != "baseline" for c in out["conditions"])
    assert len(out["rankings"]["event_aligned"]) == 2


@pytest.mark.parametrize("kind", PI_KINDS)
def test_a_tiny_pi_type_opens_without_a_folder(kind):
    pol = open_policy(f"lerobot:{kind}")
    assert isinstance(pol, LeRobotPolicy) and pol.config_type == kind
    assert pol.sites()[-1] == "expert.blocks.3.hook_mlp_out"


def test_the_tiny_pi_shim_is_undone_on_exit(pi_ckpt):
    from lerobot.policies.pi0 import modeling_pi0  # pyright: ignore[reportMissingImports]
    from lerobot.policies.pi05 import modeling_pi05  # pyright: ignore[reportMissingImports]

    shim = read_shim(pi_ckpt[1])
    assert shim is not None
    before = [(m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma, m.PiGemmaForCausalLM)
              for m in (modeling_pi0, modeling_pi05)]
    with tiny_pi_shim(shim):
        assert modeling_pi05.get_gemma_config("gemma_2b").width == 32
    assert [(m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma, m.PiGemmaForCausalLM)
            for m in (modeling_pi0, modeling_pi05)] == before
    assert modeling_pi0.get_gemma_config("gemma_2b").width == 2048
