"""Camera head: iterative pose refinement of the camera token with a causal, cached trunk.

Per frame, ``camera_iterations`` refinement steps each run the camera token
(adaLN-modulated by the current pose estimate) through every trunk block.
In streaming each trunk block keeps its own KV memory and *every* iteration
appends its key/value to it, so a block attends to 4 entries of each past
frame plus those of the current frame so far; memory grows by
``camera_iterations`` rows per frame per block. The stream's memory policy
answers those attention requests (``MemoryPolicy.camera_attend``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .layers import AttentionSteps, Block, Mlp, linear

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

    def steps(self, camera_token: torch.Tensor) -> AttentionSteps:
        """camera_token (B, dim_in) of the current frame -> pose_enc (B, 9), as a generator: yields
        ``(("camera", block, iteration), q, k, v)`` for each refinement iteration and trunk block."""
        tokens = self.token_norm(camera_token[:, None])  # (B, 1, dim_in)
        b = tokens.shape[0]
        raw = None
        pose = None
        for iteration in range(self.iterations):
            cond = self.embed_pose(self.empty_pose_tokens.expand(b, 1, -1) if raw is None else raw)
            shift, scale, gate = linear(self.poseLN_modulation[1], F.silu(cond)).chunk(3, dim=-1)  # SiLU, Linear
            x = gate * (self.adaln_norm(tokens) * (1 + scale) + shift) + tokens
            for i, blk in enumerate(self.trunk):
                x = yield from blk.steps(x, tag=("camera", i, iteration), defer=i + 1 < len(self.trunk))
            delta = self.pose_branch(self.trunk_norm(x))
            raw = delta if raw is None else raw + delta
            pose = activate_pose(raw)
        return pose[:, 0]
