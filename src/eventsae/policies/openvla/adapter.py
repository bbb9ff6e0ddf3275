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

Evaluation protocols (:mod:`eventsae.policies.openvla.protocol`): :meth:`OpenVLAPolicy.eval_protocol` gives the
protocol of a world; the policy acts by the protocol of the world its observation's task belongs to. On LIBERO
(upstream's ``run_libero_eval.py``) the env renders the agent view as upstream prepares it (256 px, flipped, JPEG,
lanczos3 224, centre crop, each as TensorFlow computes it) into ``obs.views``, and the env gets all 7 dimensions with
the gripper mapped from [0, 1] to [-1, +1], binarised and inverted; the un-normalisation key is the task's suite,
else ``<suite>_no_noops``.
On Meta-World (no upstream evaluation) the env gets ``action[action_map]`` clipped to [-1, 1], default map the
identity except a 7-d model on the 4-d action: ``[0, 1, 2, 6]``. ``eventsae_adapter.json`` in the checkpoint folder
may set ``action_map``, ``unnorm_key`` and ``center_crop`` (default true). ``dataset_statistics.json`` in the folder,
when present, replaces ``config.json``'s ``norm_stats`` (as upstream's ``get_vla`` does).

Image processor (``PrismaticImageProcessor``): letterbox (when the strategy says so, filled with each tower's mean
times 255, symmetric ``int((max - side) / 2)`` padding), PIL resize of the uint8 image to each tower's size with the
checkpoint's interpolation (bicubic), ``x / 255``, normalised with the tower's mean / std, towers stacked on channels.
"""

from __future__ import annotations

import inspect
import json
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from eventsae.envs.libero_protocol import EvalProtocol, ProtocolError, env_actions, pil_filter, resolve_unnorm_key
from eventsae.policies.base import PolicyError
from eventsae.policies.openvla.checkpoint import OpenVLACheckpoint, read_checkpoint
from eventsae.policies.openvla.model import OpenVLAModel
from eventsae.policies.openvla.protocol import METAWORLD_FROM_7D, default_action_map, openvla_protocol
from eventsae.sites import HOOKS, ForwardInfo, SiteError, check_site, row_steps

PROMPT = "In: What action should the robot take to {instruction}?\nOut:"
SPACE_TOKEN = "▁"
ADAPTER_FILE = "eventsae_adapter.json"
STATS_FILE = "dataset_statistics.json"


class OpenVLAPolicy:
    """A loaded OpenVLA checkpoint that satisfies :class:`eventsae.protocols.PolicyLike` (stream ``backbone``)."""

    streams = ("backbone",)
    action_horizon = 1  # greedy decoding of one action per call

    def __init__(self, ckpt: OpenVLACheckpoint, model: OpenVLAModel, tokenizer, *, unnorm_key: str | None = None,
                 action_map: Sequence[int] | None = None, name: str = "", center_crop: bool = True,
                 norm_stats: dict | None = None):
        self.ckpt, self.model, self.tokenizer = ckpt, model, tokenizer
        self.name = name or ckpt.folder.name
        self.n_layers = int(ckpt.text_config.num_hidden_layers)
        self.d_model = int(ckpt.text_config.hidden_size)
        stats = norm_stats if norm_stats is not None else ckpt.config.get("norm_stats") or {}
        if not stats:
            raise PolicyError(f"{ckpt.folder}: neither {STATS_FILE} nor config.json's norm_stats: actions cannot be "
                              "un-normalised")
        self.norm_stats = {str(k): v["action"] for k, v in stats.items()}
        self.explicit_unnorm_key = unnorm_key
        if unnorm_key is not None and unnorm_key not in self.norm_stats:
            raise PolicyError(f"unnorm_key {unnorm_key!r} is not in {ckpt.folder}'s statistics "
                              f"({', '.join(sorted(self.norm_stats))})")
        first = unnorm_key or (next(iter(self.norm_stats)) if len(self.norm_stats) == 1 else None)
        self.unnorm_key: str | None = None
        self.model_action_dim = len(next(iter(self.norm_stats.values()))["q01"])
        self._use_stats(first or next(iter(self.norm_stats)))
        self.unnorm_key = first  # None: chosen by the suite of the task (LIBERO), else an error at act
        self.center_crop = bool(center_crop)
        self.action_map_override = None if action_map is None else [int(i) for i in action_map]
        amap = self.action_map_override if action_map is not None else default_action_map(self.model_action_dim)
        if not amap or any(not 0 <= int(i) < self.model_action_dim for i in amap):
            raise PolicyError(f"action_map {amap} must index the model's {self.model_action_dim} action dimensions")
        self.action_map = [int(i) for i in amap]
        self._protocols: dict[str, EvalProtocol] = {}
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

    def _use_stats(self, key: str) -> None:
        """Un-normalise with ``norm_stats[key]`` from now on."""
        st = self.norm_stats[key]
        q01 = np.asarray(st["q01"], np.float64)
        if len(q01) != self.model_action_dim:
            raise PolicyError(f"{self.ckpt.folder}: statistics {key!r} have {len(q01)} action dimensions, the others "
                              f"{self.model_action_dim}")
        self.q01, self.q99 = q01, np.asarray(st["q99"], np.float64)
        self.mask = np.asarray(st.get("mask", np.ones_like(self.q01, dtype=bool)), bool)
        self.unnorm_key = key

    @property
    def action_dim(self) -> int:
        """The width of :meth:`act`'s actions on Meta-World (the default world): its action map's."""
        return len(self.action_map)

    # --- evaluation protocol ---
    def eval_protocol(self, world: str) -> EvalProtocol:
        """How this checkpoint is evaluated in ``world`` (:func:`~eventsae.policies.openvla.protocol.openvla_protocol`)."""
        if world not in self._protocols:
            self._protocols[world] = openvla_protocol(
                world, model_action_dim=self.model_action_dim, name=self.name, center_crop=self.center_crop,
                action_map=self.action_map_override if world == "libero" else self.action_map,
                unnorm_key=self.explicit_unnorm_key, trained_with_image_aug="image_aug" in str(self.ckpt.folder))
        return self._protocols[world]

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
        """uint8 [B, H, W, 3] -> the towers' normalised inputs stacked on channels [B, 3k, S, S] (the processor)."""
        from PIL import Image

        parts = []
        for size, mean, std, interp in zip(self.ckpt.image_sizes, self.ckpt.means, self.ckpt.stds,
                                           self.ckpt.interpolations):
            rows = []
            for img in np.asarray(images):
                im = Image.fromarray(np.ascontiguousarray(img, dtype=np.uint8)).convert("RGB")
                if self.ckpt.resize_strategy == "letterbox":
                    im = letterbox(im, tuple(int(x * 255) for x in mean))
                if im.size != (size, size):
                    im = im.resize((size, size), pil_filter(interp))
                rows.append(np.asarray(im, np.float32) / 255.0)
            x = torch.from_numpy(np.stack(rows)).permute(0, 3, 1, 2)
            parts.append((x - torch.tensor(mean).view(1, 3, 1, 1)) / torch.tensor(std).view(1, 3, 1, 1))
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
    def predict_tokens(self, obs, slots: np.ndarray, images: np.ndarray | None = None) -> np.ndarray:
        """Greedy action token ids int [B, A] for the rows of ``obs`` (publishes ForwardInfo per decoder call);
        ``images`` uint8 [B, H, W, 3] (default ``obs.image``)."""
        lm = self.model.language_model
        embed = lm.model.embed_tokens
        B = len(obs.instruction)
        patches = self.model.patch_embeddings(self.pixels(obs.image if images is None else images))  # [B, P, d]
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
        step, steps = int(obs.step), row_steps(obs)
        self._info["backbone"] = ForwardInfo("backbone", step, 0, kinds, np.full(S, -1), slots,
                                             predicts_action=np.arange(S) == S - 1, row_steps=steps)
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
                                                     predicts_action=np.array([True]), row_steps=steps)
                mask = torch.cat([mask, torch.ones((B, 1), dtype=mask.dtype, device=self.device)], dim=1)
                out = lm(input_ids=tok[:, None], attention_mask=mask, position_ids=(last + j + 1)[:, None],
                         use_cache=True, logits_to_keep=1, **{self._cache_kw: cache})
                cache = _cache_of(out)
        finally:
            self._info.pop("backbone", None)
        return torch.stack(out_ids, 1).cpu().numpy()

    def protocol_inputs(self, obs) -> tuple[EvalProtocol, np.ndarray]:
        """(the protocol of ``obs``'s world, the uint8 [B, H, W, 3] images the processor gets) for an observation.

        On LIBERO the images are the env's ``views`` of the agent view; an observation without them (an env built
        without the protocol) is a ProtocolError, never a silent run on the recorded frames. The statistics of the
        task's suite are selected (``<suite>``, else ``<suite>_no_noops``)."""
        from eventsae.envs.libero_suites import LIBERO_TASK_SUITE

        world = "libero" if obs.task in LIBERO_TASK_SUITE else "metaworld"
        protocol = self.eval_protocol(world)
        if world == "libero":
            keys = tuple(getattr(obs, "view_keys", ()))
            if "image" not in keys:
                raise ProtocolError(f"{protocol.name}: the observation has no agent view prepared by the protocol "
                                    f"(views {list(keys)}); build the LIBERO env with the policy's protocol "
                                    "(eventsae.envs.worlds.world_env_factory(protocol=...))")
            images = np.asarray(obs.views)[:, keys.index("image")]
            try:
                key = resolve_unnorm_key(list(self.norm_stats), protocol, LIBERO_TASK_SUITE[obs.task],
                                         self.explicit_unnorm_key, f"openvla:{self.ckpt.folder}")
            except ValueError as exc:
                raise PolicyError(str(exc)) from exc
        else:
            images = np.asarray(obs.image)
            if self.unnorm_key is None:
                raise PolicyError(f"openvla:{self.ckpt.folder} was trained on {len(self.norm_stats)} datasets; set "
                                  f"unnorm_key to one of {', '.join(sorted(self.norm_stats))} (eventsae_adapter.json)")
            key = self.unnorm_key
        if key != self.unnorm_key:
            self._use_stats(key)
        return protocol, images

    def act(self, obs, slots: np.ndarray | None = None) -> np.ndarray:
        """float32 [B, action_dim]: the env's actions, by the protocol of the observation's world."""
        B = len(obs.instruction)
        slots = np.arange(B) if slots is None else np.asarray(slots)
        protocol, images = self.protocol_inputs(obs)
        raw = self.tokens_to_actions(self.predict_tokens(obs, slots, images=images))
        return env_actions(raw, protocol)


