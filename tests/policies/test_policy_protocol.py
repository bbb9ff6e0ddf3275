"""Every built-in policy, the adapters and the toy policy declare PolicyLike's members (``name``, ``action_dim``,
``action_horizon``) with their own values, and have exactly the optional capabilities they implement; the helpers
that read those members of objects which are not eventsae policies fall back as documented."""

from types import SimpleNamespace

import numpy as np
import pytest

from eventsae.policies.base import registered_kinds
from eventsae.protocols import (
    ActionProbabilities,
    ChunkSampler,
    DeclaredStreams,
    EvalProtocolCarrier,
    PolicyLike,
    SiteWidths,
    TokenLogits,
    policy_action_dim,
    policy_action_horizon,
    policy_name,
    supports,
)

from .conftest import make_obs, tiny_policy
from .test_lerobot_adapter import EXECUTE, adapter

CAPABILITIES = (ChunkSampler, TokenLogits, ActionProbabilities, EvalProtocolCarrier)


def capabilities(policy) -> set[str]:
    return {c.__name__ for c in CAPABILITIES if supports(policy, c)}


def check_members(policy, *, name: str, action_dim: int, action_horizon: int) -> None:
    assert isinstance(policy, PolicyLike)
    assert supports(policy, SiteWidths)
    assert (policy.name, policy.action_dim, policy.action_horizon) == (name, action_dim, action_horizon)
    assert type(policy.action_dim) is int and type(policy.action_horizon) is int
    # the helpers read the declared members first
    assert policy_name(policy) == name and policy_action_dim(policy) == action_dim
    assert policy_action_horizon(policy) == action_horizon


def test_every_registered_kind_is_a_built_in_under_test():
    import eventsae.policies.planted  # noqa: F401  (registers planted-flow)
    from eventsae.policies.base import policy_class

    # the package's own kinds (a test elsewhere registers one of its own, which this one need not cover)
    own = {k for k in registered_kinds() if policy_class(k).__module__.startswith("eventsae.")}
    assert own == {"token", "flow", "planted-flow"}


def test_token_vla_declares_a_one_step_policy_of_four_actions():
    pol = tiny_policy("token")
    check_members(pol, name="tiny-token", action_dim=4, action_horizon=1)
    assert pol.action_dim == pol.config.action_dim
    assert capabilities(pol) == {"TokenLogits", "ActionProbabilities"}
    pol.reset(2, seeds=[0, 1])
    assert pol.act(make_obs(2), slots=np.arange(2)).shape == (2, pol.action_dim)


@pytest.mark.parametrize("kind", ["flow", "planted-flow"])
def test_flow_vlas_declare_their_config_execute_steps_as_horizon(kind):
    over = {"flow": {"chunk_len": 6, "execute_steps": 3, "expert_d_model": 16, "expert_d_ff": 32, "expert_heads": 2}}
    if kind == "planted-flow":
        over["plant"] = {"layer": 1}
    pol = tiny_policy(kind, **over)
    assert pol.config.flow.execute_steps == 3  # not the default, so the horizon is read from this config
    check_members(pol, name=f"tiny-{kind}", action_dim=4, action_horizon=pol.config.flow.execute_steps)
    assert capabilities(pol) == {"ChunkSampler"}
    if kind == "flow":  # a planted policy samples once calibrated (tests/policies/test_planted.py)
        pol.reset(2, seeds=[0, 1])
        assert pol.sample_chunks(make_obs(2), np.arange(2)).shape == (2, 6, pol.action_dim)


def test_an_unnamed_built_in_declares_an_empty_name_and_callers_label_it():
    pol = tiny_policy("token", name="")
    assert pol.name == ""
    assert policy_name(pol) == "TokenVLA" and policy_name(pol, "token-spec") == "token-spec"


def test_toy_policy_declares_the_toy_env_width():
    from eventsae.experiments.toy import ToyEnv, make_toy_policy

    pol = make_toy_policy()
    check_members(pol, name="toy", action_dim=ToyEnv.action_dim, action_horizon=1)
    assert capabilities(pol) == set()
    pol.reset(2)
    assert pol.act(make_obs(2)).shape == (2, pol.action_dim)


@pytest.mark.parametrize("model_dim", [4, 7])
def test_openvla_declares_the_width_of_its_meta_world_actions(tmp_path, model_dim):
    from eventsae.policies.openvla import write_tiny_openvla
    from eventsae.policies.resolve import open_policy

    folder = write_tiny_openvla(tmp_path / f"tiny-openvla-{model_dim}", action_dim=model_dim, seed=3)
    pol = open_policy(f"openvla:{folder}")
    check_members(pol, name=folder.name, action_dim=4, action_horizon=1)
    assert pol.action_dim == pol.eval_protocol("metaworld").action_dim
    assert capabilities(pol) == {"EvalProtocolCarrier"}
    assert pol.act(make_obs(2)).shape == (2, pol.action_dim)


def test_lerobot_adapter_declares_its_chunks_width_and_n_action_steps():
    pol, _ = adapter()
    check_members(pol, name="stand-in", action_dim=7, action_horizon=EXECUTE)
    assert capabilities(pol) == {"ChunkSampler", "EvalProtocolCarrier"}
    pol.reset(2, seeds=[0, 1])
    assert pol.sample_chunks(make_obs(2), np.arange(2)).shape[2] == pol.action_dim


def test_helpers_fall_back_for_objects_that_are_not_eventsae_policies():
    bare = SimpleNamespace()
    assert policy_name(bare) == "SimpleNamespace" and policy_name(bare, "spec") == "spec"
    assert policy_action_dim(bare) is None and policy_action_horizon(bare) == 1
    in_config = SimpleNamespace(config=SimpleNamespace(name="cfg-name", action_dim=6))
    assert policy_name(in_config) == "cfg-name" and policy_action_dim(in_config) == 6
    assert policy_action_dim(SimpleNamespace(action_dim=True, config=SimpleNamespace(action_dim=5))) == 5
    assert policy_action_horizon(SimpleNamespace(action_horizon=0)) == 1


def test_supports_sees_forwarded_methods_and_not_none_valued_ones():
    class Forwarding:
        def __init__(self, inner):
            self.inner = inner

        def __getattr__(self, name):
            return getattr(self.inner, name)

    def sample(obs, slots):
        return np.zeros((len(slots), 1, 4), np.float32)

    assert supports(Forwarding(SimpleNamespace(sample_chunks=sample)), ChunkSampler)
    assert not supports(SimpleNamespace(sample_chunks=None), ChunkSampler)
    assert not supports(SimpleNamespace(sample_chunks=3), ChunkSampler)
    assert not supports(SimpleNamespace(streams=None), DeclaredStreams)
    assert supports(SimpleNamespace(streams=("backbone",)), DeclaredStreams)
