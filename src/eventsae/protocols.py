"""The plug-in interfaces: what eventsae's stages call on an environment, a policy and an SAE.

Every stage codes against these protocols, never against a concrete simulator or VLA:

* :class:`EnvLike` is what the trial engine (:mod:`eventsae.experiments`) calls,
  :class:`RolloutEnv` adds what closed-loop rollouts and recording call
  (:mod:`eventsae.rollout_loop`, :mod:`eventsae.recording`, :mod:`eventsae.policies.evaluate`),
  :class:`BatchEnv` is the whole surface of the built-in Meta-World env (expert
  demonstrations and state restores included).
* :class:`HookedPolicy` is what :func:`eventsae.sites.capture` / :func:`~eventsae.sites.patch`
  call; :class:`PolicyLike` adds acting (``reset``, ``act``), ``site_dim`` and the declared
  ``name``, ``action_dim`` and ``action_horizon``. A policy's optional capabilities are small
  protocols of their own (:class:`ChunkSampler`, :class:`TokenLogits`,
  :class:`ActionProbabilities`, :class:`EvalProtocolCarrier`, :class:`SiteWidths`,
  :class:`DeclaredStreams`), asked with
  :func:`supports`. :class:`eventsae.policies.base.Policy` is the registered base class of the
  built-ins.
* :class:`SAELike` is what codes and interventions call on a sparse autoencoder.

Stages receive environments through an :data:`EnvFactory` ``(task, n) -> env`` (default:
the Meta-World one, ``eventsae.envs.make_env``), so another simulator plugs in without
touching the pipeline.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable, Protocol, Sequence, TypeVar, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    import torch
    from typing_extensions import TypeIs

    from eventsae.envs.libero_protocol import EvalProtocol
    from eventsae.sites import ForwardInfo


class ObservationLike(Protocol):
    """One batched observation (B rows); a dataclass, since rows are taken with ``dataclasses.fields``."""

    image: np.ndarray  # uint8 [B, H, W, 3], upright
    ee_pos: np.ndarray  # float [B, 3]
    gripper: np.ndarray  # float [B], 1 = fully open
    obj_pos: np.ndarray  # float [B, 3]
    goal_pos: np.ndarray  # float [B, 3]
    success: np.ndarray  # bool [B], latched
    step: int  # env step index t (0 after reset)
    instruction: list[str]  # [B]


@runtime_checkable
class EnvLike(Protocol):
    """A batch of ``n`` environments of one task stepped together: what the trial engine calls."""

    task: str
    n: int
    max_steps: int

    def reset(self, variations: Sequence[int], seeds: Sequence[int]) -> ObservationLike:
        """Start one episode per env: env i gets ``variations[i]`` and ``seeds[i]``."""
        ...

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> ObservationLike:
        """Apply actions float [B, action_dim] in [-1, 1]; returns the observation at t + 1.

        ``active`` bool [B]: simulate only these envs (the others hold still). An env may
        omit the argument; callers check the signature and then step every env."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class RolloutEnv(EnvLike, Protocol):
    """What closed-loop rollouts, recording and policy evaluation call on top of :class:`EnvLike`."""

    action_dim: int
    image_size: int  # rendered frames are uint8 [image_size, image_size, 3]
    state_dim: int

    def get_states(self) -> np.ndarray:
        """float64 [B, state_dim]: full simulator state of every env at the current step."""
        ...


@runtime_checkable
class BatchEnv(RolloutEnv, Protocol):
    """The built-in env's whole interface (expert demonstrations and state restores)."""

    def observe(self) -> ObservationLike:
        """The observation at the current step (after reset, step or set_state)."""
        ...

    def set_state(self, i: int, state: np.ndarray) -> None:
        """Restore env i to a state from :meth:`get_states` so the rollout restarts from it."""
        ...

    def expert_actions(self) -> np.ndarray:
        """float32 [B, action_dim]: the scripted expert's action for the current state."""
        ...


