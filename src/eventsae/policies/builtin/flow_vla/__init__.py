"""The pi0.5-like flow-matching VLA (registered as kind ``flow``)."""

from eventsae.policies.builtin.flow_vla.configuration import FlowConfig, FlowVLAConfig
from eventsae.policies.builtin.flow_vla.modeling import FlowVLA, PaliGemmaWithExpert, time_features, value_features

__all__ = ["FlowVLA", "FlowVLAConfig", "FlowConfig", "PaliGemmaWithExpert", "time_features", "value_features"]
