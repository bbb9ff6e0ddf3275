"""The OpenVLA-like token VLA (registered as kind ``token``)."""

from eventsae.policies.builtin.token_vla.configuration import TokenVLAConfig
from eventsae.policies.builtin.token_vla.modeling import TokenVLA, soft_bin_targets

__all__ = ["TokenVLA", "TokenVLAConfig", "soft_bin_targets"]
