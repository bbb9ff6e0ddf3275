"""pi0.5-like flow-matching VLA.

The prefix backbone (Gemma) runs once per action chunk over
[16 image patch tokens][text_len instruction tokens][state_dim discretised state tokens]
and leaves its KV cache. The action expert (a smaller Gemma with the same layer count,
head size and KV heads) reads that cache layer by layer while it denoises a chunk of
``chunk_len`` actions in ``denoise_steps`` Euler steps of the flow x_t = t*eps + (1-t)*a
(velocity eps - a, integrated from t = 1 to 0). The first ``execute_steps`` actions of
a chunk run open-loop. Module paths follow openpi/LeRobot:
``paligemma_with_expert.paligemma.layers.<L>`` and ``paligemma_with_expert.gemma_expert.layers.<L>``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import torch
from torch import nn
from transformers import GemmaConfig, GemmaModel

from eventsae.policies.base import Policy, register_policy
from eventsae.policies.builtin.common import ImageStem, ImitationBatch, bin_centres, discretise, encode_instructions
from eventsae.policies.builtin.flow_vla.configuration import FlowVLAConfig
from eventsae.rollout_loop import take_rows
from eventsae.sites import ForwardInfo, row_steps

if TYPE_CHECKING:
    from eventsae.policies.builtin.train import TrainConfig


STATE_FOURIER_FREQS = 16


def value_features(v: torch.Tensor, n_freqs: int = STATE_FOURIER_FREQS) -> torch.Tensor:
    """Fourier features of values in [-1, 1]: [...] -> [..., 2 * n_freqs + 1].

    Frequencies are geometric from 1/2 to 64 cycles over [-1, 1], so the highest resolves one
    bin of 256 and the lowest keeps the map monotone over the whole range.
    """
    freqs = torch.logspace(math.log10(0.5), math.log10(64.0), n_freqs)
    ang = v[..., None] * freqs * math.pi
    return torch.cat([v[..., None], ang.sin(), ang.cos()], dim=-1)


def time_features(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal features of flow time t [B] -> [B, dim]."""
    half = dim // 2
    freqs = torch.exp(torch.linspace(0, math.log(1000.0), half))
    ang = t[:, None] * freqs[None] * 2 * math.pi
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


class PaliGemmaWithExpert(nn.Module):
    def __init__(self, c: FlowVLAConfig, vocab: int):
        super().__init__()
        common: dict[str, Any] = dict(num_hidden_layers=c.n_layers, num_key_value_heads=c.n_kv_heads, head_dim=c.head_dim,
                                      max_position_embeddings=256, rms_norm_eps=1e-6, attention_dropout=0.0,
                                      bos_token_id=None, eos_token_id=None, pad_token_id=None)
        self.paligemma = GemmaModel(GemmaConfig(vocab_size=vocab, hidden_size=c.d_model, intermediate_size=c.d_ff,
                                                num_attention_heads=c.n_heads, **common))
        self.gemma_expert = GemmaModel(GemmaConfig(vocab_size=2, hidden_size=c.flow.expert_d_model,
                                                   intermediate_size=c.flow.expert_d_ff,
                                                   num_attention_heads=c.flow.expert_heads, **common))


