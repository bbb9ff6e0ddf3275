"""What the experiment engine needs from an environment, a policy and an SAE.

The protocols themselves live in :mod:`eventsae.protocols` (re-exported here). The
engine never imports a concrete env or policy: it receives factories, so the built-in
Meta-World env and VLAs (``eventsae.envs.make_env``, ``eventsae.policies.load_policy``),
adapters, and the toy world of :mod:`eventsae.experiments.toy` all plug in the same way.
Factories must be picklable (module-level functions, classes or ``functools.partial`` of
them) so that the Ray executor can build one policy per worker.
"""

from __future__ import annotations

from eventsae.protocols import EnvFactory, EnvLike, ObservationLike, PolicyFactory, PolicyLike, SAEFactory

__all__ = ["ObservationLike", "EnvLike", "PolicyLike", "EnvFactory", "PolicyFactory", "SAEFactory"]
