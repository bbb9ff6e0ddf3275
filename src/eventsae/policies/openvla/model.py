"""The module tree of a Hugging Face ``OpenVLAForActionPrediction`` checkpoint, built from torch and transformers.

OpenVLA's own modeling code is ``trust_remote_code`` (not in transformers) and its vision towers are timm models.
This module rebuilds the same tree, with the same parameter names, so that the checkpoint's safetensors load as
they are:

* ``vision_backbone.featurizer`` (and ``fused_featurizer`` for the fused DINOv2 + SigLIP backbone): ViTs with
  timm's names (``patch_embed.proj``, ``cls_token``, ``reg_token``, ``pos_embed``, ``blocks.<i>.{norm1, attn.qkv,
  attn.proj, ls1.scale_factor, norm2, mlp.fc1, mlp.fc2, ls2.scale_factor}``, ``norm``, SigLIP's ``attn_pool``).
  Like OpenVLA, the features are the patch tokens of the second-to-last block, without the final norm;
* ``projector.fc1..fc3``: the GELU MLP from the concatenated patch features to the LLM width;
* ``language_model``: a transformers ``LlamaForCausalLM`` (``language_model.model.layers.<L>``,
  ``language_model.lm_head``).

The tower sizes of a real checkpoint follow from its ``timm_model_ids`` (:data:`TIMM_TOWERS`); a checkpoint may
instead give them in ``config.json``'s ``eventsae_vision_towers`` (the tiny test models do).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn
from transformers import LlamaConfig, LlamaForCausalLM

IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class TowerSpec:
    """One ViT tower: its sizes and the timm options that change its parameters or its forward."""

    embed_dim: int
    depth: int
    num_heads: int
    mlp_hidden: int
    patch_size: int = 14
    class_token: bool = True
    reg_tokens: int = 0
    layer_scale: bool = False
    attn_pool: bool = False
    mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    std: tuple[float, float, float] = (0.5, 0.5, 0.5)

    def to_dict(self) -> dict:
        return asdict(self)


# The towers of the released Prismatic / OpenVLA backbones (timm model ids in config.json's timm_model_ids).
TIMM_TOWERS: dict[str, TowerSpec] = {
    "vit_large_patch14_reg4_dinov2.lvd142m": TowerSpec(1024, 24, 16, 4096, class_token=True, reg_tokens=4,
                                                       layer_scale=True, mean=IMAGENET_MEAN, std=IMAGENET_STD),
    "vit_so400m_patch14_siglip_224": TowerSpec(1152, 27, 16, 4304, class_token=False, attn_pool=True),
}


class PatchEmbed(nn.Module):
    def __init__(self, spec: TowerSpec):
        super().__init__()
        self.proj = nn.Conv2d(3, spec.embed_dim, spec.patch_size, stride=spec.patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, 3, H, W] -> [B, N, D]
        return self.proj(x).flatten(2).transpose(1, 2)


class LayerScale(nn.Module):
    """timm's LayerScale with OpenVLA's rename of ``gamma`` to ``scale_factor``."""

    def __init__(self, dim: int):
        super().__init__()
        self.scale_factor = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale_factor


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(dim, hidden), nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv, self.proj = nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, D = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, D // self.num_heads).permute(2, 0, 3, 1, 4)
        return self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, N, D))


class Block(nn.Module):
    def __init__(self, spec: TowerSpec):
        super().__init__()
        d = spec.embed_dim
        self.norm1, self.norm2 = nn.LayerNorm(d, eps=1e-6), nn.LayerNorm(d, eps=1e-6)
        self.attn, self.mlp = Attention(d, spec.num_heads), Mlp(d, spec.mlp_hidden)
        self.ls1 = LayerScale(d) if spec.layer_scale else nn.Identity()
        self.ls2 = LayerScale(d) if spec.layer_scale else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class AttentionPool(nn.Module):
    """SigLIP's MAP head: in the checkpoint, unused by the second-to-last-block features."""

    def __init__(self, spec: TowerSpec):
        super().__init__()
        d = spec.embed_dim
        self.latent = nn.Parameter(torch.zeros(1, 1, d))
        self.q, self.kv, self.proj = nn.Linear(d, d), nn.Linear(d, 2 * d), nn.Linear(d, d)
        self.norm, self.mlp = nn.LayerNorm(d, eps=1e-6), Mlp(d, spec.mlp_hidden)


