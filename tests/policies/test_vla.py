import numpy as np
import pytest
import torch

from eventsae.policies.base import PolicyError, load_policy
from eventsae.policies.builtin.common import discretise, encode_instructions
from eventsae.sites import ForwardInfo, SiteError, SiteRecorder, capture, patch


def test_token_vla_site_contract(obs4, tiny_policy):
    pol = tiny_policy("token")
    assert pol.sites() == [f"backbone.blocks.{L}.{h}" for L in range(2) for h in ("hook_resid_post", "hook_mlp_out")]
    rec = SiteRecorder()
    with capture(pol, pol.sites(), rec):
        pol.act(obs4)
    P = 16 + 12 + 1
    expected = []
    for call in range(4):
        S = P if call == 0 else 1
        for L in range(2):
            expected += [(f"backbone.blocks.{L}.hook_mlp_out", (4, S, 32), call), (f"backbone.blocks.{L}.hook_resid_post", (4, S, 32), call)]
    assert [(f.site, f.shape, f.call) for f in rec.fired] == expected


def test_flow_vla_site_contract(obs4, tiny_policy):
    pol = tiny_policy("flow")
    # The last backbone block feeds nothing the expert reads, so it is not a site.
    assert "backbone.blocks.1.hook_resid_post" not in pol.sites()
    assert "expert.blocks.1.hook_resid_post" in pol.sites()
    pol.reset(4)
    rec = SiteRecorder()
    with capture(pol, pol.sites(), rec):
        pol.act(obs4)
    P = 16 + 12 + 10
    H, N = pol.config.flow.chunk_len, pol.config.flow.denoise_steps
    expected = [("backbone.blocks.0.hook_mlp_out", (4, P, 32), -1), ("backbone.blocks.0.hook_resid_post", (4, P, 32), -1)]
    for k in range(N):
        for L in range(2):
            expected += [(f"expert.blocks.{L}.hook_mlp_out", (4, H, 16), k), (f"expert.blocks.{L}.hook_resid_post", (4, H, 16), k)]
    assert [(f.site, f.shape, f.denoise_step) for f in rec.fired] == expected
    # The next execute_steps - 1 steps run open-loop from the queue: no forward at all.
    rec2 = SiteRecorder()
    with capture(pol, pol.sites(), rec2):
        for _ in range(pol.config.flow.execute_steps - 1):
            pol.act(obs4)
    assert rec2.fired == []


def test_unknown_site_lists_valid_ones(tiny_policy):
    pol = tiny_policy("token")
    with pytest.raises(SiteError, match="valid sites: backbone.blocks.0.hook_resid_post"):
        with capture(pol, ["expert.blocks.0.hook_resid_post"], SiteRecorder()):
            pass
    with pytest.raises(SiteError, match="malformed"):
        with capture(pol, ["layer3"], SiteRecorder()):
            pass


def test_hooks_are_removed_even_on_error(obs4, tiny_policy):
    pol = tiny_policy("token")
    module = pol.get_submodule(pol.site_module_path("backbone.blocks.0.hook_resid_post"))
    with pytest.raises(RuntimeError):
        with capture(pol, ["backbone.blocks.0.hook_resid_post"], SiteRecorder()):
            raise RuntimeError("boom")
    with pytest.raises(RuntimeError):
        with patch(pol, "backbone.blocks.0.hook_resid_post", lambda h, info: h * 0):
            raise RuntimeError("boom")
    assert len(module._forward_hooks) == 0


def test_token_vla_kv_cache_decoding_matches_full_forward(tiny_policy, make_obs):
    pol = tiny_policy("token", seed=3)
    obs = make_obs(6, seed=1)
    actions = pol.act(obs)
    bins = discretise(torch.from_numpy(actions), 256)
    text = encode_instructions(pol.tokenizer, obs.instruction, pol.config.text_len)
    with torch.no_grad():
        logits = pol.training_logits(torch.from_numpy(obs.image), text, pol.state_tensor(obs), bins)
    assert torch.equal(logits.argmax(-1), bins)


