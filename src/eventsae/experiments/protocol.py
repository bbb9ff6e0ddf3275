"""What the experiment engine needs from an environment, a policy and an SAE.

The engine never imports a concrete env or policy: it receives factories, so the
built-in Meta-World env and VLAs (``eventsae.envs.make_env``,
``eventsae.policies.load_policy``), adapters, and the toy world of
:mod:`eventsae.experiments.toy` all plug in the same way. Factories must be picklable
(module-level functions, classes or ``functools.partial`` of them) so that the Ray
executor can build one policy per worker.
"""

from __future__ import annotations

from typing import Callable, Protocol, Sequence, runtime_checkable

import numpy as np
import torch

from eventsae.sites import ForwardInfo


class ObservationLike(Protocol):
    ee_pos: np.ndarray  # [B, 3]
    obj_pos: np.ndarray  # [B, 3]
    goal_pos: np.ndarray  # [B, 3]
    success: np.ndarray  # bool [B], latched
    step: int


@runtime_checkable
class EnvLike(Protocol):
    """A batch of ``n`` environments of one task stepped together (eventsae.envs.base.BatchEnv)."""

    task: str
    n: int
    max_steps: int

    def reset(self, variations: Sequence[int], seeds: Sequence[int]) -> ObservationLike: ...

    def step(self, actions: np.ndarray) -> ObservationLike: ...


@runtime_checkable
class PolicyLike(Protocol):
    """A batched, hookable policy (the HookedPolicy protocol of eventsae.sites plus acting).

    ``reset(n, seeds=None)``: start n episodes; a policy that samples (flow matching)
    should seed per-episode generators from ``seeds`` so that a trial does not depend on
    the batch it runs in. ``site_dim(site)`` (optional) lets the engine check an SAE's
    width before any rollout.
    """

    def sites(self) -> list[str]: ...

    def site_module_path(self, site: str) -> str: ...

    def root_module(self) -> torch.nn.Module: ...

    def forward_info(self, stream: str) -> ForwardInfo: ...

    def reset(self, n: int) -> None: ...

    def act(self, obs: ObservationLike) -> np.ndarray: ...


EnvFactory = Callable[[str, int], EnvLike]
PolicyFactory = Callable[[], PolicyLike]
SAEFactory = Callable[[str], object]  # site -> SAE (eventsae.ranking.codes.SAELike)

__all__ = ["ObservationLike", "EnvLike", "PolicyLike", "EnvFactory", "PolicyFactory", "SAEFactory"]
