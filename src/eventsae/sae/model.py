"""The inference form of a BatchTopK SAE, in raw activation units.

Training keeps the top ``k * B`` pre-activations of a batch; at inference the
encoder is per-example: a feature is active when its pre-activation exceeds a
learned threshold (the JumpReLU form SAELens uses for BatchTopK SAEs)::

    pre   = (x - b_dec) @ W_enc + b_enc          x [..., d_in], pre [..., d_sae]
    z     = pre * (pre > threshold)              threshold [d_sae] >= 0
    x_hat = z @ W_dec + b_dec                    W_dec [d_sae, d_in], unit-norm rows

The activation normalisation used in training is folded into these weights, so
``encode`` takes raw activations and ``z_i * W_dec[i]`` is feature i's
contribution in raw units.
"""

from __future__ import annotations

from typing import Any, Literal, cast

import torch
from torch import nn

Activation = Literal["jumprelu", "relu", "topk"]


class BatchTopKSAE(nn.Module):
    """A sparse autoencoder ready for inference (ours, or one trained elsewhere).

    activation: "jumprelu" (threshold form, ours and BatchTopK SAEs saved by
    SAELens or dictionary_learning), "relu" (SAELens "standard") or "topk"
    (per-example top-k, SAELens "topk"). ``k`` is the training budget (average L0)
    or None when a foreign file does not say.
    """

    def __init__(
        self,
        d_in: int,
        d_sae: int,
        k: int | None,
        *,
        activation: Activation = "jumprelu",
        apply_b_dec_to_input: bool = True,
        metadata: dict[str, Any] | None = None,
    ):
        super().__init__()
        if activation == "topk" and not k:
            raise ValueError("a per-example top-k SAE needs k")
        self.d_in = int(d_in)
        self.d_sae = int(d_sae)
        self.k = None if k is None else int(k)
        self.activation = activation
        self.apply_b_dec_to_input = bool(apply_b_dec_to_input)
        self.metadata: dict[str, Any] = dict(metadata or {})
        self.W_enc = nn.Parameter(torch.zeros(self.d_in, self.d_sae))
        self.b_enc = nn.Parameter(torch.zeros(self.d_sae))
        self.W_dec = nn.Parameter(torch.zeros(self.d_sae, self.d_in))
        self.b_dec = nn.Parameter(torch.zeros(self.d_in))
        self.threshold = nn.Parameter(torch.zeros(self.d_sae))
        self.requires_grad_(False)

    @property
    def site(self) -> str | None:
        return self.metadata.get("site")

    def _check(self, x: torch.Tensor) -> None:
        if x.shape[-1] != self.d_in:
            where = f" for site {self.site}" if self.site else ""
            raise ValueError(f"SAE{where} takes inputs [..., {self.d_in}], got shape {tuple(x.shape)}")

    def pre_activations(self, x: torch.Tensor) -> torch.Tensor:
        """Encoder pre-activations [..., d_sae] of raw inputs [..., d_in]."""
        self._check(x)
        x = x.to(self.W_enc.dtype)
        if self.apply_b_dec_to_input:
            x = x - self.b_dec
        return torch.matmul(x, self.W_enc) + self.b_enc

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Sparse code z [..., d_sae] of raw activations x [..., d_in] (per example)."""
        pre = self.pre_activations(x)
        if self.activation == "jumprelu":
            return pre.relu() * (pre > self.threshold)
        if self.activation == "relu":
            return pre.relu()
        vals, idx = pre.relu().topk(cast(int, self.k), dim=-1)  # topk: k is set (checked in __init__)
        return torch.zeros_like(pre).scatter_(-1, idx, vals)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Reconstruction [..., d_in] in raw units of a code z [..., d_sae]."""
        if z.shape[-1] != self.d_sae:
            raise ValueError(f"SAE decodes codes [..., {self.d_sae}], got shape {tuple(z.shape)}")
        return torch.matmul(z.to(self.W_dec.dtype), self.W_dec) + self.b_dec

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(x))

    def extra_repr(self) -> str:
        return f"d_in={self.d_in}, d_sae={self.d_sae}, k={self.k}, activation={self.activation}, site={self.site}"
