"""SAE files: SAELens folders (ours and foreign) and dictionary_learning folders.

SAELens folder (what we write; ``sae_lens.SAE.load_from_disk`` reads it)::

    cfg.json                  architecture "jumprelu", d_in, d_sae, dtype, ..., metadata
    sae_weights.safetensors   W_enc [d_in, d_sae], b_enc [d_sae], W_dec [d_sae, d_in],
                              b_dec [d_in], threshold [d_sae]

``metadata`` holds SAELens's own keys (``hook_name`` = our site, ``model_name`` =
the policy) and ours under ``metadata["eventsae"]`` (k, training info).

dictionary_learning folder (the format the paper's SAEs were published in)::

    ae.pt        state dict: encoder.weight [m, d], encoder.bias [m],
                 decoder.weight [d, m], b_dec [d], k (int), threshold (scalar)
    config.json  {"trainer": {"dict_class": "BatchTopKSAE", "k", "activation_dim",
                  "dict_size", "lm_name", "layer", "submodule_name", ...}}

Both load without the ``sae_lens`` or ``dictionary_learning`` packages.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save

from eventsae.io import atomic_write_bytes, atomic_write_json
from eventsae.sae.model import Activation, BatchTopKSAE

SAELENS_CFG = "cfg.json"
SAELENS_WEIGHTS = "sae_weights.safetensors"
DL_WEIGHTS = "ae.pt"
DL_CONFIG = "config.json"
# Version of SAELens's config layout we write (>= 6 means "no legacy key renaming").
SAELENS_FORMAT_VERSION = "6.0.0"
_SAELENS_KEYS = ("W_enc", "b_enc", "W_dec", "b_dec")
_DL_KEYS = ("encoder.weight", "encoder.bias", "decoder.weight", "b_dec", "k", "threshold")


class SAEFormatError(ValueError):
    """A file or folder that is not a readable SAE (names the file and what is wrong)."""


def save_saelens(sae: BatchTopKSAE, folder: Path) -> Path:
    """Write ``sae`` as a SAELens JumpReLU folder (atomic per file); returns the folder."""
    folder = Path(folder)
    if sae.activation != "jumprelu":
        raise ValueError(f"only threshold (jumprelu) SAEs are saved by eventsae, not {sae.activation!r}")
    meta = dict(sae.metadata)
    ours = {k: v for k, v in meta.items() if k not in ("site", "policy")}
    cfg = {
        "architecture": "jumprelu",
        "d_in": sae.d_in,
        "d_sae": sae.d_sae,
        "dtype": "float32",
        "device": "cpu",
        "apply_b_dec_to_input": sae.apply_b_dec_to_input,
        "normalize_activations": "none",
        "reshape_activations": "none",
        "metadata": {
            "sae_lens_version": SAELENS_FORMAT_VERSION,
            "sae_lens_training_version": SAELENS_FORMAT_VERSION,
            "hook_name": meta.get("site"),
            "model_name": meta.get("policy"),
            "eventsae": {"k": sae.k, **ours},
        },
    }
    tensors = {name: getattr(sae, name).detach().to(torch.float32).contiguous().cpu() for name in (*_SAELENS_KEYS, "threshold")}
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(folder / SAELENS_WEIGHTS, save(tensors))
    atomic_write_json(folder / SAELENS_CFG, cfg)
    return folder


def _read_json(path: Path) -> dict:
    try:
        out = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SAEFormatError(f"{path} cannot be read as JSON: {exc}") from exc
    if not isinstance(out, dict):
        raise SAEFormatError(f"{path} holds {type(out).__name__}, expected a JSON object")
    return out


def _shape_check(path: Path, tensors: dict[str, torch.Tensor], shapes: dict[str, tuple[int, ...]]) -> None:
    for name, want in shapes.items():
        got = tuple(tensors[name].shape)
        if got != want:
            raise SAEFormatError(f"{path}: {name} has shape {got}, expected {want}")


def _finish(sae: BatchTopKSAE, path: Path, site: str | None) -> BatchTopKSAE:
    have = sae.metadata.get("site")
    if site is not None:
        if have is not None and have != site:
            raise SAEFormatError(f"{path} is an SAE for site {have!r}, not {site!r}")
        sae.metadata["site"] = site
    for name, p in sae.named_parameters():
        if not torch.isfinite(p).all():
            raise SAEFormatError(f"{path}: {name} holds NaN or inf")
    return sae.eval()


def load_saelens(folder: Path, *, site: str | None = None) -> BatchTopKSAE:
    """A SAELens folder (cfg.json + sae_weights.safetensors): jumprelu, standard or topk."""
    folder = Path(folder)
    cfg = _read_json(folder / SAELENS_CFG)
    arch = cfg.get("architecture", "standard")
    acts: dict[str, Activation] = {"jumprelu": "jumprelu", "standard": "relu", "topk": "topk"}
    if arch not in acts:
        raise SAEFormatError(f"{folder / SAELENS_CFG}: architecture {arch!r} is not supported (only {', '.join(acts)})")
    norm = cfg.get("normalize_activations", "none")
    if norm not in ("none", None):
        raise SAEFormatError(
            f"{folder / SAELENS_CFG}: normalize_activations={norm!r}; fold the normalisation into the weights first "
            "(only 'none' is supported)"
        )
    if cfg.get("reshape_activations", "none") not in ("none", None):
        raise SAEFormatError(f"{folder / SAELENS_CFG}: reshape_activations={cfg['reshape_activations']!r} is not supported")
    try:
        d_in, d_sae = int(cfg["d_in"]), int(cfg["d_sae"])
    except (KeyError, TypeError, ValueError) as exc:
        raise SAEFormatError(f"{folder / SAELENS_CFG}: needs integer d_in and d_sae ({exc})") from exc
    try:
        w = load_file(str(folder / SAELENS_WEIGHTS), device="cpu")
    except (OSError, SafetensorError) as exc:
        raise SAEFormatError(f"{folder / SAELENS_WEIGHTS} cannot be read: {exc}") from exc
    missing = [n for n in _SAELENS_KEYS if n not in w] + (["threshold"] if arch == "jumprelu" and "threshold" not in w else [])
    if missing:
        raise SAEFormatError(f"{folder / SAELENS_WEIGHTS} lacks {', '.join(missing)}")
    shapes = {"W_enc": (d_in, d_sae), "b_enc": (d_sae,), "W_dec": (d_sae, d_in), "b_dec": (d_in,)}
    if arch == "jumprelu":
        shapes["threshold"] = (d_sae,)
    _shape_check(folder / SAELENS_WEIGHTS, w, shapes)
    meta_in = dict(cfg.get("metadata") or {})
    ours = dict(meta_in.pop("eventsae", None) or {})
    k = ours.pop("k", None) if "k" in ours else cfg.get("k")
    metadata: dict[str, Any] = {
        "format": "saelens",
        "architecture": arch,
        "site": meta_in.get("hook_name"),
        "policy": meta_in.get("model_name"),
        "saelens_metadata": meta_in,
        **ours,
    }
    sae = BatchTopKSAE(d_in, d_sae, None if k is None else int(k), activation=acts[arch],
                       apply_b_dec_to_input=bool(cfg.get("apply_b_dec_to_input", True)), metadata=metadata)
    with torch.no_grad():
        for name in _SAELENS_KEYS:
            getattr(sae, name).copy_(w[name].to(torch.float32))
        if arch == "jumprelu":
            sae.threshold.copy_(w["threshold"].to(torch.float32))
        if arch == "topk" and cfg.get("rescale_acts_by_decoder_norm"):
            # Fold the decoder norms so that W_dec rows are unit norm and the top-k picks the same features.
            norms = sae.W_dec.norm(dim=1).clamp_min(1e-12)
            sae.W_enc.mul_(norms)
            sae.b_enc.mul_(norms)
            sae.W_dec.div_(norms[:, None])
    return _finish(sae, folder, site)


def load_dictionary_learning(folder: Path, *, site: str | None = None) -> BatchTopKSAE:
    """A dictionary_learning BatchTopK folder (ae.pt + config.json), without that package."""
    folder = Path(folder)
    cfg = _read_json(folder / DL_CONFIG)
    trainer = cfg.get("trainer") or {}
    dict_class = trainer.get("dict_class", "BatchTopKSAE")
    if dict_class != "BatchTopKSAE":
        raise SAEFormatError(f"{folder / DL_CONFIG}: dict_class {dict_class!r} is not supported (only BatchTopKSAE)")
    try:
        sd = torch.load(folder / DL_WEIGHTS, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a damaged or non-tensor pickle
        raise SAEFormatError(f"{folder / DL_WEIGHTS} cannot be read as a tensor state dict: {exc}") from exc
    if not isinstance(sd, dict):
        raise SAEFormatError(f"{folder / DL_WEIGHTS} holds {type(sd).__name__}, expected a state dict")
    missing = [n for n in _DL_KEYS if n not in sd]
    if missing:
        raise SAEFormatError(f"{folder / DL_WEIGHTS} lacks {', '.join(missing)}")
    d_sae, d_in = (int(s) for s in sd["encoder.weight"].shape)
    _shape_check(folder / DL_WEIGHTS, sd, {"encoder.bias": (d_sae,), "decoder.weight": (d_in, d_sae), "b_dec": (d_in,)})
    for key, have in (("activation_dim", d_in), ("dict_size", d_sae)):
        if key in trainer and int(trainer[key]) != have:
            raise SAEFormatError(f"{folder}: config.json says {key}={trainer[key]}, ae.pt has {have}")
    k = int(torch.as_tensor(sd["k"]).item())
    if "k" in trainer and int(trainer["k"]) != k:
        raise SAEFormatError(f"{folder}: config.json says k={trainer['k']}, ae.pt has k={k}")
    threshold = float(torch.as_tensor(sd["threshold"]).item())
    if threshold < 0:
        raise SAEFormatError(
            f"{folder / DL_WEIGHTS}: threshold {threshold} < 0 means no inference threshold was learned "
            "(trained fewer steps than threshold_start_step); it cannot encode per example"
        )
    metadata: dict[str, Any] = {
        "format": "dictionary_learning",
        "site": trainer.get("site"),
        "policy": trainer.get("lm_name"),
        "layer": trainer.get("layer"),
        "submodule_name": trainer.get("submodule_name"),
        "trainer": trainer,
    }
    sae = BatchTopKSAE(d_in, d_sae, k, metadata=metadata)
    with torch.no_grad():
        sae.W_enc.copy_(sd["encoder.weight"].to(torch.float32).T)
        sae.b_enc.copy_(sd["encoder.bias"].to(torch.float32))
        sae.W_dec.copy_(sd["decoder.weight"].to(torch.float32).T)
        sae.b_dec.copy_(sd["b_dec"].to(torch.float32))
        sae.threshold.fill_(threshold)
    return _finish(sae, folder, site)


def load_sae(path: Path | str, *, site: str | None = None) -> BatchTopKSAE:
    """Load an SAE folder: SAELens (cfg.json + sae_weights.safetensors; ours, e.g.
    ``<run>/sae/<site>``, or trained elsewhere) or dictionary_learning (ae.pt +
    config.json). ``path`` may also name one of those files. ``site`` sets the
    site when the file does not name one, and must match when it does."""
    path = Path(path)
    if path.is_file():
        path = path.parent
    if not path.is_dir():
        raise SAEFormatError(f"{path} does not exist")
    if (path / SAELENS_CFG).exists() and (path / SAELENS_WEIGHTS).exists():
        return load_saelens(path, site=site)
    if (path / DL_WEIGHTS).exists() and (path / DL_CONFIG).exists():
        return load_dictionary_learning(path, site=site)
    raise SAEFormatError(
        f"{path} is not an SAE folder: expected {SAELENS_CFG} + {SAELENS_WEIGHTS} (SAELens) "
        f"or {DL_WEIGHTS} + {DL_CONFIG} (dictionary_learning)"
    )