@runtime_checkable
class HookedPolicy(Protocol):
    """What capture and patch call on a policy (:mod:`eventsae.sites`).

    A policy may also declare ``streams: tuple[str, ...]`` (:class:`DeclaredStreams`); site
    names are checked against it (without it, against the streams its ``sites()`` use).
    """

    def sites(self) -> list[str]:
        """Every hook site name, ``<stream>.blocks.<L>.<hook>``."""
        ...

    def site_module_path(self, site: str) -> str:
        """Dotted path of the module a site hooks, relative to :meth:`root_module`."""
        ...

    def root_module(self) -> torch.nn.Module: ...

    def forward_info(self, stream: str) -> ForwardInfo:
        """What the running forward pass of ``stream`` computes (published before it runs)."""
        ...


@runtime_checkable
class PolicyLike(HookedPolicy, Protocol):
    """A batched, hookable policy: what rollouts, recording, serving and the trial engine call.

    ``reset(n, seeds=...)``: start n episodes; a policy that samples (flow matching) seeds
    per-episode generators from ``seeds`` so that a trial does not depend on the batch it
    runs in. ``act(obs, slots=...)``: actions for the B rows of ``obs``; ``slots`` int [B]
    says which env slot each row is (default 0..B-1), so per-episode state survives batches
    whose rows change. The engine falls back to ``reset(n)`` / ``act(obs)`` for a policy
    whose methods lack those arguments.

    Declared members (an attribute or a property):

    * ``name``: the policy's name (a built-in's config ``name``; an adapter's checkpoint
      name); ``""`` for an unnamed policy, which callers then label themselves.
    * ``action_dim``: the width of the actions the policy produces (``act``'s in its default
      world, Meta-World; ``sample_chunks``'s where it samples chunks).
    * ``action_horizon``: how many actions of one chunk the policy executes open-loop
      (a flow VLA's ``execute_steps``, LeRobot's ``n_action_steps``); 1 for a one-step policy.

    Optional capabilities are not members of this protocol: each is a small protocol of its
    own (:class:`ChunkSampler`, :class:`TokenLogits`, :class:`ActionProbabilities`,
    :class:`EvalProtocolCarrier`, :class:`DeclaredStreams`), and callers ask :func:`supports` whether a policy has one
    rather than probing for attributes. :func:`supports` looks the methods up by attribute
    access, so a wrapper that forwards attributes (``__getattr__``) has its inner policy's.
    Objects that are not eventsae policies (a third-party policy that states only some of the
    members, or carries them in a ``config``) are read through :func:`policy_name`,
    :func:`policy_action_dim` and :func:`policy_action_horizon`.
    """

    @property
    def name(self) -> str: ...

    @property
    def action_dim(self) -> int: ...

    @property
    def action_horizon(self) -> int: ...

    def site_dim(self, site: str) -> int:
        """Width d of a site's hidden states (B, S, d)."""
        ...

    def reset(self, n: int, seeds: Sequence[int] | None = None) -> None: ...

    def act(self, obs: ObservationLike, slots: np.ndarray | None = None) -> np.ndarray:
        """float32 [B, action_dim] in [-1, 1]."""
        ...


# --- optional capabilities of a policy (asked with `supports`) ---

class DeclaredStreams(Protocol):
    """A hooked policy that declares its hookable streams (every built-in and adapter does)."""

    streams: tuple[str, ...]


class SiteWidths(Protocol):
    """A hooked policy that reports its sites' widths (every :class:`PolicyLike` does)."""

    def site_dim(self, site: str) -> int: ...


class ChunkSampler(Protocol):
    """A policy that samples whole action chunks (flow VLAs, LeRobot's policies)."""

    def sample_chunks(self, obs: ObservationLike, slots: np.ndarray) -> np.ndarray:
        """float32 [B, H, action_dim]: one chunk per row, from the per-episode generators of ``slots``."""
        ...


class TokenLogits(Protocol):
    """A policy that decodes action tokens and exposes their logits (the token VLA)."""

    def decode_logits(self, obs: ObservationLike, slots: np.ndarray | None = None,
                      forced_bins: torch.Tensor | None = None) -> Any: ...