def letterbox(im, fill: tuple[int, ...]):
    """A PIL image padded to a square with ``fill``: ``int((max - side) / 2)`` on both sides of each axis, as the
    Prismatic processor's ``letterbox_pad_transform`` pads."""
    from PIL import Image

    w, h = im.size
    m = max(w, h)
    pw, ph = int((m - w) / 2), int((m - h) / 2)
    out = Image.new(im.mode, (w + 2 * pw, h + 2 * ph), fill)
    out.paste(im, (pw, ph))
    return out


def _cache_of(out):
    """The KV cache of a transformers output (``cache`` in transformers >= 5.2x, ``past_key_values`` before)."""
    cache = getattr(out, "cache", None)
    return cache if cache is not None else out.past_key_values


def load_openvla(folder: str | Path, *, device: str | None = None, dtype: torch.dtype | None = None,
                 unnorm_key: str | None = None, action_map: Sequence[int] | None = None,
                 center_crop: bool | None = None) -> OpenVLAPolicy:
    """Open an ``OpenVLAForActionPrediction`` checkpoint folder (config.json, safetensors, tokenizer).

    ``device``: ``cuda``, ``cpu``, ``cuda:<i>`` or ``auto``; None: :func:`eventsae.devices.requested_device` (the
    stage's ``--device``, else CUDA when there is one); dtype:
    bfloat16 on CUDA for a bfloat16 checkpoint, else float32. ``unnorm_key`` / ``action_map`` / ``center_crop``
    default to the folder's ``eventsae_adapter.json``, if any; ``dataset_statistics.json`` replaces ``norm_stats``.
    """
    from transformers import AutoTokenizer

    from eventsae.devices import requested_device, resolve_device

    folder = Path(folder)
    if not folder.is_dir():
        raise PolicyError(f"openvla:{folder}: not a folder")
    extra = _read_json(folder / ADAPTER_FILE) if (folder / ADAPTER_FILE).exists() else {}
    unknown = sorted(set(extra) - {"unnorm_key", "action_map", "center_crop"})
    if unknown:
        raise PolicyError(f"{folder / ADAPTER_FILE}: unknown keys {unknown} (unnorm_key, action_map, center_crop)")
    stats = _read_json(folder / STATS_FILE) if (folder / STATS_FILE).exists() else None
    dev = resolve_device(device) if device is not None else requested_device()
    if dtype is None:
        cfg = _read_json(folder / "config.json") if (folder / "config.json").exists() else {}
        bf16 = str(cfg.get("torch_dtype", cfg.get("dtype", ""))) == "bfloat16"
        dtype = torch.bfloat16 if dev.startswith("cuda") and bf16 else torch.float32
    ckpt, model = read_checkpoint(folder, device=dev, dtype=dtype)
    try:
        tokenizer = AutoTokenizer.from_pretrained(str(folder), local_files_only=True)
    except Exception as exc:  # transformers raises several error types for a missing / broken tokenizer
        raise PolicyError(f"{folder}: the tokenizer cannot be loaded ({exc})") from exc
    crop = center_crop if center_crop is not None else extra.get("center_crop", True)
    if not isinstance(crop, bool):
        raise PolicyError(f"{folder / ADAPTER_FILE}: center_crop must be true or false, got {crop!r}")
    return OpenVLAPolicy(ckpt, model, tokenizer, unnorm_key=unnorm_key or extra.get("unnorm_key"),
                         action_map=action_map if action_map is not None else extra.get("action_map"),
                         center_crop=crop, norm_stats=stats)


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise PolicyError(f"{path}: cannot be read as JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise PolicyError(f"{path} must hold a JSON object, not a {type(data).__name__}")
    return data


__all__ = ["ADAPTER_FILE", "METAWORLD_FROM_7D", "OpenVLAPolicy", "PROMPT", "STATS_FILE", "default_action_map",
           "letterbox", "load_openvla"]
