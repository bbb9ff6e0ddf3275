"""OpenVLA checkpoint folders: read ``config.json`` + safetensors (one file or shards), and write the same layout.

A Hugging Face ``OpenVLAForActionPrediction`` folder holds:

* ``config.json``: ``model_type: openvla``, ``timm_model_ids``, ``image_sizes``, ``use_fused_vision_backbone``,
  ``text_config`` (a Llama config), ``pad_to_multiple_of``, ``n_action_bins`` and ``norm_stats``
  (per dataset: ``action.q01`` / ``q99`` / ``mask``);
* ``model.safetensors``, or shards ``model-0000i-of-0000n.safetensors`` named by ``model.safetensors.index.json``;
* the Llama tokenizer (``tokenizer.json`` / ``tokenizer.model`` + ``tokenizer_config.json``);
* optionally ``preprocessor_config.json`` (``PrismaticImageProcessor``: ``means``, ``stds``, ``image_resize_strategy``, ``interpolations``).

:func:`read_checkpoint` builds :class:`~eventsae.policies.openvla.model.OpenVLAModel` on the meta device and
assigns the checkpoint's tensors (so a 7B model is never held twice); every missing, unexpected or mis-shaped
tensor is named. :func:`write_checkpoint` writes a model in the same layout (shards split as ``save_pretrained``
splits them), which is how the tests make tiny checkpoints.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file
from transformers import LlamaConfig

from eventsae.io import atomic_write_json
from eventsae.policies.base import PolicyError
from eventsae.policies.openvla.model import TIMM_TOWERS, OpenVLAModel, TowerSpec

INDEX_FILE, SINGLE_FILE = "model.safetensors.index.json", "model.safetensors"


@dataclass
class OpenVLACheckpoint:
    """What the adapter needs from a checkpoint folder besides the weights."""

    folder: Path
    config: dict[str, Any]
    specs: list[TowerSpec]
    image_sizes: list[int]
    text_config: LlamaConfig
    means: list[tuple[float, ...]] = field(default_factory=list)
    stds: list[tuple[float, ...]] = field(default_factory=list)
    resize_strategy: str = "resize-naive"
    interpolations: list[str] = field(default_factory=list)  # per tower: PIL filter names (bicubic)

    @property
    def n_action_bins(self) -> int:
        return int(self.config.get("n_action_bins", 256))

    @property
    def text_vocab(self) -> int:
        """The tokenizer's vocabulary: the embedding rows less the ``pad_to_multiple_of`` padding (OpenVLA's
        ``vocab_size``); the action tokens are its last ``n_action_bins - 1`` ids."""
        return int(self.text_config.vocab_size) - int(self.config.get("pad_to_multiple_of", 0))

    def action_stats(self, unnorm_key: str | None) -> tuple[str, dict]:
        """(key, ``norm_stats[key]["action"]``); the only key when there is one, else ``unnorm_key`` must name one."""
        stats = self.config.get("norm_stats") or {}
        if not stats:
            raise PolicyError(f"{self.folder}/config.json has no norm_stats: actions cannot be un-normalised")
        if unnorm_key is None and len(stats) != 1:
            raise PolicyError(f"{self.folder} was trained on {len(stats)} datasets; set unnorm_key to one of "
                              f"{', '.join(sorted(stats))} (eventsae_adapter.json)")
        key = str(next(iter(stats))) if unnorm_key is None else unnorm_key
        if key not in stats:
            raise PolicyError(f"unnorm_key {key!r} is not in {self.folder}'s norm_stats ({', '.join(sorted(stats))})")
        return key, stats[key]["action"]


def _tower_specs(folder: Path, cfg: dict) -> list[TowerSpec]:
    given = cfg.get("eventsae_vision_towers")
    if given:
        return [TowerSpec(**{**t, "mean": tuple(t["mean"]), "std": tuple(t["std"])}) for t in given]
    ids = cfg.get("timm_model_ids") or []
    unknown = [i for i in ids if i not in TIMM_TOWERS]
    if not ids or unknown:
        raise PolicyError(f"{folder}/config.json: vision towers {unknown or ids} are not supported (supported timm ids: "
                          f"{', '.join(TIMM_TOWERS)})")
    if cfg.get("use_fused_vision_backbone") and len(ids) != 2:
        raise PolicyError(f"{folder}/config.json: a fused vision backbone needs two timm_model_ids, got {ids}")
    return [TIMM_TOWERS[i] for i in ids]


def read_config(folder: str | Path) -> OpenVLACheckpoint:
    """The checkpoint's config (no weights read); PolicyError for a folder that is not an OpenVLA checkpoint."""
    folder = Path(folder)
    try:
        cfg = json.loads((folder / "config.json").read_text())
    except (OSError, ValueError) as exc:
        raise PolicyError(f"{folder}: not an OpenVLA checkpoint folder (config.json: {exc})") from exc
    if cfg.get("model_type") != "openvla" and "OpenVLAForActionPrediction" not in (cfg.get("architectures") or []):
        raise PolicyError(f"{folder}/config.json is not an OpenVLAForActionPrediction config "
                          f"(model_type {cfg.get('model_type')!r})")
    if not isinstance(cfg.get("text_config"), dict):
        raise PolicyError(f"{folder}/config.json has no text_config (the Llama config)")
    text = {k: v for k, v in cfg["text_config"].items() if k not in ("model_type", "architectures")}
    text_config = LlamaConfig(**text)
    specs = _tower_specs(folder, cfg)
    sizes = [int(s) for s in cfg.get("image_sizes") or [224] * len(specs)]
    ckpt = OpenVLACheckpoint(folder, cfg, specs, sizes, text_config,
                             means=[s.mean for s in specs], stds=[s.std for s in specs])
    pre = folder / "preprocessor_config.json"
    if pre.exists():
        p = json.loads(pre.read_text())
        ckpt.means = [tuple(m) for m in p.get("means", ckpt.means)]
        ckpt.stds = [tuple(s) for s in p.get("stds", ckpt.stds)]
        ckpt.resize_strategy = p.get("image_resize_strategy", cfg.get("image_resize_strategy", ckpt.resize_strategy))
        ckpt.interpolations = [str(x) for x in p.get("interpolations") or []]
    else:
        ckpt.resize_strategy = cfg.get("image_resize_strategy", ckpt.resize_strategy)
    ckpt.interpolations = ckpt.interpolations or ["bicubic"] * len(specs)
    if len(ckpt.interpolations) != len(specs):
        raise PolicyError(f"{pre}: {len(ckpt.interpolations)} interpolations for {len(specs)} vision towers")
    return ckpt


