import math

import numpy as np
import pytest
import torch

from eventsae.experiments.toy import FEATURE_PLUS_X, TOY_D, ToyEnv, ToyPolicy, ToySAE, signed_basis, toy_sae
from eventsae.interventions import (
    DecoderSteering,
    InterventionError,
    LatentEdit,
    Reconstruction,
    RedirectedEdit,
    joint_dropout,
    random_unit,
    sample_active_features,
    validate_for_policy,
)
from eventsae.sites import ForwardInfo, patch

SITE = "backbone.blocks.0.hook_resid_post"


def _info(b, kinds=("state", "text", "action"), slots=None):
    return ForwardInfo(stream="backbone", step=0, call=0, token_kinds=np.array(kinds), action_offsets=np.full(len(kinds), -1),
                       batch_slots=np.arange(b) if slots is None else np.asarray(slots))


def _general_sae(d=6, m=10, seed=0):
    g = torch.Generator().manual_seed(seed)
    W = torch.randn(m, d, generator=g)
    W = W / W.norm(dim=1, keepdim=True)
    return ToySAE(W, b_dec=torch.randn(d, generator=g) * 0.1, threshold=0.05, site=SITE)


def test_reconstruction_with_exact_dictionary():
    sae = ToySAE(signed_basis(4), threshold=0.0)
    x = torch.tensor([[[0.5, -1.0, 2.0, 0.0]]])
    out = Reconstruction(sae)(x, _info(1, ("action",)))
    torch.testing.assert_close(out, x)


def test_latent_edit_equals_formula_with_bias_and_overcomplete_dictionary():
    sae = _general_sae()
    x = torch.randn(3, 4, 6, generator=torch.Generator().manual_seed(1))
    S, alpha = [1, 4, 7], 0.3
    z = sae.encode(x)
    zp = z.clone()
    zp[..., S] *= alpha
    want = x + sae.decode(zp) - sae.decode(z)
    got = LatentEdit(sae, S, alpha)(x, _info(3, ("action",) * 4))
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    # alpha = 0 on the +x feature of the signed basis removes exactly the positive part of dim 0
    sb = ToySAE(signed_basis(4), threshold=0.0)
    v = torch.tensor([[[0.7, 0.2, -0.1, 0.0], [-0.4, 0.0, 0.0, 0.3]]])
    out = LatentEdit(sb, [0], 0.0)(v, _info(1, ("action", "action")))
    torch.testing.assert_close(out, torch.tensor([[[0.0, 0.2, -0.1, 0.0], [-0.4, 0.0, 0.0, 0.3]]]))
    amp = LatentEdit(sb, [0], 2.0)(v, _info(1, ("action", "action")))
    assert amp[0, 0, 0].item() == pytest.approx(1.4)


def test_edit_applies_to_one_token_kind_only():
    sae = ToySAE(signed_basis(4), threshold=0.0)
    x = torch.ones(2, 3, 4)
    out = LatentEdit(sae, [0], 0.0, token_kind="action")(x, _info(2))
    assert torch.equal(out[:, :2], x[:, :2])  # state and text tokens untouched, bit for bit
    assert torch.equal(out[:, 2, 0], torch.zeros(2))
    assert torch.equal(out[:, 2, 1:], x[:, 2, 1:])
    # a kind absent from the forward pass leaves the tensor itself in place
    img = LatentEdit(sae, [0], 0.0, token_kind="image")
    assert img(x, _info(2)) is x


@pytest.mark.parametrize("short_circuit", [True, False])
def test_alpha_one_is_bit_identical_to_no_hook(short_circuit):
    """Actions of the toy policy over a rollout with alpha = 1 equal the no-hook actions bit for bit."""
    def rollout(hook):
        env, pol = ToyEnv("reach-right", 6), ToyPolicy()
        obs = env.reset([0] * 6, list(range(6)))
        pol.reset(6)
        acts = []
        for _ in range(12):
            if hook is None:
                a = pol.act(obs)
            else:
                with patch(pol, SITE, hook):
                    a = pol.act(obs)
            acts.append(a)
            obs = env.step(a)
        return np.stack(acts)

    base = rollout(None)
    edit = LatentEdit(toy_sae(SITE), [FEATURE_PLUS_X, 5, 9], 1.0, short_circuit_identity=short_circuit)
    same = rollout(edit)
    assert base.dtype == same.dtype and np.array_equal(base.view(np.uint32), same.view(np.uint32))
    # and the test can fail: alpha slightly off 1 changes the actions
    off = rollout(LatentEdit(toy_sae(SITE), [FEATURE_PLUS_X], 0.9))
    assert not np.array_equal(base, off)


