"""OpenVLA (Hugging Face ``OpenVLAForActionPrediction`` checkpoints) as an eventsae policy: ``--policy openvla:<folder>``.

* :mod:`~eventsae.policies.openvla.model`: the checkpoint's module tree (ViT towers with timm's names, the
  projector, a transformers ``LlamaForCausalLM``);
* :mod:`~eventsae.policies.openvla.checkpoint`: reading and writing checkpoint folders;
* :mod:`~eventsae.policies.openvla.adapter`: :class:`OpenVLAPolicy` (sites ``backbone.blocks.<L>.hook_resid_post``
  / ``hook_mlp_out`` on ``language_model.model.layers.<L>``), acting as ``predict_action`` does;
* :mod:`~eventsae.policies.openvla.tiny`: tiny random checkpoints in the same layout.
"""

from eventsae.policies.openvla.adapter import OpenVLAPolicy, load_openvla
from eventsae.policies.openvla.tiny import write_tiny_openvla


def load(target: str) -> OpenVLAPolicy:
    """``--policy openvla:<target>``: the checkpoint folder ``target``."""
    return load_openvla(target)


__all__ = ["OpenVLAPolicy", "load", "load_openvla", "write_tiny_openvla"]
