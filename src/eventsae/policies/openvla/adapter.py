"""OpenVLA as an eventsae policy: hook sites on the Llama layers, OpenVLA's prompt, greedy action tokens, un-normalised.

Acting follows ``OpenVLAForActionPrediction.predict_action``, batched:

1. the prompt ``"In: What action should the robot take to {instruction.lower()}?\\nOut:"`` is tokenized (BOS
   first) and the SentencePiece space token ``▁`` appended when the tokenizer has it and the prompt does not
   end with it (OpenVLA appends id 29871);
2. the image is resized to each tower's input size (bicubic), normalised with that tower's mean / std, and the
   towers' inputs are stacked on the channel axis; the projected patch embeddings are inserted after BOS;
3. the action dimensions are decoded greedily over the whole vocabulary with a KV cache: call 0 runs the prefix,
   call j feeds action token j - 1;
4. token id -> bin: ``clip(vocab - id - 1, 0, n_bins - 2)`` (``vocab`` = embedding rows less
   ``pad_to_multiple_of``) -> the bin centre in [-1, 1] -> un-normalised with the dataset's ``q01`` / ``q99``
   where ``mask`` is set (``norm_stats``).

Rows of a batch whose prompts differ in length are padded between the image and the text (masked out of
attention; position ids count real tokens only), so every row's last position is its last prompt token and the
token kinds are the same for all rows: ``text`` (BOS), ``image`` (patches), ``text`` (prompt, padding included).

The env receives ``action[action_map]`` clipped to [-1, 1]. ``action_map`` lists, per env action dimension, the
model dimension it takes. Default: the identity, except for a 7-d model (Δxyz, Δrpy, gripper) on the 4-d Meta-World
action (Δxyz, gripper): ``[0, 1, 2, 6]``. ``eventsae_adapter.json`` in the checkpoint folder may set
``action_map`` and ``unnorm_key`` (which ``norm_stats`` entry; needed when there are several).
"""

from __future__ import annotations

import inspect
import json
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from eventsae.policies.base import PolicyError
from eventsae.policies.openvla.checkpoint import OpenVLACheckpoint, read_checkpoint
from eventsae.policies.openvla.model import OpenVLAModel
from eventsae.sites import HOOKS, ForwardInfo, SiteError, check_site

PROMPT = "In: What action should the robot take to {instruction}?\nOut:"
SPACE_TOKEN = "▁"
ADAPTER_FILE = "eventsae_adapter.json"
METAWORLD_FROM_7D = [0, 1, 2, 6]  # Δx, Δy, Δz, gripper of a (Δxyz, Δrpy, gripper) action


def default_action_map(model_dim: int) -> list[int]:
    return list(METAWORLD_FROM_7D) if model_dim == 7 else list(range(model_dim))


