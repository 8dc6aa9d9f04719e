"""DINOv2 ViT with register tokens: the aggregator's patch embedding.

Parameter names follow the checkpoint (``aggregator.patch_embed.*``):
``cls_token, pos_embed, register_tokens, mask_token, patch_embed.proj,
blocks.i.*, norm``. Only the normalized patch tokens leave this module.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .layers import Block


class PatchProjection(nn.Module):
    """Non-overlapping ``patch x patch`` convolution: (B,3,H,W) -> (B, h*w, C), row-major."""

    def __init__(self, patch_size: int, embed_dim: int, in_chans: int = 3):
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoV2(nn.Module):
    """ViT/14 with registers; ``forward(images)`` (B,3,H,W) normalized -> patch tokens (B, h*w, C).

    Args:
        img_size: training resolution; the learned pos-embed is a
            (img_size/patch)^2 grid, bicubically resized (antialiased, no
            offset) to every other grid.
        depth, num_heads, embed_dim: transformer sizes.
        num_register_tokens: tokens inserted after the class token.
    """

    def __init__(
        self,
        img_size: int = 518,
        patch_size: int = 14,
        embed_dim: int = 1024,
        depth: int = 24,
        num_heads: int = 16,
        mlp_ratio: float = 4.0,
        num_register_tokens: int = 4,
    ):
        super().__init__()
        self.patch_size = patch_size
        self.num_register_tokens = num_register_tokens
        grid = img_size // patch_size
        self.patch_embed = PatchProjection(patch_size, embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, embed_dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_register_tokens, embed_dim)) if num_register_tokens else None
        # Masked-image-modelling token of DINOv2 training: unused at inference, kept for checkpoint compatibility.
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))
        self.blocks = nn.ModuleList(
            [Block(embed_dim, num_heads, mlp_ratio, qk_norm=False, norm_eps=1e-6, init_values=1.0) for _ in range(depth)]
        )
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)

    def position_embedding(self, h: int, w: int, square_input: bool, dtype: torch.dtype) -> torch.Tensor:
        """(1, 1 + h*w, C) pos-embed for an h x w patch grid (class token first)."""
        n = self.pos_embed.shape[1] - 1
        if h * w == n and square_input:
            return self.pos_embed
        m = int(math.isqrt(n))
        # The resize runs in float32 whatever the model dtype, as the checkpoint's DINOv2 does.
        pos = self.pos_embed.float()
        cls_pos, patch_pos = pos[:, :1], pos[:, 1:]
        dim = pos.shape[-1]
        patch_pos = F.interpolate(
            patch_pos.reshape(1, m, m, dim).permute(0, 3, 1, 2), size=(h, w), mode="bicubic", antialias=True
        )
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, h * w, dim)
        return torch.cat((cls_pos, patch_pos), dim=1).to(dtype)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        b, _, height, width = images.shape
        h, w = height // self.patch_size, width // self.patch_size
        x = self.patch_embed(images)  # (B, h*w, C)
        x = torch.cat((self.cls_token.expand(b, -1, -1), x), dim=1)
        x = x + self.position_embedding(h, w, height == width, x.dtype)
        if self.register_tokens is not None:
            x = torch.cat((x[:, :1], self.register_tokens.expand(b, -1, -1), x[:, 1:]), dim=1)
        for i, blk in enumerate(self.blocks):
            x = blk(x, defer=i + 1 < len(self.blocks))
        return self.norm(x)[:, 1 + self.num_register_tokens :]