class VisionTower(nn.Module):
    """A timm-layout ViT whose forward is OpenVLA's: the patch tokens after the second-to-last block."""

    def __init__(self, spec: TowerSpec, image_size: int):
        super().__init__()
        self.spec = spec
        d, n_patches = spec.embed_dim, (image_size // spec.patch_size) ** 2
        self.patch_embed = PatchEmbed(spec)
        if spec.class_token:
            self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        if spec.reg_tokens:
            self.reg_token = nn.Parameter(torch.zeros(1, spec.reg_tokens, d))
        # the released towers add position embeddings to the patches only (DINOv2-reg: timm's no_embed_class)
        self.pos_embed = nn.Parameter(torch.randn(1, n_patches, d) * 0.02)
        self.blocks = nn.ModuleList(Block(spec) for _ in range(spec.depth))
        self.norm = nn.LayerNorm(d, eps=1e-6)
        if spec.attn_pool:
            self.attn_pool = AttentionPool(spec)
        self.n_prefix = int(spec.class_token) + spec.reg_tokens

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:  # [B, 3, H, W] -> [B, N, D]
        x = self.patch_embed(pixels) + self.pos_embed
        prefix = [t.expand(x.shape[0], -1, -1) for t in (getattr(self, "cls_token", None),
                                                         getattr(self, "reg_token", None)) if t is not None]
        x = torch.cat([*prefix, x], dim=1)
        for block in self.blocks[:-1]:  # timm get_intermediate_layers(n={depth - 2}), norm=False
            x = block(x)
        return x[:, self.n_prefix:]


class VisionBackbone(nn.Module):
    def __init__(self, specs: list[TowerSpec], image_sizes: list[int]):
        super().__init__()
        self.featurizer = VisionTower(specs[0], image_sizes[0])
        self.fused = len(specs) == 2
        if self.fused:
            self.fused_featurizer = VisionTower(specs[1], image_sizes[1])
        self.embed_dim = sum(s.embed_dim for s in specs)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:  # [B, 3 or 6, H, W] (channel-stacked when fused)
        if not self.fused:
            return self.featurizer(pixels)
        a, b = torch.split(pixels, [3, 3], dim=1)
        return torch.cat([self.featurizer(a), self.fused_featurizer(b)], dim=2)


class Projector(nn.Module):
    def __init__(self, fused: bool, vision_dim: int, llm_dim: int):
        super().__init__()
        self.fused = fused
        if fused:
            self.fc1, self.fc2 = nn.Linear(vision_dim, 4 * vision_dim), nn.Linear(4 * vision_dim, llm_dim)
            self.fc3 = nn.Linear(llm_dim, llm_dim)
        else:
            self.fc1, self.fc2 = nn.Linear(vision_dim, llm_dim), nn.Linear(llm_dim, llm_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.fc2(F.gelu(self.fc1(x)))
        return self.fc3(F.gelu(x)) if self.fused else x


class OpenVLAModel(nn.Module):
    """``vision_backbone`` + ``projector`` + ``language_model`` (a ``LlamaForCausalLM``), OpenVLA's parameter names."""

    def __init__(self, specs: list[TowerSpec], image_sizes: list[int], text_config: LlamaConfig):
        super().__init__()
        if len(specs) not in (1, 2) or len(image_sizes) != len(specs):
            raise ValueError(f"one or two vision towers with one image size each, got {len(specs)} and {image_sizes}")
        self.vision_backbone = VisionBackbone(specs, image_sizes)
        self.projector = Projector(len(specs) == 2, self.vision_backbone.embed_dim, text_config.hidden_size)
        self.language_model = LlamaForCausalLM(text_config)

    def patch_embeddings(self, pixels: torch.Tensor) -> torch.Tensor:
        """[B, 3k, H, W] normalised pixels -> [B, N, d_llm] projected patch embeddings."""
        return self.projector(self.vision_backbone(pixels))


__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "TIMM_TOWERS", "OpenVLAModel", "TowerSpec", "VisionTower"]