def weight_files(folder: Path) -> list[Path]:
    """The safetensors files of a checkpoint: the shards its index names, else ``model.safetensors``."""
    if (folder / INDEX_FILE).exists():
        index = json.loads((folder / INDEX_FILE).read_text())
        names = sorted(set(index.get("weight_map", {}).values()))
        missing = [n for n in names if not (folder / n).exists()]
        if not names or missing:
            raise PolicyError(f"{folder}/{INDEX_FILE} names shards that are missing: {missing or 'none listed'}")
        return [folder / n for n in names]
    if (folder / SINGLE_FILE).exists():
        return [folder / SINGLE_FILE]
    raise PolicyError(f"{folder} has neither {INDEX_FILE} nor {SINGLE_FILE}")


def read_checkpoint(folder: str | Path, *, device: str | torch.device = "cpu",
                    dtype: torch.dtype = torch.float32) -> tuple[OpenVLACheckpoint, OpenVLAModel]:
    """The checkpoint's config and its model with every tensor loaded, in eval mode on ``device`` / ``dtype``."""
    ckpt = read_config(folder)
    with torch.device("meta"):
        model = OpenVLAModel(ckpt.specs, ckpt.image_sizes, ckpt.text_config)
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    state: dict[str, torch.Tensor] = {}
    for path in weight_files(ckpt.folder):
        try:
            with safe_open(str(path), framework="pt", device=str(device)) as f:
                for key in f.keys():  # noqa: SIM118  (safe_open has no __iter__)
                    state[key] = f.get_tensor(key).to(dtype)
        except Exception as exc:  # safetensors raises its own error types
            raise PolicyError(f"{path} cannot be read ({exc})") from exc
    tied = getattr(ckpt.text_config, "tie_word_embeddings", False)
    if tied and "language_model.lm_head.weight" not in state and "language_model.model.embed_tokens.weight" in state:
        state["language_model.lm_head.weight"] = state["language_model.model.embed_tokens.weight"]
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(k for k in set(expected) & set(state) if tuple(state[k].shape) != expected[k])
    if missing or unexpected or wrong:
        detail = "; ".join(filter(None, [
            f"missing {missing[:5]}" if missing else "", f"unexpected {unexpected[:5]}" if unexpected else "",
            f"shape mismatch {[(k, tuple(state[k].shape), expected[k]) for k in wrong[:5]]}" if wrong else ""]))
        raise PolicyError(f"{ckpt.folder}: weights do not match config.json ({detail})")
    model.load_state_dict(state, assign=True)
    # non-persistent buffers (the rotary frequencies) were made on the meta device: rebuild them on ``device``
    lm = model.language_model.model
    lm.rotary_emb = type(lm.rotary_emb)(config=ckpt.text_config).to(device)
    model.eval()
    return ckpt, model


def write_checkpoint(folder: str | Path, model: OpenVLAModel, config: dict[str, Any], *,
                     max_shard_bytes: int = 5 * 2**30) -> Path:
    """Write ``model`` and ``config`` (config.json's fields) as an OpenVLA checkpoint folder.

    Tensors are split into shards of at most ``max_shard_bytes`` the way ``save_pretrained`` splits them
    (``huggingface_hub.split_torch_state_dict_into_shards``), with its index when there is more than one.
    """
    from huggingface_hub import split_torch_state_dict_into_shards

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    split = split_torch_state_dict_into_shards(state, max_shard_size=max_shard_bytes)
    for name, keys in split.filename_to_tensors.items():
        save_file({k: state[k] for k in keys}, str(folder / name), metadata={"format": "pt"})
    if split.is_sharded:
        atomic_write_json(folder / INDEX_FILE, {"metadata": split.metadata, "weight_map": split.tensor_to_filename})
    atomic_write_json(folder / "config.json", config)
    return folder


__all__ = ["OpenVLACheckpoint", "read_checkpoint", "read_config", "weight_files", "write_checkpoint"]
