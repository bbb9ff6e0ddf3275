"""Built-in VLA policies, the policy registry and the policy base class.

Two small VLAs trained by the project on scripted-expert demonstrations, one package each under
:mod:`eventsae.policies.builtin` (``configuration.py`` + ``modeling.py``; their training in
:mod:`eventsae.policies.builtin.train`), registered by kind with :func:`~eventsae.policies.base.register_policy`:

* ``token``: :class:`~eventsae.policies.builtin.token_vla.TokenVLA` (OpenVLA-like): image patch tokens +
  instruction tokens + a proprio token -> Llama decoder -> 4 action tokens (256 bins
  each), decoded autoregressively with a KV cache.
* ``flow``: :class:`~eventsae.policies.builtin.flow_vla.FlowVLA` (pi0.5-like): a Gemma prefix backbone
  over image, instruction and discretised state tokens, whose KV cache is read by a
  smaller Gemma action expert that denoises an action chunk by flow matching.

Importing this package registers both; another kind registers itself when its module is
imported, and :func:`load_policy` then loads its checkpoints by the kind in config.json.
"""

import eventsae.policies.builtin.flow_vla  # noqa: F401  registers the built-in kinds
import eventsae.policies.builtin.token_vla  # noqa: F401
from eventsae.policies.base import (
    Policy,
    PolicyConfig,
    PolicyError,
    build_policy,
    builtin_policy_names,
    load_policy,
    policy_class,
    policy_config,
    register_policy,
    registered_kinds,
)

__all__ = ["Policy", "PolicyConfig", "PolicyError", "build_policy", "builtin_policy_names", "load_policy",
           "policy_class", "policy_config", "register_policy", "registered_kinds"]
