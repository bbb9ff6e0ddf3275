"""Tiny random-initialised LeRobot pi0 / pi0.5 checkpoints, built with LeRobot's own classes (no hub downloads).

LeRobot 0.7.1 hard-codes pi0/pi0.5 sizes: ``PI0Config`` / ``PI05Config`` accept only the variants ``gemma_300m`` /
``gemma_2b`` (``get_gemma_config``), and ``PaliGemmaWithExpertModel.__init__`` fixes a 257,152-token vocabulary, a
so400m SigLIP tower (27 layers, width 1152, MLP 4304) and a 2048-wide projector. The smallest model of the real
classes is then about 1.3 B parameters. :func:`tiny_pi_shim` shrinks them while it is active, and changes nothing
else:

* ``get_gemma_config`` (module global of ``modeling_pi0`` / ``modeling_pi05``) returns the shim's sizes for the two
  variant names: ``gemma_2b`` (the PaliGemma language model) and ``gemma_300m`` (the action expert);
* the two classes ``PaliGemmaWithExpertModel`` instantiates, ``PaliGemmaForConditionalGenerationWithPiGemma`` and
  ``PiGemmaForCausalLM`` (the same module globals), are wrapped: the Hugging Face config LeRobot just built gets the
  shim's vocabulary size (text, expert, image token index), SigLIP tower (width, depth, heads, MLP, patch) and a
  projector to the language model's width; then LeRobot's class is built from it.

Every module is LeRobot's or transformers' own class, wired by LeRobot's ``__init__``; only sizes differ. The shim's
sizes travel with the checkpoint in ``eventsae_tiny_pi.json``; the adapter's loader
(:func:`eventsae.policies.lerobot.adapter.load_lerobot`) builds the model under the shim when that file is there
(without it LeRobot would build the full-size model and refuse the tiny weights' shapes). The tokenizer is a
word-level one written into ``<folder>/tokenizer`` (the config's ``text_tokenizer_name`` names it: the folder must
stay where it was written), covering the instructions, pi0.5's prompt words and the state bins 0..255.
"""

from __future__ import annotations

import json
import re
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Sequence

import torch

SHIM_FILE = "eventsae_tiny_pi.json"
_LOCK = threading.RLock()

# The variant names LeRobot's configs accept, each mapped to a tiny Gemma (keys of LeRobot's GemmaConfig). The
# PaliGemma model and the expert share heads / head_dim, as the real variants do (joint attention needs it).
TINY_SPEC: dict[str, Any] = {
    "gemma": {"gemma_2b": dict(width=32, depth=4, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=4),
              "gemma_300m": dict(width=16, depth=4, mlp_dim=32, num_heads=8, num_kv_heads=1, head_dim=4)},
    "vision": dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2, patch_size=8),
}


def pi_modules() -> list:
    """LeRobot's pi0 and pi05 modeling modules."""
    from lerobot.policies.pi0 import modeling_pi0  # pyright: ignore[reportMissingImports]
    from lerobot.policies.pi05 import modeling_pi05  # pyright: ignore[reportMissingImports]

    return [modeling_pi0, modeling_pi05]


@contextmanager
def tiny_pi_shim(spec: dict[str, Any]) -> Iterator[None]:
    """While active, LeRobot's pi0/pi05 build the tiny sizes of ``spec`` (module docstring); restored on exit."""
    vocab, vision = int(spec["vocab_size"]), dict(spec["vision"])
    with _LOCK:
        saved = []
        for mod in pi_modules():
            real_cfg, real_vlm, real_expert = (mod.get_gemma_config, mod.PaliGemmaForConditionalGenerationWithPiGemma,
                                               mod.PiGemmaForCausalLM)
            saved.append((mod, real_cfg, real_vlm, real_expert))

            def gemma_config(variant: str, _mod=mod):
                if variant not in spec["gemma"]:
                    raise ValueError(f"tiny pi shim: no tiny size for variant {variant!r}")
                return _mod.GemmaConfig(**spec["gemma"][variant])

            def vlm(config, _real=real_vlm):
                config._vocab_size = vocab  # noqa: SLF001 (the attribute LeRobot sets)
                config.image_token_index = vocab
                config.text_config.vocab_size = vocab
                for key, value in vision.items():
                    setattr(config.vision_config, key, value)
                config.vision_config.projection_dim = config.text_config.hidden_size
                return _real(config=config)

            def expert(config, _real=real_expert):
                config.vocab_size = vocab
                return _real(config=config)

            mod.get_gemma_config, mod.PaliGemmaForConditionalGenerationWithPiGemma = gemma_config, vlm
            mod.PiGemmaForCausalLM = expert
        try:
            yield
        finally:
            for mod, real_cfg, real_vlm, real_expert in saved:
                mod.get_gemma_config, mod.PaliGemmaForConditionalGenerationWithPiGemma = real_cfg, real_vlm
                mod.PiGemmaForCausalLM = real_expert


