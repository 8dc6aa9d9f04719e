"""Camera head: iterative pose refinement of the camera token with a causal, cached trunk.

Per frame, ``camera_iterations`` refinement steps each run the camera token
(adaLN-modulated by the current pose estimate) through every trunk block.
In streaming each trunk block keeps its own KV memory and *every* iteration
appends its key/value to it, so a block attends to 4 entries of each past
frame plus those of the current frame so far; memory grows by
``camera_iterations`` rows per frame per block. Memory policies do not touch
this cache.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

from ..memory.arena import KVArena
from ..ops.attention import flash_attn_with_saliency
from .layers import AttentionSteps, Block, Mlp, run_steps

POSE_DIM = 9  # translation (3), quaternion XYZW (4), fov_h, fov_w


def activate_pose(raw: torch.Tensor) -> torch.Tensor:
    """(..., 9) raw encoding -> identity on T and quaternion, ReLU on the two fields of view."""
    return torch.cat((raw[..., :7], F.relu(raw[..., 7:])), dim=-1)


class CameraHead(nn.Module):
    """Predicts the 9-d pose encoding of a frame from its last-layer camera token (width ``dim_in`` = 2C)."""

    def __init__(self, dim_in: int = 2048, trunk_depth: int = 4, num_heads: int = 16, mlp_ratio: float = 4.0,
                 iterations: int = 4):
        super().__init__()
        self.iterations = iterations
        self.trunk = nn.Sequential(
            *[Block(dim_in, num_heads, mlp_ratio, qk_norm=False, init_values=0.01) for _ in range(trunk_depth)]
        )
        self.token_norm = nn.LayerNorm(dim_in)
        self.trunk_norm = nn.LayerNorm(dim_in)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, POSE_DIM))
        self.embed_pose = nn.Linear(POSE_DIM, dim_in)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim_in, 3 * dim_in))
        self.adaln_norm = nn.LayerNorm(dim_in, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(dim_in, dim_in // 2, POSE_DIM)

    def new_cache(self) -> list[Optional[KVArena]]:
        """One (lazily allocated) KV arena per trunk block."""
        return [None] * len(self.trunk)

    @staticmethod
    def cached_attend(cache: list[Optional[KVArena]], block: int, q, k, v) -> torch.Tensor:
        """Trunk block ``block``'s attention: q/k/v (B,1,H,D) attend to [its arena ; themselves], then k/v enter the arena.

        One query over 4 entries per past frame (40,000 at frame 10,000): the
        kernel API's split-KV path spreads that over the whole GPU, where a
        plain SDPA call would give each head one program.
        """
        if cache[block] is None:
            b, _, h, d = k.shape
            cache[block] = KVArena(b, h, d, dtype=k.dtype, device=k.device, capacity=64)
        arena = cache[block]
        out = flash_attn_with_saliency(q, k, v, k_cache=arena.k, v_cache=arena.v)  # an empty arena: L = 0
        arena.append(k, v)
        return out

    def forward(self, camera_token: torch.Tensor, cache: list[Optional[KVArena]]) -> torch.Tensor:
        """camera_token (B, dim_in) of the current frame; ``cache`` from ``new_cache`` -> pose_enc (B, 9)."""
        return run_steps(self.steps(camera_token), lambda tag, q, k, v: self.cached_attend(cache, tag[1], q, k, v))

    def steps(self, camera_token: torch.Tensor) -> AttentionSteps:
        """``forward`` as a generator: yields ``(("camera", block), q, k, v)`` for each trunk block and iteration."""
        tokens = self.token_norm(camera_token[:, None])  # (B, 1, dim_in)
        b = tokens.shape[0]
        raw = None
        pose = None
        for _ in range(self.iterations):
            cond = self.embed_pose(self.empty_pose_tokens.expand(b, 1, -1) if raw is None else raw)
            shift, scale, gate = self.poseLN_modulation(cond).chunk(3, dim=-1)
            x = gate * (self.adaln_norm(tokens) * (1 + scale) + shift) + tokens
            for i, blk in enumerate(self.trunk):
                x = yield from blk.steps(x, tag=("camera", i))
            delta = self.pose_branch(self.trunk_norm(x))
            raw = delta if raw is None else raw + delta
            pose = activate_pose(raw)
        return pose[:, 0]