@pytest.mark.parametrize("n_kv_heads", [2, 1])
def test_token_vla_lean_decode_hidden_states_match_the_hugging_face_forward(tiny_policy, make_obs, n_kv_heads):
    """Acting runs the lean decode path (policies/builtin/token_vla/decoding.py); every site's hidden states of
    its four calls equal the rows of one teacher-forced Hugging Face forward over prefix + action tokens."""
    pol = tiny_policy("token", seed=5, n_kv_heads=n_kv_heads)
    obs = make_obs(5, seed=2)
    sites = pol.sites()
    got: dict[str, list[torch.Tensor]] = {s: [] for s in sites}
    with capture(pol, sites, lambda site, h, info: got[site].append(h.clone())):
        actions = pol.act(obs)
    bins = discretise(torch.from_numpy(actions), 256)
    text = encode_instructions(pol.tokenizer, obs.instruction, pol.config.text_len)
    full: dict[str, torch.Tensor] = {}

    def keep(site, h, info):
        full[site] = h.clone()

    pol._info["backbone"] = ForwardInfo("backbone", 0, 0, np.array(["x"] * (pol.prefix_len + 3)),
                                        np.full(pol.prefix_len + 3, -1), np.arange(5))
    try:
        with capture(pol, sites, keep), torch.no_grad():
            pol.training_logits(torch.from_numpy(obs.image), text, pol.state_tensor(obs), bins)
    finally:
        pol._info.pop("backbone")
    # hooks on the final norm and the head see [B, S, d] with the predicting row last, as in the Hugging Face forward
    shapes = []
    lm = pol.language_model
    handles = [lm.model.norm.register_forward_pre_hook(lambda _m, args: shapes.append(("norm", tuple(args[0].shape)))),
               lm.lm_head.register_forward_hook(lambda _m, _i, out: shapes.append(("head", tuple(out.shape))))]
    try:
        pol.act(obs)
    finally:
        for h in handles:
            h.remove()
    vocab = lm.lm_head.out_features
    assert shapes == [("norm", (5, 1, 32)), ("head", (5, 1, vocab))] * 4
    for site in sites:
        assert [tuple(h.shape[:2]) for h in got[site]] == [(5, pol.prefix_len), (5, 1), (5, 1), (5, 1)]
        lean = torch.cat(got[site], dim=1)
        torch.testing.assert_close(lean, full[site], rtol=1e-5, atol=1e-5)


def test_patch_changes_actions_and_identity_patch_does_not(obs4, tiny_policy):
    pol = tiny_policy("token", seed=1)
    base = pol.act(obs4)
    with patch(pol, "backbone.blocks.1.hook_resid_post", lambda h, info: h):
        same = pol.act(obs4)
    np.testing.assert_array_equal(base, same)
    with patch(pol, "backbone.blocks.1.hook_resid_post", lambda h, info: h + 50.0 * torch.randn_like(h)):
        moved = pol.act(obs4)
    assert not np.array_equal(base, moved)


def test_patch_one_token_kind_only(obs4, tiny_policy):
    pol = tiny_policy("token", seed=2)
    seen = []

    def only_action(h, info):
        mask = torch.from_numpy(info.kind_mask("action"))
        seen.append(int(mask.sum()))
        return torch.where(mask[None, :, None], torch.zeros_like(h), h)

    with patch(pol, "backbone.blocks.0.hook_resid_post", only_action):
        pol.act(obs4)
    assert seen == [0, 1, 1, 1]


def test_flow_vla_is_reproducible_from_seeds_and_cache_is_restored(obs4, tiny_policy):
    pol = tiny_policy("flow", seed=4)
    pol.reset(4, seeds=[1, 2, 3, 4])
    a = pol.act(obs4)
    pol.reset(4, seeds=[1, 2, 3, 4])
    b = pol.act(obs4)
    np.testing.assert_array_equal(a, b)
    pol.reset(4, seeds=[9, 2, 3, 4])
    c = pol.act(obs4)
    assert not np.array_equal(a[0], c[0]) and np.array_equal(a[1:], c[1:])
    with torch.no_grad():
        text = encode_instructions(pol.tokenizer, obs4.instruction, pol.config.text_len)
        cache = pol.prefix_cache(pol.embed_prefix(torch.from_numpy(obs4.image), text, pol.state_tensor(obs4)))
        x, t = torch.randn(4, 8, 4), torch.full((4,), 0.5)
        v1 = pol.velocity(x, t, cache)
        cache.crop(-8)
        assert cache.get_seq_length() == pol.prefix_len
        v2 = pol.velocity(x, t, cache)
    torch.testing.assert_close(v1, v2)


@pytest.mark.parametrize("kind", ["token", "flow"])
def test_checkpoint_roundtrip_and_mismatch(tmp_path, kind, obs4, tiny_policy):
    pol = tiny_policy(kind, seed=5)
    pol.save(tmp_path / "ckpt")
    pol.reset(4, seeds=[0, 1, 2, 3])
    a = pol.act(obs4)
    loaded = load_policy(tmp_path / "ckpt")
    loaded.reset(4, seeds=[0, 1, 2, 3])
    np.testing.assert_array_equal(a, loaded.act(obs4))
    import json
    meta = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    meta["policy"]["d_ff"] = 48
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(PolicyError, match="do not match config.json"):
        load_policy(tmp_path / "ckpt")


def test_unknown_policy_error():
    with pytest.raises(PolicyError, match="unknown policy 'nope'"):
        load_policy("nope")


