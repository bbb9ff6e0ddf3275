"""Pieces shared by the built-in VLAs: instruction tokenizer, image stem, state scaling, training batches."""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import torch
from tokenizers import Tokenizer, models, normalizers, pre_tokenizers
from torch import nn

PAD, UNK = "[PAD]", "[UNK]"


def build_instruction_tokenizer(instructions: list[str]) -> Tokenizer:
    """A word-level tokenizer whose vocabulary is the words of ``instructions``."""
    words = sorted({w for s in instructions for w in re.findall(r"[a-z0-9]+|[^\sa-z0-9]", s.lower())})
    vocab = {PAD: 0, UNK: 1, **{w: i + 2 for i, w in enumerate(words)}}
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token=UNK))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.Whitespace()])
    return tok


def encode_instructions(tok: Tokenizer, instructions: list[str], length: int) -> torch.Tensor:
    """Token ids [B, length], right-padded with PAD (and truncated)."""
    out = np.zeros((len(instructions), length), dtype=np.int64)
    for i, enc in enumerate(tok.encode_batch(instructions)):
        ids = enc.ids[:length]
        out[i, : len(ids)] = ids
    return torch.from_numpy(out)


class ImageStem(nn.Module):
    """Conv stem: uint8 images [B, H, W, 3] -> patch tokens [B, (H/16)*(W/16), d]."""

    def __init__(self, d_model: int, image_size: int = 64, channels: tuple[int, ...] = (32, 64, 96)):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GroupNorm(8, c), nn.GELU()]
            c_in = c
        layers += [nn.Conv2d(c_in, d_model, 3, stride=2, padding=1)]
        self.net = nn.Sequential(*layers)
        self.grid = image_size // 16
        self.pos = nn.Parameter(torch.zeros(1, self.grid * self.grid, d_model))
        nn.init.normal_(self.pos, std=0.02)

    @property
    def n_tokens(self) -> int:
        return self.grid * self.grid

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).float().div(255.0).sub(0.5)
        x = x.contiguous(memory_format=torch.channels_last)
        f = self.net(x)  # [B, d, g, g]
        return f.flatten(2).transpose(1, 2) + self.pos


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Random translation augmentation of uint8 images [B, H, W, 3] by up to ``pad`` pixels."""
    if pad <= 0:
        return images
    B, H, W, C = images.shape
    padded = torch.nn.functional.pad(images.permute(0, 3, 1, 2).float(), (pad, pad, pad, pad), mode="replicate")
    dx = torch.randint(0, 2 * pad + 1, (B,), generator=generator)
    dy = torch.randint(0, 2 * pad + 1, (B,), generator=generator)
    rows = (torch.arange(H)[None, :] + dy[:, None])  # [B, H]
    cols = (torch.arange(W)[None, :] + dx[:, None])  # [B, W]
    out = padded[torch.arange(B)[:, None, None, None], torch.arange(C)[None, :, None, None], rows[:, None, :, None], cols[:, None, None, :]]
    return out.permute(0, 2, 3, 1).to(images.dtype)


class StateScaler:
    """Maps raw state vectors to [-1, 1] per dimension with ranges fitted on demonstrations."""

    def __init__(self, low: np.ndarray, high: np.ndarray):
        self.low = np.asarray(low, np.float32)
        self.high = np.asarray(high, np.float32)

    @classmethod
    def fit(cls, states: np.ndarray, margin: float = 0.05) -> "StateScaler":
        lo, hi = states.min(0), states.max(0)
        span = np.maximum(hi - lo, 1e-3)
        return cls(lo - margin * span, hi + margin * span)

    def __call__(self, states: np.ndarray) -> np.ndarray:
        s = 2.0 * (np.asarray(states, np.float32) - self.low) / (self.high - self.low) - 1.0
        return np.clip(s, -1.0, 1.0)

    def to_dict(self) -> dict:
        return {"low": self.low.tolist(), "high": self.high.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "StateScaler":
        return cls(np.array(d["low"]), np.array(d["high"]))


def discretise(x: np.ndarray | torch.Tensor, bins: int = 256) -> torch.Tensor:
    """Values in [-1, 1] -> integer bins in [0, bins)."""
    x = torch.as_tensor(x, dtype=torch.float32).clamp(-1.0, 1.0)
    return ((x + 1.0) * 0.5 * bins).long().clamp_(0, bins - 1)


def bin_centres(bins: int = 256) -> torch.Tensor:
    return (torch.arange(bins, dtype=torch.float32) + 0.5) / bins * 2.0 - 1.0


@dataclass
class ImitationBatch:
    """One behaviour-cloning batch of B demonstration steps (see :mod:`eventsae.policies.builtin.train`)."""

    images: torch.Tensor  # uint8 [B, H, W, 3], augmented
    text_ids: torch.Tensor  # int64 [B, text_len]
    state: torch.Tensor  # float32 [B, state_dim], scaled to [-1, 1]
    actions: torch.Tensor  # float32 [B, action_dim] in [-1, 1]: the expert's action at the step
    action_chunks: torch.Tensor  # float32 [B, action_chunk_len, action_dim]: it and the next ones of its episode
