"""Tiny random-initialised LeRobot SmolVLA checkpoints, built with LeRobot's classes (no hub downloads).

SmolVLA builds its VLM from ``vlm_model_name`` (``AutoConfig`` / ``AutoProcessor.from_pretrained``), so the tiny
model first writes a local SmolVLM folder: a 4-layer Llama text model, a 1-layer SigLIP vision tower, a word-level
tokenizer with SmolVLM's special tokens, and the SmolVLM processor. The SmolVLA checkpoint (``save_pretrained``:
config.json, model.safetensors, policy_preprocessor.json / policy_postprocessor.json with their normaliser stats)
names that folder, which must stay where it was written.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import torch

SPECIAL = {"fake_image_token": "<fake_token_around_image>", "global_image_token": "<global-img>",
           "image_token": "<image>", "end_of_utterance_token": "<end_of_utterance>"}


def write_tiny_smolvlm(folder: Path, words: list[str]) -> Path:
    """A local SmolVLM folder (config + processor + tokenizer) small enough for CPU tests."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import (
        PreTrainedTokenizerFast,
        SmolVLMConfig,
        SmolVLMImageProcessor,
        SmolVLMProcessor,
        SmolVLMVideoProcessor,
    )

    vocab = {w: i for i, w in enumerate(["<unk>", "<pad>", *SPECIAL.values(), *sorted(set(words))])}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=tok, unk_token="<unk>", pad_token="<pad>",
                                        extra_special_tokens=dict(SPECIAL))
    images = SmolVLMImageProcessor(do_resize=False, do_image_splitting=False, size={"longest_edge": 32},
                                   max_image_size={"longest_edge": 32})
    SmolVLMProcessor(image_processor=images, tokenizer=tokenizer, video_processor=SmolVLMVideoProcessor(),
                     image_seq_len=4).save_pretrained(str(folder))
    SmolVLMConfig(text_config=dict(model_type="llama", vocab_size=len(vocab), hidden_size=32, intermediate_size=64,
                                   num_hidden_layers=4, num_attention_heads=4, num_key_value_heads=2, head_dim=8,
                                   max_position_embeddings=256),
                  vision_config=dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                                     patch_size=8, image_size=32),
                  scale_factor=2, image_token_id=vocab["<image>"]).save_pretrained(str(folder))
    return folder


def write_tiny_smolvla(folder: str | Path, *, action_dim: int = 4, state_dim: int = 4, image_size: int = 64,
                       seed: int = 0, camera_keys: Sequence[str] = ("observation.image",),
                       prefix_length: int = -1) -> Path:
    """A tiny SmolVLA checkpoint folder (and its SmolVLM folder beside it, ``<folder>-vlm``); returns the folder.

    ``camera_keys``: its visual inputs (:data:`LIBERO_LAYOUT` gives LeRobot's LIBERO cameras, 7-d actions and the
    8-d state). ``prefix_length`` > 0: SmolVLA pads a shorter prefix to that many positions."""
    from lerobot.configs.types import FeatureType, PolicyFeature  # pyright: ignore[reportMissingImports]
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig  # pyright: ignore[reportMissingImports]
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy  # pyright: ignore[reportMissingImports]
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors  # pyright: ignore[reportMissingImports]

    from eventsae.envs.suites import all_instructions

    folder = Path(folder)
    words = sorted({w for texts in all_instructions().values() for t in texts for w in re.findall(r"\w+|[^\w\s]+", t)})
    vlm = write_tiny_smolvlm(folder.with_name(folder.name + "-vlm"), words)
    cfg = SmolVLAConfig(
        vlm_model_name=str(vlm), load_vlm_weights=False, num_vlm_layers=4, num_expert_layers=-1,
        self_attn_every_n_layers=2, expert_width_multiplier=0.5, chunk_size=4, n_action_steps=2, num_steps=3,
        resize_imgs_with_padding=(32, 32), max_state_dim=8, max_action_dim=8, tokenizer_max_length=24, device="cpu",
        prefix_length=prefix_length,
        input_features={**{k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size))
                           for k in camera_keys},
                        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))})
    torch.manual_seed(seed)
    policy = SmolVLAPolicy(cfg)
    with torch.no_grad():  # unit-gain weights: the default small init leaves a random model nearly blind to its inputs
        for mod in policy.modules():
            if isinstance(mod, torch.nn.Linear):
                mod.weight.normal_(0.0, mod.in_features ** -0.5)
    stats = {"observation.state": {"mean": torch.zeros(state_dim), "std": torch.ones(state_dim)},
             "action": {"mean": torch.zeros(action_dim), "std": torch.full((action_dim,), 0.5)}}
    pre, post = make_smolvla_pre_post_processors(cfg, dataset_stats=stats)
    policy.save_pretrained(str(folder))
    pre.save_pretrained(str(folder))
    post.save_pretrained(str(folder))
    return folder


LIBERO_LAYOUT = {"action_dim": 7, "state_dim": 8,
                 "camera_keys": ("observation.images.image", "observation.images.image2")}
"""The features of a LeRobot LIBERO fine-tune (``eventsae.policies.lerobot.protocol``): 7-d actions, the 8-d state,
the agent view and the wrist view."""

__all__ = ["LIBERO_LAYOUT", "write_tiny_smolvla", "write_tiny_smolvlm"]
