"""Built-in VLA policies and the policy interface.

Two small VLAs trained by the project on scripted-expert demonstrations:

* :class:`~eventsae.policies.token_vla.TokenVLA` (OpenVLA-like): image patch tokens +
  instruction tokens + a proprio token -> Llama decoder -> 4 action tokens (256 bins
  each), decoded autoregressively with a KV cache.
* :class:`~eventsae.policies.flow_vla.FlowVLA` (pi0.5-like): a Gemma prefix backbone
  over image, instruction and discretised state tokens, whose KV cache is read by a
  smaller Gemma action expert that denoises an action chunk by flow matching.
"""

from eventsae.policies.base import Policy, load_policy, builtin_policy_names

__all__ = ["Policy", "load_policy", "builtin_policy_names"]