@register_policy("flow", config=FlowVLAConfig)
class FlowVLA(Policy):
    streams = ("backbone", "expert")
    config: FlowVLAConfig  # narrows Policy.config for the checker (set in Policy.__init__)

    def __init__(self, config: FlowVLAConfig, tokenizer, scaler, instructions):
        super().__init__(config, tokenizer, scaler, instructions)
        c = config
        self.n_text_vocab = tokenizer.get_vocab_size()
        self.vision = ImageStem(c.d_model, c.image_size)
        self.paligemma_with_expert = PaliGemmaWithExpert(c, self.n_text_vocab + c.state_bins)
        de = c.flow.expert_d_model
        self.action_in_proj = nn.Linear(c.action_dim, de)
        self.time_mlp = nn.Sequential(nn.Linear(de, de), nn.SiLU(), nn.Linear(de, de))
        self.action_pos = nn.Parameter(torch.zeros(1, c.flow.chunk_len, de))
        nn.init.normal_(self.action_pos, std=0.02)
        self.action_out_proj = nn.Linear(de, c.action_dim)
        if c.flow.state_to_expert:
            self.expert_state_proj = nn.Linear(c.state_dim, de)
        # State tokens share the bin vocabulary across dimensions; this embedding says which
        # dimension a token encodes (rotary positions alone are relative).
        self.state_pos = nn.Parameter(torch.zeros(1, c.state_dim, c.d_model))
        nn.init.normal_(self.state_pos, std=0.02)
        if c.state_token_embedding == "fourier":
            self.state_value_embed = nn.Linear(2 * STATE_FOURIER_FREQS + 1, c.d_model)
        kinds = ["image"] * self.vision.n_tokens + ["text"] * c.text_len + ["state"] * c.state_dim
        self.prefix_kinds = np.array(kinds)
        self._queues: dict[int, list[np.ndarray]] = {}
        self._gens: dict[int, torch.Generator] = {}

    def layer_paths(self, stream: str) -> str:
        return {"backbone": "paligemma_with_expert.paligemma.layers",
                "expert": "paligemma_with_expert.gemma_expert.layers"}[stream]

    def n_layers(self, stream: str) -> int:
        # The last prefix block's output is discarded after the KV cache is built, so an
        # edit there cannot reach the actions: it is not offered as a site.
        return self.config.n_layers - 1 if stream == "backbone" else self.config.n_layers

    def stream_dim(self, stream: str) -> int:
        return self.config.d_model if stream == "backbone" else self.config.flow.expert_d_model

    @property
    def prefix_len(self) -> int:
        return len(self.prefix_kinds)

    def embed_prefix(self, images, text_ids, state) -> torch.Tensor:
        """[B, prefix_len, d] from images uint8 [B,H,W,3], text ids [B, text_len], scaled state [B, state_dim]."""
        emb = self.paligemma_with_expert.paligemma.embed_tokens
        bins = discretise(state, self.config.state_bins)  # [B, state_dim]
        if self.config.state_token_embedding == "fourier":
            state_emb = self.state_value_embed(value_features(bin_centres(self.config.state_bins)[bins]))
        else:
            state_emb = emb(bins + self.n_text_vocab)
        return torch.cat([self.vision(images), emb(text_ids), state_emb + self.state_pos], dim=1)

    def prefix_cache(self, prefix: torch.Tensor):
        out = self.paligemma_with_expert.paligemma(inputs_embeds=prefix, use_cache=True)
        return out.cache if hasattr(out, "cache") else out.past_key_values

    def expert_output(self, x_t: torch.Tensor, t: torch.Tensor, cache, state: torch.Tensor | None = None) -> torch.Tensor:
        """The expert head's output [B, H, A] for noisy chunk x_t [B, H, A] at flow time t [B]
        (``state`` [B, state_dim], scaled, when the config feeds it to the expert)."""
        de = self.config.flow.expert_d_model
        h = self.action_in_proj(x_t) + self.time_mlp(time_features(t, de))[:, None] + self.action_pos[:, : x_t.shape[1]]
        if self.config.flow.state_to_expert:
            if state is None:
                raise ValueError("this flow VLA feeds the state to its action expert: pass state")
            h = h + self.expert_state_proj(state.float())[:, None]
        out = self.paligemma_with_expert.gemma_expert(inputs_embeds=h, cache=cache, use_cache=True)
        return self.action_out_proj(out.last_hidden_state)

    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, cache, state: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted velocity d x_t / d t [B, H, A] (eps - a for the path x_t = t eps + (1 - t) a)."""
        out = self.expert_output(x_t, t, cache, state)
        if self.config.flow.prediction == "velocity":
            return out
        return (x_t - out) / t[:, None, None].clamp_min(1e-3)

    def training_loss(self, images, text_ids, state, chunks, generator=None) -> torch.Tensor:
        """Flow-matching loss for target chunks [B, H, A]."""
        B = chunks.shape[0]
        cache = self.prefix_cache(self.embed_prefix(images, text_ids, state))
        t = torch.distributions.Beta(1.5, 1.0).sample((B,)) * 0.999 + 0.001
        eps = torch.randn(chunks.shape, generator=generator)
        x_t = t[:, None, None] * eps + (1 - t[:, None, None]) * chunks
        out = self.expert_output(x_t, t, cache, state)
        target = eps - chunks if self.config.flow.prediction == "velocity" else chunks
        return torch.nn.functional.mse_loss(out, target)

    def imitation_loss(self, batch: ImitationBatch, train: TrainConfig, generator: torch.Generator) -> torch.Tensor:
        """Flow-matching loss on the batch's action chunks."""
        return self.training_loss(batch.images, batch.text_ids, batch.state, batch.action_chunks, generator=generator)

    @property
    def action_horizon(self) -> int:
        """The first ``execute_steps`` actions of each sampled chunk run open-loop."""
        return self.config.flow.execute_steps

    def reset(self, n: int, seeds: Sequence[int] | None = None) -> None:
        self._queues = {i: [] for i in range(n)}
        seeds = list(range(n)) if seeds is None else list(seeds)
        self._gens = {i: torch.Generator().manual_seed(int(s) + 7919) for i, s in enumerate(seeds)}

    @torch.inference_mode()
    def sample_chunks(self, obs, slots: np.ndarray) -> np.ndarray:
        """Denoise one chunk per row -> float32 [B, chunk_len, action_dim]."""
        c = self.config
        B = len(slots)
        images = torch.from_numpy(np.ascontiguousarray(obs.image))
        text = encode_instructions(self.tokenizer, list(obs.instruction), c.text_len)
        step, steps = int(obs.step), row_steps(obs)  # steps: each row's, when a served batch's rows differ
        H, N = c.flow.chunk_len, c.flow.denoise_steps
        # No backbone token predicts an action directly (the expert reads the prefix's KV cache).
        self._info["backbone"] = ForwardInfo("backbone", step, 0, self.prefix_kinds, np.full(self.prefix_len, -1), slots,
                                             predicts_action=np.zeros(self.prefix_len, dtype=bool), row_steps=steps)
        try:
            state = self.state_tensor(obs)
            cache = self.prefix_cache(self.embed_prefix(images, text, state))
            P = self.prefix_len
            noise = [torch.randn((H, c.action_dim), generator=self._gens.setdefault(int(s), torch.Generator().manual_seed(int(s) + 7919)))
                     for s in slots]
            x = torch.stack(noise)
            kinds, offsets = np.array(["action"] * H), np.arange(H)
            for k in range(N):
                t = torch.full((B,), 1.0 - k / N)
                self._info["expert"] = ForwardInfo("expert", step, 0, kinds, offsets, slots, denoise_step=k,
                                                   token_positions=np.arange(P, P + H), predicts_action=np.ones(H, dtype=bool),
                                                   row_steps=steps)
                v = self.velocity(x, t, cache, state)
                cache.crop(-H)  # drop the chunk tokens, keep the prefix
                x = x - v / N
        finally:
            self._info.pop("backbone", None)
            self._info.pop("expert", None)
        return x.clamp(-1, 1).numpy().astype(np.float32)

    def act(self, obs, slots: np.ndarray | None = None) -> np.ndarray:
        B = len(obs.instruction)
        slots = np.arange(B) if slots is None else np.asarray(slots)
        need = [i for i, s in enumerate(slots) if not self._queues.get(int(s))]
        if need:
            sub = take_rows(obs, need)
            chunks = self.sample_chunks(sub, slots[need])
            for row, s in zip(need, slots[need]):
                self._queues[int(s)] = list(chunks[need.index(row)][: self.config.flow.execute_steps])
        return np.stack([self._queues[int(s)].pop(0) for s in slots]).astype(np.float32)

