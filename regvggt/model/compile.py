"""``torch.compile`` of a frame's fixed-shape pieces: the blocks, the heads, the pieces around attention.

Between its matrix products a streamed frame runs many small memory-bound
kernels (the blocks' norms, RoPE and residual adds, fused by default into a
few Triton kernels; GELU, the heads' elementwise work). Inductor fuses each
run of them into one kernel, the blocks' eager formulas included. The pieces
compiled are exactly those ``PieceGraphs`` replays, so the two compose:
compiled kernels, captured once per stream as CUDA graphs.
Attention over the growing memory stays outside (the memory policy's).

Shapes are static (``dynamic=False``): a stream has one resolution, so each
piece compiles once per (shape, dtype) and the compiled code is shared by all
blocks of one kind; inductor caches it on disk for the next process.
"""

from __future__ import annotations

import torch
from torch import nn

from .layers import Block

_OPTIONS = dict(dynamic=False, fullgraph=False)


def compile_pieces(model: nn.Module) -> None:
    """Compile the fixed-shape pieces of ``model`` (a ``StreamVGGT``) in place; compiling happens lazily,
    on the first call of each piece. ``uncompile_pieces`` undoes it."""
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)  # one entry per shape
    for m in _blocks(model):
        m._compiled_pieces = (torch.compile(m.pre_attention, **_OPTIONS), torch.compile(m.post_attention, **_OPTIONS))
        m.compile(**_OPTIONS)  # forward: the frame and DINOv2 blocks
    for head in (model.depth_head, model.point_head):
        head._compiled_dense = torch.compile(head.dense, **_OPTIONS)
    model._pieces_compiled = True


def uncompile_pieces(model: nn.Module) -> None:
    """Undo ``compile_pieces``: every piece runs eagerly again."""
    for m in _blocks(model):
        m.__dict__.pop("_compiled_pieces", None)
        m._compiled_call_impl = None
    for head in (model.depth_head, model.point_head):
        head.__dict__.pop("_compiled_dense", None)
    model._pieces_compiled = False


def is_compiled(model: nn.Module) -> bool:
    return bool(getattr(model, "_pieces_compiled", False))


def _blocks(model: nn.Module):
    return [m for m in model.modules() if isinstance(m, Block)]
