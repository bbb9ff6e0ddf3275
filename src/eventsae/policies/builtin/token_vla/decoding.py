"""A lean greedy-decode path through the token VLA's Llama decoder.

``LlamaForCausalLM.forward`` costs about 3 ms of Python per call on a 4-layer, d = 128
decoder (mask building, cache objects, output capture), three times the arithmetic it
runs; the token VLA makes ``action_dim`` such calls per env step. :class:`DecodingLayer`
is a ``LlamaDecoderLayer`` (same children, same weights, same module path) whose forward
takes a ``decode=DecodeStep`` keyword: then it runs the block with plain tensor
operations and keeps the keys and values in a :class:`DecodeCache`; without it, it is
the Hugging Face layer (training runs that path). Either way it is called as a module,
so the site hooks on the layer (``hook_resid_post``) and on its ``mlp``
(``hook_mlp_out``) fire exactly as before.

The operations follow ``LlamaDecoderLayer`` / ``LlamaAttention`` / SDPA step by step, so
the hidden states match the Hugging Face path to float32 rounding (tested:
``tests/policies/test_token_vla_decoding.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn
from transformers.models.llama.modeling_llama import LlamaDecoderLayer, LlamaModel, LlamaRMSNorm


@dataclass
class DecodeCache:
    """Keys and values of one decode: per layer [B, H_kv, T, head_dim], T = positions so far."""

    keys: dict[int, torch.Tensor] = field(default_factory=dict)
    values: dict[int, torch.Tensor] = field(default_factory=dict)

    def extend(self, layer: int, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if layer in self.keys:
            k = torch.cat([self.keys[layer], k], dim=2)
            v = torch.cat([self.values[layer], v], dim=2)
        self.keys[layer], self.values[layer] = k, v
        return k, v


@dataclass
class DecodeStep:
    """One forward call of the decode: rotary cos/sin [B, 1, S, head_dim], the cache, the first position."""

    cos: torch.Tensor
    sin: torch.Tensor
    cache: DecodeCache
    start: int


def _rms_norm(norm: LlamaRMSNorm, x: torch.Tensor) -> torch.Tensor:
    """``LlamaRMSNorm`` on float32 inputs: x * rsqrt(mean(x^2) + eps) * weight."""
    return norm.weight * (x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + norm.variance_epsilon))


def _rotate_half(x: torch.Tensor) -> torch.Tensor:
    half = x.shape[-1] // 2
    return torch.cat((-x[..., half:], x[..., :half]), dim=-1)


class DecodingLayer(LlamaDecoderLayer):
    """A Llama decoder layer with the lean decode path (module docstring)."""

    def __init__(self, config, layer_idx: int):
        super().__init__(config, layer_idx)
        self.layer_idx = layer_idx

    def forward(self, hidden_states: torch.Tensor, *args, decode: DecodeStep | None = None, **kwargs):
        if decode is None:
            return super().forward(hidden_states, *args, **kwargs)
        return self._decode(hidden_states, decode)

    def _decode(self, h: torch.Tensor, step: DecodeStep) -> torch.Tensor:
        """[B, S, d] -> [B, S, d]: the block on S new positions after ``step.start`` cached ones."""
        if h.dtype != torch.float32:
            raise TypeError(f"the decode path runs float32 hidden states, got {h.dtype}")
        attn = self.self_attn
        B, S, _ = h.shape
        if S > 1 and step.start:
            raise ValueError("the decode path takes several positions only as the first call (the prefix)")
        x = _rms_norm(self.input_layernorm, h)
        shape = (B, S, -1, attn.head_dim)
        q = F.linear(x, attn.q_proj.weight, attn.q_proj.bias).view(shape).transpose(1, 2)
        k = F.linear(x, attn.k_proj.weight, attn.k_proj.bias).view(shape).transpose(1, 2)
        v = F.linear(x, attn.v_proj.weight, attn.v_proj.bias).view(shape).transpose(1, 2)
        q = q * step.cos + _rotate_half(q) * step.sin
        k = k * step.cos + _rotate_half(k) * step.sin
        k, v = step.cache.extend(self.layer_idx, k, v)
        groups = attn.num_key_value_groups
        if groups > 1:  # as transformers' sdpa_attention_forward without a mask: GQA inside SDPA
            out = F.scaled_dot_product_attention(q, k, v, is_causal=S > 1, scale=attn.scaling, enable_gqa=True)
        else:
            out = F.scaled_dot_product_attention(q, k, v, is_causal=S > 1, scale=attn.scaling)
        out = out.transpose(1, 2).reshape(B, S, -1)
        h = h + F.linear(out, attn.o_proj.weight, attn.o_proj.bias)
        return h + self.mlp(_rms_norm(self.post_attention_layernorm, h))


def use_decoding_layers(model: LlamaModel) -> None:
    """Replace ``model.layers`` by :class:`DecodingLayer` s holding the same weights (paths unchanged)."""
    layers = []
    for i, old in enumerate(model.layers):
        new = DecodingLayer(model.config, i)
        new.load_state_dict(old.state_dict())
        layers.append(new)
    model.layers = nn.ModuleList(layers)


def decode_call(model: LlamaModel, embeds: torch.Tensor, cache: DecodeCache, start: int) -> torch.Tensor:
    """Final-normed hidden state of the last position [B, 1, d] after running ``embeds`` [B, S, d] from ``start``.

    The final norm (and the head after it) get [B, 1, d], sequence axis kept, so hooks written for the
    Hugging Face forward's [B, S, d] (reading position -1) see the same row."""
    S = embeds.shape[1]
    position_ids = torch.arange(start, start + S)[None]
    cos, sin = model.rotary_emb(embeds, position_ids)
    step = DecodeStep(cos[:, None], sin[:, None], cache, start)
    h = embeds
    for layer in model.layers:
        h = layer(h, decode=step)
    return model.norm(h[:, -1:])