def test_steering_diagnostics_per_slot():
    d = 4
    sae = ToySAE(signed_basis(d) * 2.0, threshold=0.0)  # decoder rows of norm 2
    x = torch.zeros(2, 1, d)
    x[0, 0] = torch.tensor([3.0, 4.0, 0, 0])  # ||x|| = 5, cos(x, +e0) = 0.6
    x[1, 0] = torch.tensor([0, 10.0, 0, 0])  # ||x|| = 10, cos = 0
    st = DecoderSteering(sae, 0, alpha=1.5)  # update 1.5 * (2, 0, 0, 0) = (3, 0, 0, 0)
    out = st(x, _info(2, ("action",), slots=[4, 7]))
    torch.testing.assert_close(out[0, 0], torch.tensor([6.0, 4.0, 0, 0]))
    diag = st.diagnostics.summary()
    assert set(diag) == {4, 7}
    assert diag[4]["mean_rho"] == pytest.approx(3 / 5)
    assert diag[7]["mean_rho"] == pytest.approx(3 / 10)
    assert diag[4]["mean_cos_before"] == pytest.approx(0.6)
    assert diag[4]["mean_cos_after"] == pytest.approx(6 / math.hypot(6, 4))
    assert diag[7]["mean_cos_after"] == pytest.approx(3 / math.hypot(3, 10))
    assert diag[4]["mean_norm_before"] == pytest.approx(5) and diag[4]["mean_norm_after"] == pytest.approx(math.hypot(6, 4))
    assert diag[4]["n_tokens"] == 1


def test_random_control_is_norm_matched_and_seeded():
    sae = _general_sae(d=32, m=40)
    alpha = -3.0
    ctl = DecoderSteering.random_control(sae, 5, alpha, seed=11)
    upd = ctl.alpha * ctl.direction
    assert float(upd.norm()) == pytest.approx(abs(alpha) * float(sae.W_dec[5].norm()), rel=1e-6)
    again = DecoderSteering.random_control(sae, 5, alpha, seed=11)
    other = DecoderSteering.random_control(sae, 5, alpha, seed=12)
    assert torch.equal(again.direction, ctl.direction) and not torch.equal(other.direction, ctl.direction)
    cos = float(ctl.direction @ sae.W_dec[5] / (ctl.direction.norm() * sae.W_dec[5].norm()))
    assert abs(cos) < 0.7


def _redirect_inputs(d=256, m=512, B=3, S=6):
    """A planted SAE, random tokens [B, S, d], and the features edited; tokens (0, 0) and (1, 3) point away from
    every edited feature, so that none of them fires there."""
    sae = _general_sae(d=d, m=m, seed=3)
    feats = [5, 17, 40]
    x = torch.randn(B, S, d, generator=torch.Generator().manual_seed(4))
    away = -3.0 * sae.W_dec[feats].sum(dim=0)
    x[0, 0], x[1, 3] = away, away + 0.01 * x[1, 3]
    return sae, feats, x