class ActionProbabilities(Protocol):
    """A policy that returns its actions with the bin probabilities that chose them (the token VLA)."""

    def act_and_probabilities(self, obs: ObservationLike, slots: np.ndarray | None = None
                              ) -> tuple[np.ndarray, np.ndarray]:
        """(actions float32 [B, action_dim], probabilities [B, action_dim, bins])."""
        ...


class EvalProtocolCarrier(Protocol):
    """A policy whose adapter carries the evaluation protocol of a world (the real-VLA adapters)."""

    def eval_protocol(self, world: str) -> EvalProtocol: ...


Capability = TypeVar("Capability")


def supports(policy: object, capability: type[Capability]) -> TypeIs[Capability]:
    """Whether ``policy`` has every member of ``capability`` (one of the capability protocols above).

    Members are looked up by attribute access (a wrapper forwarding ``__getattr__`` to a policy has that policy's);
    a method set to None or to another non-callable does not count, nor does a data member set to None."""
    methods = [n for n, v in vars(capability).items() if callable(v) and not n.startswith("_")]
    data = list(vars(capability).get("__annotations__", {}))
    return (all(callable(getattr(policy, n, None)) for n in methods)
            and all(getattr(policy, n, None) is not None for n in data))


# --- the declared members of objects that may not declare them ---

def config_field(policy: object, field: str, default: Any = None) -> Any:
    """A field of a policy's ``config`` (the built-ins' :class:`~eventsae.policies.base.PolicyConfig`, a third-party
    object's own), else ``default`` (a policy without a config, or a config without the field)."""
    return getattr(getattr(policy, "config", None), field, default)


def _declared(policy: object, member: str, valid: Callable[[Any], bool]) -> Any:
    """``policy.<member>`` where it is valid, else ``policy.config.<member>`` where that is (a third-party object that
    carries it in a config, as the built-ins' configs do), else None."""
    for value in (getattr(policy, member, None), config_field(policy, member)):
        if valid(value):
            return value
    return None


def _is_width(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def policy_name(policy: object, fallback: str | None = None) -> str:
    """A policy's declared ``name``; for an unnamed one (or an object that declares none), ``fallback``, else the
    name of its class."""
    name = _declared(policy, "name", lambda v: isinstance(v, str) and v != "")
    return str(name) if name is not None else fallback if fallback is not None else type(policy).__name__


def policy_action_dim(policy: object) -> int | None:
    """A policy's declared ``action_dim`` (an int, not a bool), else its config's, else None."""
    value = _declared(policy, "action_dim", _is_width)
    return None if value is None else int(value)


def policy_action_horizon(policy: object) -> int:
    """A policy's declared ``action_horizon`` where it is a positive int, else 1 (a one-step policy)."""
    value = _declared(policy, "action_horizon", lambda v: _is_width(v) and v > 0)
    return 1 if value is None else int(value)


class SAELike(Protocol):
    """What codes and interventions call on an SAE (see :mod:`eventsae.sae`)."""

    d_in: int
    d_sae: int
    W_dec: torch.Tensor  # [d_sae, d_in]
    metadata: dict

    def encode(self, x: torch.Tensor) -> torch.Tensor: ...  # [..., d_in] -> [..., d_sae]

    def decode(self, z: torch.Tensor) -> torch.Tensor: ...  # [..., d_sae] -> [..., d_in]


EnvFactory = Callable[[str, int], EnvLike]
"""``(task, n) -> env``; stages that record or evaluate need a :class:`RolloutEnv` from it."""
RolloutEnvFactory = Callable[[str, int], RolloutEnv]
"""``(task, n) -> env`` for the stages that record or evaluate (also an :data:`EnvFactory`)."""
PolicyFactory = Callable[[], PolicyLike]
SAEFactory = Callable[[str], SAELike]  # site -> SAE

__all__ = ["ObservationLike", "EnvLike", "RolloutEnv", "BatchEnv", "HookedPolicy", "PolicyLike", "SAELike",
           "DeclaredStreams", "SiteWidths", "ChunkSampler", "TokenLogits", "ActionProbabilities", "EvalProtocolCarrier", "supports",
           "config_field", "policy_name", "policy_action_dim", "policy_action_horizon",
           "EnvFactory", "RolloutEnvFactory", "PolicyFactory", "SAEFactory"]
