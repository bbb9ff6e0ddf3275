"""Typed SAE training configuration and the rules that fill its defaults.

The paper's settings (``tab:hparams-sae``) are for 1e8-row activation sets of
d = 1024..4096. The embedded default records d = 64..256 and ~1e5..1e6 rows, so
fields left at ``None`` are derived from the store by :func:`resolve_config`:

==================  =========================================================
field               rule when left unset
==================  =========================================================
k                   64 (paper) when d >= 1024, else max(8, d // 16)
d_sae               paper size at d >= 1024 (8x for a token-VLA backbone, 1x for
                    the flow VLA's backbone and expert); 8x below (small d
                    leaves no room for a sparse code in a 1x dictionary)
batch_size          clamp(n_train // 256, 1024, 40000)  (paper: 40000)
steps               clamp(ceil(epochs * n_train / batch_size), 200, paper steps)
                    with epochs = 10 (paper: 4k token VLA, 10k flow VLA)
warmup_steps        min(1000, steps // 4)  (paper: 1000 of 4k / 10k)
lr                  d < 1024: 4e-3 (normalised units, E||x||^2 = d), whatever
                    the batch, steps and dictionary size (docs/sae.md has the
                    sweep, benchmarks/sweep_sae_lr.py reproduces it);
                    d >= 1024: paper lr * sqrt(paper rows / rows this run sees),
                    rows = batch_size * steps, at most 5e-3; the paper lr at
                    paper scale
dead_window_tokens  min(10M, max(4 * batch_size, n_train // 2))  (paper: 10M)
==================  =========================================================
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from eventsae.limits import MAX_D_SAE, MAX_K

PAPER_BATCH = 40_000
PAPER_DEAD_WINDOW = 10_000_000

# Per-stream settings of tab:hparams-sae.
PRESETS: dict[str, dict] = {
    "openvla": {"lr": 5e-5, "steps": 4000, "expansion": 8},
    "pi05_backbone": {"lr": 1e-4, "steps": 10_000, "expansion": 1},
    "pi05_expert": {"lr": 1e-4, "steps": 10_000, "expansion": 1},
}
SMALL_D = 1024
SMALL_EXPANSION = 8
# Adam lr at d < SMALL_D in normalised units (E||x||^2 = d), from the planted-dictionary sweep of
# benchmarks/sweep_sae_lr.py (4e-3 and 8e-3 alike on every shape, 2e-3 and below worse on some); see docs/sae.md.
SMALL_D_LR = 4e-3
# Adam lr ceiling of the sqrt rule (d >= SMALL_D runs on less than paper-size data).
MAX_SMALL_LR = 5e-3


class SAEConfigError(ValueError):
    """An SAE configuration that cannot be trained (k >= d_sae, bad sizes, ...)."""


class SAETrainConfig(BaseModel):
    """Settings of one BatchTopK SAE training run. ``None`` means "derive from the store"."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    preset: Literal["auto", "openvla", "pi05_backbone", "pi05_expert"] = "auto"
    d_sae: int | None = Field(default=None, gt=0, le=MAX_D_SAE)
    k: int | None = Field(default=None, gt=0, le=MAX_K)
    batch_size: int | None = Field(default=None, gt=0, le=1 << 20)
    steps: int | None = Field(default=None, gt=0)
    epochs: float = Field(default=10.0, gt=0)
    lr: float | None = Field(default=None, gt=0)
    warmup_steps: int | None = Field(default=None, ge=0)
    decay_start: float = Field(default=0.8, ge=0, le=1, description="fraction of training after which the lr decays linearly to 0")
    adam_betas: tuple[float, float] = (0.9, 0.999)
    grad_clip: float | None = Field(default=1.0, gt=0)
    aux_coef: float = Field(default=1 / 32, ge=0, description="lambda_aux; 0 switches AuxK off")
    k_aux: int | None = Field(default=None, gt=0, description="cap on dead latents used by AuxK (default d/2)")
    dead_window_tokens: int | None = Field(default=None, gt=0)
    threshold_beta: float = Field(default=0.99, gt=0, lt=1, description="EMA factor of the inference threshold")
    threshold_start: int | None = Field(default=None, ge=0, description="step the threshold EMA starts (default: warmup_steps)")
    token_kind: Literal["image", "text", "state", "action", "predicts_action"] | None = None
    eval_fraction: float = Field(default=0.1, gt=0, lt=1, description="fraction of episodes held out for evaluation")
    max_eval_rows: int = Field(default=200_000, gt=0, description="cap on the evaluation rows and on the calibration rows (a sample of training rows)")
    norm_sample_rows: int = Field(default=65_536, gt=0, description="rows used for the normalisation scale and b_dec init")
    block_rows: int | None = Field(default=None, gt=0, description="rows read at once, rounded to the store's chunks (default: one chunk)")
    shuffle_bytes: int = Field(default=256 * 2**20, gt=0, description="size of the in-memory shuffle buffer")
    checkpoint_every: int | None = Field(default=None, gt=0, description="steps between checkpoints (default: steps // 20, >= 10)")
    log_every: int | None = Field(default=None, gt=0)
    seed: int = Field(default=0, ge=0)
    threads: int | None = Field(default=None, gt=0)
    device: str | None = Field(default=None, pattern=r"^(auto|cpu|cuda(:\d+)?)$", description=(
        "where the SAE trains: cuda, cuda:<i>, cpu or auto (None: auto, CUDA when torch sees one); not part of the "
        "SAE's identity (a checkpoint resumes on any device); the threshold calibration and diagnostics at the end run there too"))


