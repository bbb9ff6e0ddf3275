"""A tiny random-initialised OpenVLA checkpoint folder, in the released layout (for tests and dry runs).

Same config.json fields, tensor names, shard index and tokenizer files as a real ``OpenVLAForActionPrediction``
folder, with small sizes: two towers (DINOv2-like with class + register tokens and LayerScale, SigLIP-like with
the attention-pool head) given in ``eventsae_vision_towers``, a 2-layer Llama, and a word-level tokenizer over the
suite's instructions whose last 256 ids are the action tokens. The lm_head rows of the non-action ids are scaled
down so that greedy decoding of a random model mostly lands on action tokens, as a trained model's does.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch
from transformers import LlamaConfig

from eventsae.policies.openvla.checkpoint import write_checkpoint
from eventsae.policies.openvla.model import IMAGENET_MEAN, IMAGENET_STD, OpenVLAModel, TowerSpec


def tiny_tokenizer(words: list[str], n_action_tokens: int = 256):
    """A word-level fast tokenizer (BOS added) over ``words`` + the prompt's words + ``▁``, then the action tokens."""
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    prompt_words = re.findall(r"\w+|[^\w\s]+", "In: What action should the robot take to ?\nOut:")
    vocab = {"<unk>": 0, "<s>": 1, "</s>": 2, "▁": 3}
    for w in prompt_words + sorted(set(words)):
        vocab.setdefault(w, len(vocab))
    for i in range(n_action_tokens):
        vocab[f"<act_{i}>"] = len(vocab)
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(single="<s> $A", special_tokens=[("<s>", 1)])
    return PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<s>", eos_token="</s>", unk_token="<unk>")


def tiny_openvla_config(n_words: int, *, action_dim: int = 4, d_model: int = 32, n_layers: int = 2,
                        image_size: int = 28, pad_to_multiple_of: int = 64, norm_key: str = "metaworld_tiny",
                        q01: list[float] | None = None, q99: list[float] | None = None,
                        mask: list[bool] | None = None) -> dict:
    """config.json of a tiny checkpoint (released field names; tower sizes in ``eventsae_vision_towers``).

    ``norm_stats`` has one dataset, ``norm_key``, with ``q01`` / ``q99`` / ``mask`` (default -1 / 1 / all set). A 7-d
    LIBERO model's statistics: ``norm_key="libero_10_no_noops"`` and ``mask`` false on the gripper, as released."""
    text_vocab = n_words + 256
    towers = [TowerSpec(16, 2, 2, 32, class_token=True, reg_tokens=4, layer_scale=True, mean=IMAGENET_MEAN,
                        std=IMAGENET_STD),
              TowerSpec(24, 2, 2, 40, class_token=False, attn_pool=True)]
    return {
        "architectures": ["OpenVLAForActionPrediction"], "model_type": "openvla", "torch_dtype": "float32",
        "vision_backbone_id": "dinosiglip-vit-so-224px", "llm_backbone_id": "llama2-7b-pure",
        "arch_specifier": "no-align+fused-gelu-mlp", "use_fused_vision_backbone": True,
        "image_resize_strategy": "resize-naive", "image_sizes": [image_size, image_size],
        "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
        "timm_override_act_layers": [None, None], "llm_max_length": 2048, "pad_token_id": text_vocab,
        "pad_to_multiple_of": pad_to_multiple_of, "n_action_bins": 256,
        "norm_stats": {norm_key: {"action": {"q01": q01 or [-1.0] * action_dim, "q99": q99 or [1.0] * action_dim,
                                             "mask": mask or [True] * action_dim}}},
        "text_config": {"model_type": "llama", "vocab_size": text_vocab + pad_to_multiple_of, "hidden_size": d_model,
                        "intermediate_size": 2 * d_model, "num_hidden_layers": n_layers, "num_attention_heads": 2,
                        "num_key_value_heads": 2, "max_position_embeddings": 512, "pad_token_id": text_vocab,
                        "tie_word_embeddings": False, "rms_norm_eps": 1e-6},
        "eventsae_vision_towers": [t.to_dict() for t in towers],
    }


def llama_tokenizer(sentencepiece_model: str | Path):
    """The transformers ``LlamaTokenizer`` of a SentencePiece model file (BOS added, as Llama 2's and OpenVLA's)."""
    import json
    import shutil
    import tempfile

    from transformers import AutoTokenizer

    with tempfile.TemporaryDirectory() as tmp:
        shutil.copy(sentencepiece_model, Path(tmp) / "tokenizer.model")
        (Path(tmp) / "tokenizer_config.json").write_text(json.dumps({
            "tokenizer_class": "LlamaTokenizer", "bos_token": "<s>", "eos_token": "</s>", "unk_token": "<unk>",
            "add_bos_token": True, "add_eos_token": False, "legacy": True}))
        return AutoTokenizer.from_pretrained(tmp, local_files_only=True)


def write_tiny_openvla(folder: str | Path, *, words: list[str] | None = None, action_dim: int = 4, seed: int = 0,
                       max_shard_bytes: int = 2**16, sentencepiece_model: str | Path | None = None, **sizes) -> Path:
    """A tiny OpenVLA checkpoint folder (sharded safetensors + index, config.json, tokenizer); returns it.

    ``sentencepiece_model``: a SentencePiece model file to use as the Llama tokenizer instead of the word-level one
    (its last 256 ids are the action tokens, as in Llama 2's 32,000-id vocabulary)."""
    from eventsae.envs.suites import all_instructions

    if words is None:
        words = sorted({w for texts in all_instructions().values() for t in texts
                        for w in re.findall(r"\w+|[^\w\s]+", t.lower())})
    tokenizer = tiny_tokenizer(words) if sentencepiece_model is None else llama_tokenizer(sentencepiece_model)
    n_words = len(tokenizer.get_vocab()) - 256
    cfg = tiny_openvla_config(n_words, action_dim=action_dim, **sizes)
    text = {k: v for k, v in cfg["text_config"].items() if k != "model_type"}
    torch.manual_seed(seed)
    model = OpenVLAModel([TowerSpec(**t) for t in cfg["eventsae_vision_towers"]], cfg["image_sizes"], LlamaConfig(**text))
    with torch.no_grad():
        # unit-gain random weights (the default small init leaves a random model nearly blind to its inputs)
        for mod in model.modules():
            if isinstance(mod, torch.nn.Linear):
                mod.weight.normal_(0.0, mod.in_features ** -0.5)
            elif isinstance(mod, torch.nn.Embedding):
                mod.weight.normal_(0.0, 0.02)  # small token embeddings, as Llama's: the image patches matter
        for m in (model.vision_backbone.featurizer, model.vision_backbone.fused_featurizer):
            m.pos_embed.normal_(0.0, 1.0)
        model.language_model.lm_head.weight[:n_words].mul_(0.1)
        model.language_model.lm_head.weight[n_words + 256:].mul_(0.1)
    folder = write_checkpoint(folder, model, cfg, max_shard_bytes=max_shard_bytes)
    tokenizer.save_pretrained(str(folder))
    return folder


__all__ = ["llama_tokenizer", "tiny_openvla_config", "tiny_tokenizer", "write_tiny_openvla"]