def test_flow_vla_state_paths(obs4, tiny_policy, tmp_path):
    """Fourier state-token embeddings are smooth in the bin value; state_to_expert feeds the state to the expert."""
    from eventsae.policies.builtin.common import discretise

    pol = tiny_policy("flow", seed=6, state_token_embedding="fourier")
    pol.config.flow.state_to_expert = True
    pol = type(pol)(pol.config, pol.tokenizer, pol.scaler, pol.instructions).eval()
    lookup = tiny_policy("flow", seed=6)
    images = torch.from_numpy(obs4.image[:1]).repeat(3, 1, 1, 1)
    text = encode_instructions(pol.tokenizer, list(obs4.instruction[:1]) * 3, pol.config.text_len)
    base = torch.zeros(1, pol.config.state_dim)
    one_bin = base + 2.0 / pol.config.state_bins
    far = base + 0.8
    state = torch.cat([base, one_bin, far])
    assert discretise(state, pol.config.state_bins)[:, 0].tolist() == [128, 129, 230]
    P = pol.vision.n_tokens + pol.config.text_len
    for p, smooth in ((pol, True), (lookup, False)):
        with torch.no_grad():
            emb = p.embed_prefix(images, text, state)[:, P:]
        near, away = (emb[1] - emb[0]).norm(), (emb[2] - emb[0]).norm()
        assert (near < 0.5 * away) == smooth  # lookup rows are unrelated: near ~ away
    with torch.no_grad():
        cache = pol.prefix_cache(pol.embed_prefix(images[:2], text[:2], base.repeat(2, 1)))
        x, t = torch.randn(2, 8, 4), torch.full((2,), 0.5)
        out = pol.expert_output(x, t, cache, torch.cat([base, far]))
    assert not torch.allclose(out[0], out[1])  # same prefix, same noise: the expert reads the state directly
    with pytest.raises(ValueError, match="pass state"):
        pol.expert_output(x, t, cache)
    pol.save(tmp_path / "ckpt")
    pol.reset(4, seeds=[0, 1, 2, 3])
    loaded = load_policy(tmp_path / "ckpt")
    loaded.reset(4, seeds=[0, 1, 2, 3])
    np.testing.assert_array_equal(pol.act(obs4), loaded.act(obs4))


def test_predicts_action_token_set_reaches_action_token_0(obs4, tiny_policy):
    """An edit on the rows that predict action tokens changes dx (token 0); one on action-kind rows cannot."""
    from eventsae.interventions import LatentEdit
    from eventsae.sae.model import BatchTopKSAE

    pol = tiny_policy("token", seed=3)
    seen = []

    def record(h, info):
        seen.append(info.kind_mask("predicts_action").copy())
        return h

    with patch(pol, "backbone.blocks.1.hook_resid_post", record):
        base = pol.act(obs4)
    # prefix call: only its last position predicts (action token 0); each action call's one row predicts the next token
    assert seen[0].sum() == 1 and seen[0][-1] and all(m.tolist() == [True] for m in seen[1:])
    assert len(seen) == pol.config.action_dim

    torch.manual_seed(0)
    d = pol.config.d_model
    sae = BatchTopKSAE(d_in=d, d_sae=4 * d, k=4)
    with torch.no_grad():
        sae.W_dec.copy_(torch.nn.functional.normalize(torch.randn(4 * d, d), dim=1))
        sae.W_enc.copy_(sae.W_dec.T * 5.0)  # every feature fires strongly on these states
    feats = list(range(4 * d))
    for kind, reaches_dx in (("action", False), ("predicts_action", True), (None, True)):
        edit = LatentEdit(sae, feats, alpha=-20.0, token_kind=kind)
        with patch(pol, "backbone.blocks.1.hook_resid_post", edit):
            moved = pol.act(obs4)
        assert (not np.array_equal(moved[:, 0], base[:, 0])) == reaches_dx, kind


@pytest.mark.parametrize("kind", ["token", "flow"])
def test_parity_of_the_identity_edit_and_of_a_slightly_lossy_one(obs4, tiny_policy, kind):
    """The parity check's outputs on the built-in VLAs: the identity edit stays within the tolerance; a nudge of
    0.2 ||x|| exceeds it (this untrained token VLA's bin probabilities are near uniform, so move little)."""
    from eventsae.config import PARITY_TOLERANCE
    from eventsae.experiments.parity import max_difference, measure_parity, output_differences
    from eventsae.interventions import IdentityEdit, random_unit
    from eventsae.sae.model import BatchTopKSAE

    pol = tiny_policy(kind, seed=1)
    site = pol.sites()[0]
    d = pol.site_dim(site)
    sae = BatchTopKSAE(d, 4 * d, 8, metadata={"site": site})
    with torch.no_grad():
        sae.W_enc.copy_(torch.randn(d, 4 * d) / d ** 0.5)
        sae.W_dec.copy_(torch.randn(4 * d, d) / d ** 0.5)
    if kind == "token":
        a, p = pol.act_and_probabilities(obs4)
        np.testing.assert_array_equal(a, pol.act(obs4))
        assert p.shape == (4, pol.config.action_dim, pol.config.action_bins) and np.allclose(p.sum(-1), 1, atol=1e-5)
    base, hooked = measure_parity(pol, sae, site, [obs4, obs4], [0, 1, 2, 3])
    assert set(base) == ({"action", "action_probs"} if kind == "token" else {"chunk"})
    assert max_difference(output_differences(base, hooked)) <= PARITY_TOLERANCE

    class Nudged(IdentityEdit):
        def _edit(self, x):
            return super()._edit(x) + 0.2 * x.norm(dim=-1, keepdim=True) * random_unit(d, 0)

    base, lossy = measure_parity(pol, sae, site, [obs4, obs4], [0, 1, 2, 3], edit=Nudged(sae))
    assert max_difference(output_differences(base, lossy)) > PARITY_TOLERANCE