class ResolvedSAEConfig(BaseModel):
    """Every field of :class:`SAETrainConfig` filled in for one site."""

    model_config = ConfigDict(extra="forbid")

    site: str
    preset: str
    d_in: int
    d_sae: int
    k: int
    batch_size: int
    steps: int
    lr: float
    warmup_steps: int
    decay_start_step: int
    adam_betas: tuple[float, float]
    grad_clip: float | None
    aux_coef: float
    k_aux: int
    dead_window_tokens: int
    threshold_beta: float
    threshold_start: int
    token_kind: str | None
    eval_fraction: float
    max_eval_rows: int
    norm_sample_rows: int
    block_rows: int | None
    shuffle_bytes: int
    checkpoint_every: int
    log_every: int
    seed: int


def pick_preset(site: str, policy: str | None, preset: str) -> str:
    """Map a site (and the recorded policy's name) to a row of tab:hparams-sae."""
    if preset != "auto":
        return preset
    stream = site.split(".", 1)[0]
    if stream == "expert":
        return "pi05_expert"
    name = (policy or "").lower()
    if stream == "backbone" and not any(s in name for s in ("flow", "pi0", "smolvla")):
        return "openvla"
    return "pi05_backbone"


def resolve_config(cfg: SAETrainConfig, *, site: str, d_in: int, n_train: int, policy: str | None = None) -> ResolvedSAEConfig:
    """Fill the derived defaults (module docstring) for a site with ``n_train`` training rows."""
    if n_train <= 0:
        raise SAEConfigError(f"site {site}: no training rows")
    preset = pick_preset(site, policy, cfg.preset)
    p = PRESETS[preset]
    k = cfg.k if cfg.k is not None else (64 if d_in >= SMALL_D else max(8, d_in // 16))
    expansion = p["expansion"] if d_in >= SMALL_D else SMALL_EXPANSION
    d_sae = cfg.d_sae if cfg.d_sae is not None else int(expansion * d_in)
    if k >= d_sae:
        raise SAEConfigError(f"site {site}: k = {k} must be smaller than the dictionary size d_sae = {d_sae}")
    batch = cfg.batch_size if cfg.batch_size is not None else int(min(PAPER_BATCH, max(1024, n_train // 256)))
    steps = cfg.steps if cfg.steps is not None else int(min(p["steps"], max(200, math.ceil(cfg.epochs * n_train / batch))))
    warmup = cfg.warmup_steps if cfg.warmup_steps is not None else min(1000, steps // 4)
    if warmup >= steps:
        raise SAEConfigError(f"site {site}: warmup_steps = {warmup} must be smaller than steps = {steps}")
    if cfg.lr is not None:
        lr = cfg.lr
    elif d_in < SMALL_D:
        lr = SMALL_D_LR
    else:  # sqrt batch-size scaling times sqrt shortfall in steps: the paper lr at paper scale
        lr = max(p["lr"], min(MAX_SMALL_LR, p["lr"] * math.sqrt(PAPER_BATCH * p["steps"] / (batch * steps))))
    dead = cfg.dead_window_tokens if cfg.dead_window_tokens is not None else int(min(PAPER_DEAD_WINDOW, max(4 * batch, n_train // 2)))
    k_aux = cfg.k_aux if cfg.k_aux is not None else max(1, d_in // 2)
    return ResolvedSAEConfig(
        site=site,
        preset=preset,
        d_in=d_in,
        d_sae=d_sae,
        k=k,
        batch_size=batch,
        steps=steps,
        lr=lr,
        warmup_steps=warmup,
        decay_start_step=max(warmup, int(cfg.decay_start * steps)),
        adam_betas=cfg.adam_betas,
        grad_clip=cfg.grad_clip,
        aux_coef=cfg.aux_coef,
        k_aux=k_aux,
        dead_window_tokens=dead,
        threshold_beta=cfg.threshold_beta,
        threshold_start=cfg.threshold_start if cfg.threshold_start is not None else warmup,
        token_kind=cfg.token_kind,
        eval_fraction=cfg.eval_fraction,
        max_eval_rows=cfg.max_eval_rows,
        norm_sample_rows=cfg.norm_sample_rows,
        block_rows=cfg.block_rows,
        shuffle_bytes=cfg.shuffle_bytes,
        checkpoint_every=cfg.checkpoint_every if cfg.checkpoint_every is not None else max(10, steps // 20),
        log_every=cfg.log_every if cfg.log_every is not None else max(1, min(50, steps // 100)),
        seed=cfg.seed,
    )