def read_shim(folder: str | Path) -> dict[str, Any] | None:
    """The shim sizes a checkpoint folder was written with, or None for a full-size checkpoint."""
    path = Path(folder) / SHIM_FILE
    return json.loads(path.read_text()) if path.is_file() else None


def tiny_words() -> list[str]:
    """Every word the tiny tokenizer knows: the instructions', pi0.5's prompt words and the state bins."""
    from eventsae.envs.suites import all_instructions

    texts = [t for ts in all_instructions().values() for t in ts] + ["Task: , State: ;\nAction: "]
    words = {w for t in texts for w in re.findall(r"\w+|[^\w\s]+", t)} | {str(i) for i in range(256)}
    return sorted(words)


def write_tiny_tokenizer(folder: Path) -> tuple[Path, int]:
    """A word-level tokenizer folder (``AutoTokenizer`` loads it); returns it and its vocabulary size."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {w: i for i, w in enumerate(["<pad>", "<unk>", *tiny_words()])}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    PreTrainedTokenizerFast(tokenizer_object=tok, unk_token="<unk>", pad_token="<pad>").save_pretrained(str(folder))
    return folder, len(vocab)


def write_tiny_pi(folder: str | Path, kind: str = "pi0", *, action_dim: int = 4, state_dim: int = 4,
                  image_size: int = 64, seed: int = 0, camera_keys: Sequence[str] = ("observation.image",)) -> Path:
    """A tiny ``pi0`` or ``pi05`` checkpoint folder (config.json, model.safetensors, the processors, the shim's
    sizes, the tokenizer) built with LeRobot's classes under :func:`tiny_pi_shim`; returns the folder."""
    from lerobot.configs.types import FeatureType, PolicyFeature  # pyright: ignore[reportMissingImports]
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors  # pyright: ignore[reportMissingImports]
    from lerobot.policies.pi0.configuration_pi0 import PI0Config  # pyright: ignore[reportMissingImports]
    from lerobot.policies.pi05.configuration_pi05 import PI05Config  # pyright: ignore[reportMissingImports]

    if kind not in ("pi0", "pi05"):
        raise ValueError(f"tiny pi checkpoints are pi0 or pi05, not {kind!r}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tokenizer, vocab = write_tiny_tokenizer(folder / "tokenizer")
    spec = {**TINY_SPEC, "vocab_size": vocab}
    config_class = PI0Config if kind == "pi0" else PI05Config
    cfg = config_class(
        paligemma_variant="gemma_2b", action_expert_variant="gemma_300m", dtype=torch.float32, chunk_size=4,
        n_action_steps=2, num_inference_steps=3, max_state_dim=8, max_action_dim=8, image_resolution=(32, 32),
        tokenizer_max_length=16 if kind == "pi0" else 24, text_tokenizer_name=str(tokenizer), device="cpu",
        input_features={**{k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size))
                           for k in camera_keys},
                        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))})
    torch.manual_seed(seed)
    with tiny_pi_shim(spec):
        policy = get_policy_class(kind)(cfg)
    with torch.no_grad():  # unit-gain weights: the default small init leaves a random model nearly blind to its inputs
        for mod in policy.modules():
            if isinstance(mod, torch.nn.Linear):
                mod.weight.normal_(0.0, mod.in_features ** -0.5)
    # mean/std (pi0's MEAN_STD) and q01/q99 (pi0.5's QUANTILES): the state passes unchanged, actions are halved
    stats = {"observation.state": {"mean": torch.zeros(state_dim), "std": torch.ones(state_dim),
                                   "q01": torch.full((state_dim,), -1.0), "q99": torch.ones(state_dim)},
             "action": {"mean": torch.zeros(action_dim), "std": torch.full((action_dim,), 0.5),
                        "q01": torch.full((action_dim,), -0.5), "q99": torch.full((action_dim,), 0.5)}}
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    policy.save_pretrained(str(folder))
    pre.save_pretrained(str(folder))
    post.save_pretrained(str(folder))
    (folder / SHIM_FILE).write_text(json.dumps(spec, indent=1))
    return folder


__all__ = ["SHIM_FILE", "TINY_SPEC", "read_shim", "tiny_pi_shim", "write_tiny_pi", "write_tiny_tokenizer"]
