"""The plug-in interfaces: what eventsae's stages call on an environment, a policy and an SAE.

Every stage codes against these protocols, never against a concrete simulator or VLA:

* :class:`EnvLike` is what the trial engine (:mod:`eventsae.experiments`) calls,
  :class:`RolloutEnv` adds what closed-loop rollouts and recording call
  (:mod:`eventsae.rollout_loop`, :mod:`eventsae.recording`, :mod:`eventsae.policies.evaluate`),
  :class:`BatchEnv` is the whole surface of the built-in Meta-World env (expert
  demonstrations and state restores included).
* :class:`HookedPolicy` is what :func:`eventsae.sites.capture` / :func:`~eventsae.sites.patch`
  call; :class:`PolicyLike` adds acting (``reset``, ``act``) and ``site_dim``.
  :class:`eventsae.policies.base.Policy` is the registered base class of the built-ins.
* :class:`SAELike` is what codes and interventions call on a sparse autoencoder.

Stages receive environments through an :data:`EnvFactory` ``(task, n) -> env`` (default:
the Meta-World one, ``eventsae.envs.make_env``), so another simulator plugs in without
touching the pipeline.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Protocol, Sequence, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    import torch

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

    A policy may also declare ``streams: tuple[str, ...]``; site names are checked against
    it (without it, against the streams its ``sites()`` use).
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
    """A batched, hookable policy: what rollouts, recording and the trial engine call.

    ``reset(n, seeds=...)``: start n episodes; a policy that samples (flow matching) seeds
    per-episode generators from ``seeds`` so that a trial does not depend on the batch it
    runs in. ``act(obs, slots=...)``: actions for the B rows of ``obs``; ``slots`` int [B]
    says which env slot each row is (default 0..B-1), so per-episode state survives batches
    whose rows change. The engine falls back to ``reset(n)`` / ``act(obs)`` for a policy
    whose methods lack those arguments.
    """

    def site_dim(self, site: str) -> int:
        """Width d of a site's hidden states (B, S, d)."""
        ...

    def reset(self, n: int, seeds: Sequence[int] | None = None) -> None: ...

    def act(self, obs: ObservationLike, slots: np.ndarray | None = None) -> np.ndarray:
        """float32 [B, action_dim] in [-1, 1]."""
        ...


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
           "EnvFactory", "RolloutEnvFactory", "PolicyFactory", "SAEFactory"]