class OpenVLAPolicy:
    """A loaded OpenVLA checkpoint that satisfies :class:`eventsae.protocols.PolicyLike` (stream ``backbone``)."""

    streams = ("backbone",)

    def __init__(self, ckpt: OpenVLACheckpoint, model: OpenVLAModel, tokenizer, *, unnorm_key: str | None = None,
                 action_map: Sequence[int] | None = None, name: str = ""):
        self.ckpt, self.model, self.tokenizer = ckpt, model, tokenizer
        self.name = name or ckpt.folder.name
        self.n_layers = int(ckpt.text_config.num_hidden_layers)
        self.d_model = int(ckpt.text_config.hidden_size)
        self.unnorm_key, stats = ckpt.action_stats(unnorm_key)
        self.q01 = np.asarray(stats["q01"], np.float64)
        self.q99 = np.asarray(stats["q99"], np.float64)
        self.mask = np.asarray(stats.get("mask", np.ones_like(self.q01, dtype=bool)), bool)
        self.model_action_dim = len(self.q01)
        amap = list(action_map) if action_map is not None else default_action_map(self.model_action_dim)
        if not amap or any(not 0 <= int(i) < self.model_action_dim for i in amap):
            raise PolicyError(f"action_map {amap} must index the model's {self.model_action_dim} action dimensions")
        self.action_map = [int(i) for i in amap]
        edges = np.linspace(-1, 1, ckpt.n_action_bins)
        self.bin_centers = (edges[:-1] + edges[1:]) / 2.0
        self.vocab = ckpt.text_vocab
        vocab = tokenizer.get_vocab()
        self.space_id = vocab.get(SPACE_TOKEN)
        self._info: dict[str, ForwardInfo] = {}
        lm = model.language_model
        self._cache_kw = "cache" if "cache" in inspect.signature(lm.forward).parameters else "past_key_values"
        p = next(model.parameters())
        self.device, self.dtype = p.device, p.dtype

    # --- hook sites (eventsae.protocols.HookedPolicy) ---
    def sites(self) -> list[str]:
        return [f"backbone.blocks.{layer}.{hook}" for layer in range(self.n_layers) for hook in HOOKS]

    def site_module_path(self, site: str) -> str:
        parsed = check_site(self, site)
        return f"language_model.model.layers.{parsed.layer}" + (".mlp" if parsed.hook == "hook_mlp_out" else "")

    def site_dim(self, site: str) -> int:
        check_site(self, site)
        return self.d_model

    def root_module(self) -> torch.nn.Module:
        return self.model

    def forward_info(self, stream: str) -> ForwardInfo:
        if stream not in self._info:
            raise SiteError(f"no forward pass of stream {stream!r} is running")
        return self._info[stream]

    # --- inputs ---
    def pixels(self, images: np.ndarray) -> torch.Tensor:
        """uint8 [B, H, W, 3] -> the towers' normalised inputs stacked on channels [B, 3k, S, S]."""
        x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0
        if self.ckpt.resize_strategy == "letterbox" and x.shape[2] != x.shape[3]:
            H, W = x.shape[2:]
            m = max(H, W)
            fill = float(np.mean(self.ckpt.means[0]))
            x = F.pad(x, ((m - W) // 2, m - W - (m - W) // 2, (m - H) // 2, m - H - (m - H) // 2), value=fill)
        parts = []
        for size, mean, std in zip(self.ckpt.image_sizes, self.ckpt.means, self.ckpt.stds):
            y = F.interpolate(x, size=(size, size), mode="bicubic", antialias=True, align_corners=False).clamp(0, 1)
            parts.append((y - torch.tensor(mean).view(1, 3, 1, 1)) / torch.tensor(std).view(1, 3, 1, 1))
        return torch.cat(parts, dim=1).to(self.device, self.dtype)

    def prompt_ids(self, instructions: Sequence[str]) -> list[list[int]]:
        out = []
        for text in instructions:
            ids = list(self.tokenizer(PROMPT.format(instruction=text.lower()))["input_ids"])
            if self.space_id is not None and ids[-1] != self.space_id:
                ids.append(int(self.space_id))
            out.append(ids)
        return out

    # --- acting ---
    def reset(self, n: int, seeds: Sequence[int] | None = None) -> None:
        """Greedy decoding keeps no per-episode state."""

    def tokens_to_actions(self, token_ids: np.ndarray) -> np.ndarray:
        """int [B, A] action token ids -> un-normalised float64 [B, A] (OpenVLA's predict_action arithmetic)."""
        bins = np.clip(self.vocab - token_ids - 1, 0, len(self.bin_centers) - 1)
        a = self.bin_centers[bins]
        return np.where(self.mask, 0.5 * (a + 1) * (self.q99 - self.q01) + self.q01, a)

    @torch.inference_mode()
    def predict_tokens(self, obs, slots: np.ndarray) -> np.ndarray:
        """Greedy action token ids int [B, A] for the rows of ``obs`` (publishes ForwardInfo per decoder call)."""
        lm = self.model.language_model
        embed = lm.model.embed_tokens
        B = len(obs.instruction)
        patches = self.model.patch_embeddings(self.pixels(obs.image))  # [B, P, d]
        ids = self.prompt_ids(list(obs.instruction))
        T = max(len(r) for r in ids) - 1
        P = patches.shape[1]
        seq = torch.zeros((B, 1 + P + T), dtype=torch.long, device=self.device)
        mask = torch.zeros((B, 1 + P + T), dtype=torch.long, device=self.device)
        mask[:, : 1 + P] = 1
        for r, row in enumerate(ids):
            seq[r, 0] = row[0]
            seq[r, 1 + P + T - (len(row) - 1):] = torch.tensor(row[1:])
            mask[r, 1 + P + T - (len(row) - 1):] = 1
        tok_emb = embed(seq)
        embeds = torch.cat([tok_emb[:, :1], patches.to(tok_emb.dtype), tok_emb[:, 1 + P:]], dim=1)
        positions = (mask.cumsum(1) - 1).clamp_min(0)
        S = embeds.shape[1]
        kinds = np.array(["text"] + ["image"] * P + ["text"] * T)
        step = int(obs.step)
        self._info["backbone"] = ForwardInfo("backbone", step, 0, kinds, np.full(S, -1), slots,
                                             predicts_action=np.arange(S) == S - 1)
        out_ids = []
        try:
            out = lm(inputs_embeds=embeds, attention_mask=mask, position_ids=positions, use_cache=True, logits_to_keep=1)
            cache = _cache_of(out)
            last = positions[:, -1]
            for j in range(self.model_action_dim):
                tok = out.logits[:, -1].float().argmax(-1)
                out_ids.append(tok)
                if j + 1 == self.model_action_dim:
                    break
                self._info["backbone"] = ForwardInfo("backbone", step, j + 1, np.array(["action"]), np.array([-1]),
                                                     slots, token_positions=np.array([S + j]),
                                                     predicts_action=np.array([True]))
                mask = torch.cat([mask, torch.ones((B, 1), dtype=mask.dtype, device=self.device)], dim=1)
                out = lm(input_ids=tok[:, None], attention_mask=mask, position_ids=(last + j + 1)[:, None],
                         use_cache=True, logits_to_keep=1, **{self._cache_kw: cache})
                cache = _cache_of(out)
        finally:
            self._info.pop("backbone", None)
        return torch.stack(out_ids, 1).cpu().numpy()

    def act(self, obs, slots: np.ndarray | None = None) -> np.ndarray:
        B = len(obs.instruction)
        slots = np.arange(B) if slots is None else np.asarray(slots)
        actions = self.tokens_to_actions(self.predict_tokens(obs, slots))
        return np.clip(actions[:, self.action_map], -1.0, 1.0).astype(np.float32)


def _cache_of(out):
    """The KV cache of a transformers output (``cache`` in transformers >= 5.2x, ``past_key_values`` before)."""
    cache = getattr(out, "cache", None)
    return cache if cache is not None else out.past_key_values


def load_openvla(folder: str | Path, *, device: str | None = None, dtype: torch.dtype | None = None,
                 unnorm_key: str | None = None, action_map: Sequence[int] | None = None) -> OpenVLAPolicy:
    """Open an ``OpenVLAForActionPrediction`` checkpoint folder (config.json, safetensors, tokenizer).

    Default device: CUDA when there is one, else the CPU; dtype: bfloat16 on CUDA for a bfloat16 checkpoint,
    else float32. ``unnorm_key`` / ``action_map`` default to the folder's ``eventsae_adapter.json``, if any.
    """
    from transformers import AutoTokenizer

    folder = Path(folder)
    if not folder.is_dir():
        raise PolicyError(f"openvla:{folder}: not a folder")
    extra = json.loads((folder / ADAPTER_FILE).read_text()) if (folder / ADAPTER_FILE).exists() else {}
    dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
    if dtype is None:
        cfg = json.loads((folder / "config.json").read_text()) if (folder / "config.json").exists() else {}
        bf16 = str(cfg.get("torch_dtype", cfg.get("dtype", ""))) == "bfloat16"
        dtype = torch.bfloat16 if dev.startswith("cuda") and bf16 else torch.float32
    ckpt, model = read_checkpoint(folder, device=dev, dtype=dtype)
    try:
        tokenizer = AutoTokenizer.from_pretrained(str(folder), local_files_only=True)
    except Exception as exc:  # transformers raises several error types for a missing / broken tokenizer
        raise PolicyError(f"{folder}: the tokenizer cannot be loaded ({exc})") from exc
    return OpenVLAPolicy(ckpt, model, tokenizer, unnorm_key=unnorm_key or extra.get("unnorm_key"),
                         action_map=action_map if action_map is not None else extra.get("action_map"))


__all__ = ["ADAPTER_FILE", "OpenVLAPolicy", "PROMPT", "default_action_map", "load_openvla"]
