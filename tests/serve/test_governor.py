"""The governor's bounds on edits and actions, on their own."""

import numpy as np
import pytest
import torch

from eventsae.serve.config import DEFAULT_RHO_MAX, GovernorConfig, ServeConfig
from eventsae.serve.governor import ActionGovernor, EditGovernor
from eventsae.sites import ForwardInfo


def info(B: int, S: int) -> ForwardInfo:
    return ForwardInfo("backbone", 0, 0, np.array(["text"] * S), np.full(S, -1), np.arange(B))


def add(v: torch.Tensor):
    """An intervention adding ``v`` [d] to every token (decoder steering)."""
    return lambda h, _info: h + v


def test_default_bound_is_well_below_the_measured_destructive_rho(tmp_path):
    assert DEFAULT_RHO_MAX == 0.5 < 1.54
    cfg = ServeConfig(run=tmp_path)
    assert cfg.governor.rho_max == DEFAULT_RHO_MAX and cfg.governor.edit_bound == "refuse"
    assert cfg.host == "127.0.0.1"


def test_refuse_leaves_the_row_over_the_bound_unedited_and_edits_the_other():
    h = torch.zeros(2, 3, 4)
    h[0] = torch.tensor([1.0, 0, 0, 0])  # ||x|| = 1: an update of 0.8 is rho 0.8
    h[1] = torch.tensor([4.0, 0, 0, 0])  # ||x|| = 4: rho 0.2
    gov = EditGovernor(add(torch.tensor([0, 0.8, 0, 0])), rho_max=0.5, mode="refuse")
    out = gov(h, info(2, 3))
    assert torch.equal(out[0], h[0])
    torch.testing.assert_close(out[1], h[1] + torch.tensor([0, 0.8, 0, 0]))
    assert gov.report(0).refused and gov.report(0).max_rho == pytest.approx(0.8)
    assert not gov.report(1).refused and gov.report(1).max_rho == pytest.approx(0.2)


def test_clip_scales_each_token_update_to_rho_max():
    h = torch.randn(3, 5, 8) * 2
    v = torch.randn(8) * 3
    gov = EditGovernor(add(v), rho_max=0.5, mode="clip")
    out = gov(h, info(3, 5))
    rho = (out - h).norm(dim=-1) / h.norm(dim=-1)
    raw = v.norm() / h.norm(dim=-1)
    torch.testing.assert_close(rho, torch.minimum(raw, torch.tensor(0.5)), rtol=1e-4, atol=1e-5)
    assert sum(gov.report(i).clipped_tokens for i in range(3)) == int((raw > 0.5).sum())
    assert not any(gov.report(i).refused for i in range(3))


def test_nonfinite_activations_pass_unedited_and_are_flagged():
    h = torch.ones(2, 2, 4)
    h[1, 0, 2] = float("nan")
    gov = EditGovernor(add(torch.full((4,), 0.1)), rho_max=0.5)
    out = gov(h, info(2, 2))
    assert torch.equal(out[1].isnan(), h[1].isnan()) and torch.equal(torch.nan_to_num(out[1]), torch.nan_to_num(h[1]))
    assert gov.report(1).nonfinite and not gov.report(0).nonfinite
    torch.testing.assert_close(out[0], h[0] + 0.1)
    inf_edit = EditGovernor(add(torch.tensor([float("inf"), 0, 0, 0])), rho_max=0.5)
    assert torch.equal(inf_edit(torch.ones(1, 2, 4), info(1, 2)), torch.ones(1, 2, 4))
    assert inf_edit.report(0).nonfinite


def test_action_limits_and_per_step_changes():
    gov = ActionGovernor(GovernorConfig(action_low=[-1, -1, -0.5, -1], action_high=1.0, max_delta=0.25), 4)
    chunk = np.array([[0.0, 2.0, -0.9, 0.0], [1.0, 0.0, 0.0, 0.0]], np.float32)
    out, rep = gov.apply(chunk, previous=np.zeros(4))
    # step 0 from the previous action 0: limits to [-1,1] / [-0.5,1], then changes of at most 0.25
    np.testing.assert_allclose(out[0], [0.0, 0.25, -0.25, 0.0])
    np.testing.assert_allclose(out[1], [0.25, 0.0, 0.0, 0.0])
    assert rep.limited == 2 and rep.rate_limited == 3
    inside = np.array([[0.1, 0.2, 0.0, -0.1]], np.float32)
    free, rep0 = gov.apply(inside, previous=None)
    np.testing.assert_array_equal(free, inside)
    assert rep0.limited == rep0.rate_limited == 0
    with pytest.raises(ValueError, match="3 values for 4"):
        ActionGovernor(GovernorConfig(max_delta=[0.1, 0.1, 0.1]), 4)
    with pytest.raises(ValueError, match="below its high"):
        ActionGovernor(GovernorConfig(action_low=1.0, action_high=0.5), 4)


def test_the_served_action_width_is_the_policy_s_own_where_it_states_one():
    """A LeRobot policy states its width (7 on LIBERO) on the adapter, not on its LeRobot config: the governor and the
    log must be that wide, or its chunks would be refused or cut to Meta-World's 4."""
    from types import SimpleNamespace

    from eventsae.serve.protocol import observation_spec

    assert observation_spec(SimpleNamespace(action_dim=7, config=SimpleNamespace(image_size=224))).action_dim == 7
    assert observation_spec(SimpleNamespace(config=SimpleNamespace(action_dim=6))).action_dim == 6
    assert observation_spec(SimpleNamespace(config=None)).action_dim == 4
    assert observation_spec(SimpleNamespace(action_dim=True, config=None)).action_dim == 4  # not a width
