"""The aggregator: DINOv2 patch tokens + special tokens through alternating frame / global blocks.

Streaming form: one frame (batch B) per call. Frame blocks attend within the
frame; global blocks hand their q/k/v (after q/k norm and RoPE) to a caller
supplied ``global_attend(layer, q, k, v)``, which is where the KV memory lives
(the memory policy and the kernel API). Each frame's tokens are
``[camera, registers..., patches...]`` (``patch_start_idx = 1 + registers``).
"""

from __future__ import annotations

from typing import Callable, Iterable

import torch
from torch import nn

from .config import StreamVGGTConfig
from .dinov2 import DinoV2
from .layers import AttentionSteps, Block, Rope2D, RotaryEmbedding2D, run_steps

# ImageNet statistics: the aggregator takes [0, 1] RGB and normalizes inside.
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)

# global_attend(layer, q, k, v) -> out; q/k/v/out (B, N, H, D).
GlobalAttendFn = Callable[[int, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def patch_positions(h: int, w: int, num_special: int, device=None) -> torch.Tensor:
    """RoPE positions of one frame's tokens -> (num_special + h*w, 2) int64 (y, x).

    Special tokens sit at (0, 0); patch (y, x) at (y + 1, x + 1), row-major.
    """
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    grid = torch.stack((ys.reshape(-1), xs.reshape(-1)), dim=-1) + 1
    return torch.cat((torch.zeros(num_special, 2, dtype=grid.dtype, device=device), grid), dim=0)


class Aggregator(nn.Module):
    """Alternating-attention aggregator of StreamVGGT (checkpoint prefix ``aggregator.``)."""

    def __init__(self, cfg: StreamVGGTConfig):
        super().__init__()
        self.cfg = cfg
        c = cfg.embed_dim
        self.patch_embed = DinoV2(
            img_size=cfg.img_size,
            patch_size=cfg.patch_size,
            embed_dim=c,
            depth=cfg.dino_depth,
            num_heads=cfg.dino_heads,
            mlp_ratio=cfg.mlp_ratio,
            num_register_tokens=cfg.num_register_tokens,
        )
        self.frame_blocks = nn.ModuleList(
            [Block(c, cfg.num_heads, cfg.mlp_ratio, qk_norm=True, init_values=0.01) for _ in range(cfg.depth)]
        )
        self.global_blocks = nn.ModuleList(
            [Block(c, cfg.num_heads, cfg.mlp_ratio, qk_norm=True, init_values=0.01) for _ in range(cfg.depth)]
        )
        # Slot 0: the first frame of a stream; slot 1: every later frame.
        self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, c))
        self.register_token = nn.Parameter(torch.zeros(1, 2, cfg.num_register_tokens, c))
        self.patch_start_idx = cfg.num_special_tokens
        self.rope = RotaryEmbedding2D(cfg.rope_freq)
        self._rope_tables: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}
        # float32 constants cast with the module, as in the checkpoint's code (matters in float64).
        self.register_buffer("_mean", torch.tensor(_IMAGENET_MEAN).reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(_IMAGENET_STD).reshape(1, 3, 1, 1), persistent=False)

    def _rope_for(self, h: int, w: int, dtype: torch.dtype, device: torch.device):
        key = (h, w, dtype, device)
        if key not in self._rope_tables:
            pos = patch_positions(h, w, self.patch_start_idx, device)
            self._rope_tables[key] = self.rope.tables(pos, self.cfg.head_dim, dtype)
        return Rope2D(*self._rope_tables[key])

    def special_tokens(self, batch: int, first_frame: bool) -> torch.Tensor:
        """(B, 1 + registers, C): camera and register tokens of the right slot."""
        slot = 0 if first_frame else 1
        cam = self.camera_token[:, slot]  # (1, 1, C)
        reg = self.register_token[:, slot]  # (1, R, C)
        return torch.cat((cam, reg), dim=1).expand(batch, -1, -1)

    def embed(self, images: torch.Tensor, first_frame: bool) -> torch.Tensor:
        """images (B,3,H,W) in [0,1] -> tokens (B, N, C), N = 1 + registers + h*w."""
        x = (images - self._mean) / self._std
        patches = self.patch_embed(x)
        special = self.special_tokens(images.shape[0], first_frame).to(patches.dtype)
        return torch.cat((special, patches), dim=1)

    def forward_frame(
        self,
        images: torch.Tensor,
        first_frame: bool,
        global_attend: GlobalAttendFn,
        keep_layers: Iterable[int],
    ) -> dict[int, torch.Tensor]:
        """Run one frame through all blocks.

        Args:
            images: (B, 3, H, W) in [0, 1], H and W multiples of the patch size.
            first_frame: selects slot 0 of the camera/register tokens.
            global_attend: attention of global layer ``l`` over its memory and this frame.
            keep_layers: layers whose output the caller needs (0-based).

        Returns:
            {layer: (B, N, 2C) concat(frame-block out, global-block out)} for
            ``keep_layers`` only: the rest is dropped as soon as it is used.
        """
        steps = self.frame_steps(images, first_frame, keep_layers)
        return run_steps(steps, lambda tag, q, k, v: global_attend(tag[1], q, k, v))

    def frame_steps(self, images: torch.Tensor, first_frame: bool, keep_layers: Iterable[int]) -> AttentionSteps:
        """``forward_frame`` as a generator: yields ``(("global", layer), q, k, v)`` per global layer."""
        keep = set(keep_layers)
        h, w = images.shape[-2] // self.cfg.patch_size, images.shape[-1] // self.cfg.patch_size
        x = self.embed(images, first_frame)
        rope = None
        out: dict[int, torch.Tensor] = {}
        for layer in range(self.cfg.depth):
            if rope is None:
                rope = self._rope_for(h, w, x.dtype, x.device)
            kept = layer in keep
            # a block's last residual add goes to the next block's norm unless the caller reads its output
            x = self.frame_blocks[layer](x, rope=rope, defer=not kept)
            frame_out = x
            x = yield from self.global_blocks[layer].steps(
                x, rope=rope, tag=("global", layer), defer=not kept and layer + 1 < self.cfg.depth)
            if kept:
                out[layer] = torch.cat((frame_out, x), dim=-1)
        return out
