"""OpenVLA-like token VLA.

Sequence of one forward: [16 image patch tokens][text_len instruction tokens][1 state token]
then the action tokens. Actions are 4 discrete tokens (256 bins over [-1, 1] per
dimension), decoded greedily one token per forward call with a KV cache:
call 0 runs the prefix and predicts action token 0; call j (1..3) feeds action token j-1
and predicts token j. Module paths follow OpenVLA: ``language_model.model.layers.<L>``.
Acting runs the decoder through :mod:`eventsae.policies.builtin.token_vla.decoding` (the same layers
and weights without the Hugging Face forward's per-call overhead); training runs the
Hugging Face forward.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn
from transformers import LlamaConfig, LlamaForCausalLM

from eventsae.policies.base import Policy, register_policy
from eventsae.policies.builtin.common import ImageStem, ImitationBatch, bin_centres, discretise, encode_instructions
from eventsae.policies.builtin.token_vla.configuration import TokenVLAConfig
from eventsae.policies.builtin.token_vla.decoding import DecodeCache, decode_call, use_decoding_layers
from eventsae.sites import ForwardInfo, row_steps

if TYPE_CHECKING:
    from eventsae.policies.builtin.train import TrainConfig


def soft_bin_targets(bins: torch.Tensor, n_bins: int, sigma: float) -> torch.Tensor:
    """Gaussian-smoothed one-hot targets [..., n_bins] centred on integer ``bins``."""
    grid = torch.arange(n_bins, dtype=torch.float32)
    w = torch.exp(-0.5 * ((grid - bins[..., None].float()) / max(sigma, 1e-3)) ** 2)
    return w / w.sum(-1, keepdim=True)


@register_policy("token", config=TokenVLAConfig)
class TokenVLA(Policy):
    streams = ("backbone",)
    centres: torch.Tensor  # a buffer (register_buffer in __init__); nn.Module's __getattr__ is typed Tensor | Module

    def __init__(self, config: TokenVLAConfig, tokenizer, scaler, instructions):
        super().__init__(config, tokenizer, scaler, instructions)
        c = config
        self.n_text_vocab = tokenizer.get_vocab_size()
        self.vision = ImageStem(c.d_model, c.image_size)
        self.state_proj = nn.Linear(c.state_dim, c.d_model)
        self.language_model = LlamaForCausalLM(LlamaConfig(
            vocab_size=self.n_text_vocab + c.action_bins, hidden_size=c.d_model, intermediate_size=c.d_ff,
            num_hidden_layers=c.n_layers, num_attention_heads=c.n_heads, num_key_value_heads=c.n_kv_heads,
            head_dim=c.head_dim, max_position_embeddings=256, rms_norm_eps=1e-5, tie_word_embeddings=False,
            attention_dropout=0.0, bos_token_id=None, eos_token_id=None, pad_token_id=None,
        ))
        use_decoding_layers(self.language_model.model)
        kinds = ["image"] * self.vision.n_tokens + ["text"] * c.text_len + ["state"]
        self.prefix_kinds = np.array(kinds)
        # The prefix's last position predicts action token 0 (dx); every action call predicts the next token.
        self.prefix_predicts = np.arange(len(kinds)) == len(kinds) - 1
        self.register_buffer("centres", bin_centres(c.action_bins), persistent=False)

    def layer_paths(self, stream: str) -> str:
        return "language_model.model.layers"

    def stream_dim(self, stream: str) -> int:
        return self.config.d_model

    @property
    def prefix_len(self) -> int:
        return len(self.prefix_kinds)

    def embed_prefix(self, images: torch.Tensor, text_ids: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """[B, prefix_len, d] from images uint8 [B,H,W,3], text ids [B, text_len], state [B, state_dim]."""
        emb = self.language_model.model.embed_tokens
        return torch.cat([self.vision(images), emb(text_ids), self.state_proj(state)[:, None]], dim=1)

    def action_token_ids(self, bins: torch.Tensor) -> torch.Tensor:
        return bins + self.n_text_vocab

    def action_logits(self, logits: torch.Tensor) -> torch.Tensor:
        return logits[..., self.n_text_vocab:]

    def training_logits(self, images, text_ids, state, action_bins) -> torch.Tensor:
        """Teacher-forced logits over action bins [B, action_dim, bins]."""
        prefix = self.embed_prefix(images, text_ids, state)
        act_emb = self.language_model.model.embed_tokens(self.action_token_ids(action_bins[:, :-1]))
        out = self.language_model(inputs_embeds=torch.cat([prefix, act_emb], dim=1))
        P = prefix.shape[1]
        return self.action_logits(out.logits[:, P - 1:])

    def imitation_loss(self, batch: ImitationBatch, train: TrainConfig, generator: torch.Generator) -> torch.Tensor:
        """Cross-entropy of the teacher-forced action tokens against targets softened over
        ``train.label_sigma_bins`` neighbouring bins (bins are ordered)."""
        bins = discretise(batch.actions, self.config.action_bins)
        logits = self.training_logits(batch.images, batch.text_ids, batch.state, bins)
        target = soft_bin_targets(bins, self.config.action_bins, train.label_sigma_bins)
        return -(target * torch.log_softmax(logits, -1)).sum(-1).mean()

    @torch.inference_mode()
    def decode_logits(self, obs, slots: np.ndarray | None = None, forced_bins: torch.Tensor | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """(logits over the action bins float32 [B, action_dim, bins], bins int64 [B, action_dim]) of one greedy
        decode, the forward calls that :meth:`act` makes (the same ForwardInfo, so a hooked site sees the same
        calls). ``forced_bins`` [B, action_dim]: feed these tokens instead of the greedy ones (teacher forcing: the
        action-space attribution compares each action token's distribution under an edit given the same earlier
        tokens); the returned bins are then the greedy ones of each call all the same."""
        B = len(obs.instruction)
        slots = np.arange(B) if slots is None else np.asarray(slots)
        images = torch.from_numpy(np.ascontiguousarray(obs.image))
        text = encode_instructions(self.tokenizer, list(obs.instruction), self.config.text_len)
        prefix = self.embed_prefix(images, text, self.state_tensor(obs))
        step, steps = int(obs.step), row_steps(obs)  # steps: each row's, when a served batch's rows differ
        self._info["backbone"] = ForwardInfo("backbone", step, 0, self.prefix_kinds, np.full(self.prefix_len, -1), slots,
                                             predicts_action=self.prefix_predicts, row_steps=steps)
        model, lm_head = self.language_model.model, self.language_model.lm_head
        cache = DecodeCache()
        logits, bins = [], []
        try:
            last = decode_call(model, prefix, cache, 0)
            for j in range(self.config.action_dim):
                lg = self.action_logits(lm_head(last)[:, -1]).float()
                logits.append(lg)
                bins.append(lg.argmax(-1))
                if j + 1 < self.config.action_dim:
                    self._info["backbone"] = ForwardInfo("backbone", step, j + 1, np.array(["action"]), np.array([-1]), slots,
                                                         token_positions=np.array([self.prefix_len + j]),
                                                         predicts_action=np.array([True]), row_steps=steps)
                    fed = bins[-1] if forced_bins is None else forced_bins[:, j]
                    tok = model.embed_tokens(self.action_token_ids(fed))[:, None]
                    last = decode_call(model, tok, cache, self.prefix_len + j)
        finally:
            self._info.pop("backbone", None)
        return torch.stack(logits, 1), torch.stack(bins, 1)

    @torch.inference_mode()
    def act(self, obs, slots: np.ndarray | None = None) -> np.ndarray:
        _, bins = self.decode_logits(obs, slots)
        return self.centres[bins].numpy().astype(np.float32)

    def act_and_probabilities(self, obs, slots: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Greedy decoding: actions float32 [B, action_dim] and the softmax over the action bins that chose each
        action token, float32 [B, action_dim, action_bins] (what the parity check compares,
        :mod:`eventsae.experiments.parity`)."""
        logits, bins = self.decode_logits(obs, slots)
        return (self.centres[bins].numpy().astype(np.float32),
                torch.softmax(logits, -1).numpy().astype(np.float32))