def test_redirected_edit_has_the_latent_edits_size_on_the_same_tokens_in_the_seeded_direction():
    sae, feats, x = _redirect_inputs()
    info = _info(3, ("action",) * 6, slots=[2, 5, 9])
    z = sae.encode(x)[..., feats]
    off = (z == 0).all(dim=-1)  # [B, S] tokens where no edited feature is active
    assert off[0, 0] and off[1, 3] and (~off).sum() > 10
    for alpha in (0.0, 0.4, 2.5):
        lat, red = LatentEdit(sae, feats, alpha), RedirectedEdit(sae, feats, alpha, seed=7)
        d_lat = lat(x, info) - x
        d_red = red(x, info) - x
        torch.testing.assert_close(d_red.norm(dim=-1), d_lat.norm(dim=-1), rtol=1e-4, atol=1e-6)
        assert torch.equal(d_red[off], torch.zeros_like(d_red[off]))  # inactive tokens are untouched, bit for bit
        r = random_unit(sae.d_in, 7)
        cos_r = (d_red[~off] @ r) / d_red[~off].norm(dim=-1)
        assert torch.all(cos_r > 1 - 1e-4)  # every token moves along the one seeded r
        cos_lat = (d_red[~off] * d_lat[~off]).sum(-1) / (d_red[~off].norm(dim=-1) * d_lat[~off].norm(dim=-1))
        assert float(cos_lat.abs().max()) < 0.3  # not the informed direction (|cos| ~ 1/sqrt(256) by chance)
        dl, dr = lat.diagnostics.summary(), red.diagnostics.summary()
        assert set(dl) == set(dr) == {2, 5, 9}
        for slot in dl:
            assert dr[slot]["mean_rel_update"] == pytest.approx(dl[slot]["mean_rel_update"], rel=1e-5)
            assert dr[slot]["mean_edited"] == dl[slot]["mean_edited"]
            assert dr[slot]["forward_reach"] == dl[slot]["forward_reach"] == 1.0
            assert dr[slot]["n_tokens"] == dl[slot]["n_tokens"] == 6
        for i, slot in enumerate((2, 5, 9)):  # edited rows: those where an edited feature is active
            assert dr[slot]["mean_edited"] == pytest.approx(1 - float(off[i].double().mean()))


def test_redirected_edit_seed_identity_and_token_kind():
    sae, feats, x = _redirect_inputs(d=64, m=128)
    a, b, c = (RedirectedEdit(sae, feats, 0.0, seed=s) for s in (1, 1, 2))
    assert torch.equal(a.direction, b.direction) and not torch.equal(a.direction, c.direction)
    assert float(a.direction.norm()) == pytest.approx(1.0)
    assert torch.equal(a(x, _info(3, ("action",) * 6)), b(x, _info(3, ("action",) * 6)))
    one = RedirectedEdit(sae, feats, 1.0, seed=1)
    assert one(x, _info(3, ("action",) * 6)) is x  # alpha = 1: the identity, the same tensor
    assert one.diagnostics.summary() == {}
    kinds = ("state", "text", "action", "action", "state", "action")
    out = RedirectedEdit(sae, feats, 0.0, seed=1, token_kind="action")(x, _info(3, kinds))
    keep = torch.tensor([k != "action" for k in kinds])
    assert torch.equal(out[:, keep], x[:, keep])
    want = RedirectedEdit(sae, feats, 0.0, seed=1)(x[:, ~keep], _info(3, ("action",) * 3))
    torch.testing.assert_close(out[:, ~keep], want)
    with pytest.raises(InterventionError, match="at least one feature"):
        RedirectedEdit(sae, [], 0.0, seed=0)
    with pytest.raises(InterventionError, match="out of range"):
        RedirectedEdit(sae, [128], 0.0, seed=0)


def test_joint_dropout_draws_active_features_per_seed():
    sae = ToySAE(signed_basis(8), threshold=0.0)
    active = np.zeros(16, bool)
    active[[0, 2, 3, 5, 8, 9, 12, 15]] = True
    a = joint_dropout(sae, active, 4, seed=0)
    b = joint_dropout(sae, active, 4, seed=1)
    assert set(a.features) <= set(np.flatnonzero(active)) and len(a.features) == 4
    assert a.features == joint_dropout(sae, active, 4, seed=0).features
    assert a.features != b.features
    assert a.alpha == 0.0
    x = torch.rand(1, 2, 8) + 0.1
    out = a(x, _info(1, ("action", "action")))
    z = sae.encode(out)
    assert torch.all(z[..., a.features] == 0)
    with pytest.raises(InterventionError, match="only 8 active"):
        sample_active_features(active, 9, 0)


def test_validation_errors():
    sae = toy_sae(SITE)
    pol = ToyPolicy()
    validate_for_policy(sae, pol, SITE)
    with pytest.raises(InterventionError, match="out of range"):
        LatentEdit(sae, [2 * TOY_D], 0.0)
    with pytest.raises(InterventionError, match="out of range"):
        DecoderSteering(sae, -1, 1.0)
    for bad in (float("nan"), float("inf"), "x"):
        with pytest.raises(InterventionError, match="alpha"):
            LatentEdit(sae, [0], bad)
    with pytest.raises(InterventionError, match="token_kind"):
        LatentEdit(sae, [0], 0.0, token_kind="pixels")
    with pytest.raises(InterventionError, match="trained at site"):
        validate_for_policy(toy_sae("backbone.blocks.1.hook_resid_post"), pol, SITE)
    with pytest.raises(InterventionError, match="d_in=8"):
        validate_for_policy(ToySAE(signed_basis(8), site=SITE), pol, SITE)
    with pytest.raises(InterventionError, match="no site"):
        validate_for_policy(sae, pol, "backbone.blocks.7.hook_resid_post")


