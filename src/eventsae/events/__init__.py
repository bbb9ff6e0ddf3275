"""Behavioural events: keyframe bundles, task-local event clusters and their labels.

Stages (commands): ``keyframes`` (eventsae.events.keyframes), ``events`` (events.stage),
``annotate`` (events.labels). Parts: bundles (strips, clips, metadata), encoders
(pluggable visual encoders), clustering (descriptors, clusters), summary (tab:event-stats,
fig:cluster-space), vlm (OpenAI-compatible labelling client), online_phase (the labeller's phases, causally,
step by step over an env batch).
"""

from eventsae.events.clustering import ClusterConfig, DescriptorConfig, cluster_events, descriptors
from eventsae.events.encoders import VisualEncoder, available_encoders, make_encoder, register_encoder

__all__ = [
    "ClusterConfig", "DescriptorConfig", "VisualEncoder", "available_encoders", "cluster_events", "descriptors",
    "make_encoder", "register_encoder",
]