@pytest.mark.parametrize("message, condition", [
    ({"features": [FEATURE_PLUS_X], "alpha": 0.0}, {"kind": "latent_edit", "features": (FEATURE_PLUS_X,), "alpha": 0.0}),
    ({"features": [FEATURE_PLUS_X]}, {"kind": "dropout", "features": (FEATURE_PLUS_X,), "seed": 5}),
    ({"features": [FEATURE_PLUS_X], "mode": "steer", "alpha": 0.7},
     {"kind": "steer", "features": (FEATURE_PLUS_X,), "alpha": 0.7}),
    ({"features": [FEATURE_PLUS_X], "alpha": 2.5, "token_kind": "action"},
     {"kind": "latent_edit", "features": (FEATURE_PLUS_X,), "alpha": 2.5, "token_kind": "action"}),
])
def test_a_server_message_and_an_engine_condition_build_the_same_hook(message, condition):
    """One spec, one builder: the server's ``set`` message and the engine's condition give the same edit of a
    hidden state [B, S, d] with the +x feature planted (zeroed, steered, scaled on the action tokens)."""
    from eventsae.experiments.engine.trials import Condition
    from eventsae.experiments.engine.worker import condition_hook
    from eventsae.serve.control import ControlState

    sae, pol = toy_sae(SITE), ToyPolicy()
    state = ControlState(pol, {SITE: sae})
    state.handle({"op": "set", "site": SITE, **message})
    served = state.snapshot()[1]
    cond = Condition(site=SITE, **condition)
    engine = condition_hook(cond, sae, pol)
    assert served is not None and engine is not None and type(served) is type(engine)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, TOY_D, generator=g) * 0.1
    x[..., 0] = 1.5  # the planted feature, active on every token
    info = _info(2, ("state", "text", "action"))
    got_served, got_engine = served(x.clone(), info), engine(x.clone(), info)
    assert torch.equal(got_served, got_engine)
    spec = cond.edit()
    assert spec is not None
    alpha = spec.alpha
    want = x.clone()
    if cond.kind == "steer":
        want = x + alpha * sae.W_dec[FEATURE_PLUS_X]
    else:
        tokens = slice(2, 3) if cond.token_kind == "action" else slice(None)
        want[:, tokens, 0] = alpha * 1.5
    torch.testing.assert_close(got_engine, want)


def test_an_invalid_spec_is_refused_naming_the_field():
    from pydantic import ValidationError

    from eventsae.interventions import InterventionSpec, build_intervention
    from eventsae.serve.control import ControlState
    from eventsae.serve.protocol import RequestError

    cases = [({"features": [0, 1], "mode": "steer"}, "features"), ({"features": [0], "alpha": math.nan}, "alpha"),
             ({"features": [0], "token_kind": "pixels"}, "token_kind"), ({"features": [True]}, "features.0"),
             ({"features": [0], "mode": "redirect"}, "seed"), ({"features": [0], "seed": 3}, "seed"),
             ({"features": [], "mode": "latent"}, "features"), ({"features": [0], "colour": 1}, "colour")]
    for bad, field in cases:
        with pytest.raises(ValidationError, match=field):
            InterventionSpec.model_validate({"site": SITE, **bad})
        # the server takes two of the modes and no seed: a redirect is refused for its mode
        served = "mode" if bad.get("mode") == "redirect" else field
        with pytest.raises(RequestError, match=f"bad control message: .*{served}"):
            ControlState(ToyPolicy(), {SITE: toy_sae(SITE)}).handle({"op": "set", "site": SITE, **bad})
    with pytest.raises(InterventionError, match="out of range"):
        build_intervention(InterventionSpec(site=SITE, features=[2 * TOY_D]), toy_sae(SITE))
    spec = InterventionSpec(site=SITE, features=[0, 2], mode="redirect", alpha=0.0, seed=3)
    assert isinstance(build_intervention(spec, toy_sae(SITE), ToyPolicy()), RedirectedEdit)
