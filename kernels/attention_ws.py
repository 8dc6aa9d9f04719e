"""Kernel 1, Hopper warp-specialized variant: attention with LSE for long queries, no memory.

Same result as ``attention.attention_with_lse(q, k, v)`` (non-causal, no cache), for
the shapes where the grid of query tiles spans many waves (B=4 x 8192^2 and up);
``attention_with_lse`` routes long D = 128 grids without a memory here (:func:`preferred`).
The KV loop is a ``tl.range(..., warp_specialize=True)`` over TMA tensor
descriptors. Triton documents that flag for Blackwell; 3.6's compile for sm_90a
splits this loop into a producer warpgroup issuing the K/V tile copies and two
consumer warpgroups of 64 query rows each, with registers moved to the consumers
(``setmaxnreg``). The consumers are scheduled independently, so one's softmax can
overlap the other's wgmma, which the uniform kernel of ``attention.py`` cannot do at
D = 128 (its two warpgroups issue in lockstep).

The descriptors view q/k/v (B, S, H, D) as 2-D (B*S, H*D) row tables, so a tile
is BLOCK rows of one head: no reshape (Triton's warp specialization rejects one).
A tile may run past its batch's last row into the next batch: keys there are
masked to -inf (unless S divides into whole tiles), query rows there are computed
and never stored.

The descriptors are built in the kernel (``tl.make_tensor_descriptor``; 128 bytes of
global scratch each, allocated at launch): Triton's Hopper warp specialization does
not support splitting the data between consumers over host-built descriptors (a
maintainer's note in triton-lang/triton#7658); it compiles them without complaint,
but such a launch never returns.
"""

from __future__ import annotations

import contextlib
import inspect

import torch
import triton
import triton.language as tl

from . import tuning
from ._common import LN2_C, LOG2E, capability, cdiv, dot_acc, interpreting, num_sms, on_device
from ._launch import not_recordable
from .tuning import long_grid  # the routing predicate, public here too

try:  # the launch-time allocator of in-kernel descriptors' scratch, Triton >= 3.3
    from triton.runtime import _allocation
except ImportError:
    _allocation = None
# In-kernel TMA descriptors and tl.range(warp_specialize=) arrived after the package's oldest Triton (3.2)
_HAS_DEVICE_DESCRIPTORS = hasattr(tl, "make_tensor_descriptor")
_HAS_WARP_SPECIALIZE = "warp_specialize" in inspect.signature(tl.range.__init__).parameters


@triton.jit
def _attn_ws_kernel(
    Q, K, V, O, LSE,
    stride_qs, stride_ks, stride_vs, stride_os, stride_lb, stride_lh,
    B, H, Sq, Sk, qk_scale,
    HEAD_DIM: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr,
    EVEN_N: tl.constexpr,  # Sk % BLOCK_N == 0: no tile reaches past the batch's keys
    UPCAST: tl.constexpr,  # interpreter + bf16: the interpreter's dot multiplies raw bf16 bits
):
    """grid (cdiv(Sq, BLOCK_M), B*H). Q (B,Sq,H,D), K/V (B,Sk,H,D) with packed heads, seen
    as (B*S, H*D) row tables whose row strides are stride_qs/ks/vs; O (B,Sq,H,D) with head
    stride D, LSE (B,H,Sq) fp32. qk_scale = softmax_scale * log2(e) > 0."""
    # Descriptors in global scratch, written by this kernel (what Hopper's data partitioning expects):
    # q blocks (BLOCK_M, D), k/v blocks (BLOCK_N, D).
    q_desc = tl.make_tensor_descriptor(Q, [B * Sq, H * HEAD_DIM], [stride_qs, 1], [BLOCK_M, HEAD_DIM])
    k_desc = tl.make_tensor_descriptor(K, [B * Sk, H * HEAD_DIM], [stride_ks, 1], [BLOCK_N, HEAD_DIM])
    v_desc = tl.make_tensor_descriptor(V, [B * Sk, H * HEAD_DIM], [stride_vs, 1], [BLOCK_N, HEAD_DIM])
    pid_m = tl.program_id(0)
    pid_bh = tl.program_id(1)
    b = pid_bh // H
    h = pid_bh % H
    col = h * HEAD_DIM
    q = q_desc.load([b * Sq + pid_m * BLOCK_M, col])
    offs_n = tl.arange(0, BLOCK_N)
    m_i = tl.full([BLOCK_M], float("-inf"), dtype=tl.float32)
    l_i = tl.zeros([BLOCK_M], dtype=tl.float32)
    acc = tl.zeros([BLOCK_M, HEAD_DIM], dtype=tl.float32)
    kv_row = b * Sk
    for start_n in tl.range(0, Sk, BLOCK_N, warp_specialize=True):
        k = k_desc.load([kv_row + start_n, col])
        qk = dot_acc(q, tl.trans(k), None, "tf32", UPCAST)  # 16-bit inputs: the precision is ignored
        if EVEN_N:  # scale > 0, so max(qk) * scale == max(qk * scale): one FMA per score
            m_new = tl.maximum(m_i, tl.max(qk, 1) * qk_scale)
            p = tl.math.exp2(qk * qk_scale - m_new[:, None])
        else:  # every tile has a visible key (tiles start below Sk): m_new is finite
            qk = tl.where((start_n + offs_n < Sk)[None, :], qk * qk_scale, float("-inf"))
            m_new = tl.maximum(m_i, tl.max(qk, 1))
            p = tl.math.exp2(qk - m_new[:, None])
        alpha = tl.math.exp2(m_i - m_new)
        l_i = l_i * alpha + tl.sum(p, 1)
        acc = acc * alpha[:, None]
        v = v_desc.load([kv_row + start_n, col])
        acc = dot_acc(p.to(v.dtype), v, acc, "tf32", UPCAST)
        m_i = m_new
    acc = acc / l_i[:, None]
    offs_m = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    valid = offs_m < Sq
    rows = (b * Sq + offs_m).to(tl.int64)
    o_ptrs = O + rows[:, None] * stride_os + col + tl.arange(0, HEAD_DIM)[None, :]
    tl.store(o_ptrs, acc.to(O.dtype.element_ty), mask=valid[:, None])
    lse_ptrs = LSE + b.to(tl.int64) * stride_lb + h * stride_lh + offs_m
    tl.store(lse_ptrs, (m_i + tl.math.log2(l_i)) * LN2_C, mask=valid)


def _row_table(x: torch.Tensor) -> tuple[list[int], list[int]] | None:
    """(B, S, H, D) with heads packed (stride(2) == D, unit last) and batches back to back
    -> (shape, strides) of its (B*S, H*D) row-table view, else None. Size-1 dims may
    carry any stride: they are never stepped over."""
    B, S, H, D = x.shape
    if x.stride(3) != 1 or (H > 1 and x.stride(2) != D):
        return None
    row = x.stride(1) if S > 1 else x.stride(0) if B > 1 else H * D
    if B > 1 and S > 1 and x.stride(0) != S * row:
        return None
    return [B * S, H * D], [row, 1]


def supported(q: torch.Tensor, k: torch.Tensor, k_cache=None, causal: bool = False) -> bool:
    """Whether :func:`attention_ws` can run these inputs: 16-bit, D in {64, 128}, no memory,
    non-causal, row-table layouts (16-byte aligned rows), and the interpreter or sm_90."""
    if not _HAS_DEVICE_DESCRIPTORS or not _HAS_WARP_SPECIALIZE or causal:
        return False
    if k_cache is not None and k_cache.shape[2] > 0:
        return False
    if q.dtype not in (torch.float16, torch.bfloat16) or q.shape[-1] not in tuning.WS_CONFIGS:
        return False
    if k.shape[2] != q.shape[2]:  # one K/V head per query head
        return False
    if not interpreting() and (q.device.type != "cuda" or capability(q.device)[0] != 9):
        return False
    return _tma_ready(q) and _tma_ready(k)


def _runnable(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, k_cache=None, causal: bool = False) -> bool:
    """:func:`supported`, and v laid out and typed like k."""
    return supported(q, k, k_cache, causal) and _tma_ready(v) and v.dtype == k.dtype and v.shape == k.shape


def preferred(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, k_cache=None, causal: bool = False) -> bool:
    """Whether ``attention.attention_with_lse`` should take this kernel: a GPU launch it
    supports at D = 128 over a :func:`tuning.long_grid`."""
    if (q.shape[-1] != tuning.WS_ROUTE_HEAD_DIM or q.device.type != "cuda" or interpreting()
            or not _runnable(q, k, v, k_cache, causal)):
        return False
    B, Sq, H, _ = q.shape
    return long_grid(B, Sq, H, k.shape[1], num_sms(q.device))


def _tma_ready(x: torch.Tensor) -> bool:
    """A row table whose base and row stride are 16-byte aligned (TMA's rule)."""
    table = _row_table(x)
    return table is not None and (table[1][0] * x.element_size()) % 16 == 0 and x.data_ptr() % 16 == 0


def _scratch(size: int, alignment: int, stream) -> torch.Tensor:
    """Global scratch for the in-kernel descriptors (128 bytes each), on the current device (the inputs')."""
    return torch.empty(size, dtype=torch.int8, device="cuda")


@contextlib.contextmanager
def _scratch_allocator():
    """Triton allocates in-kernel descriptors' scratch through ``triton.set_allocator``;
    install ours for the launch only, where none is set (the caller's stays in place)."""
    if _allocation is None or _allocation._allocator.get() is not _allocation._NULL_ALLOCATOR:
        yield
        return
    token = _allocation._allocator.set(_scratch)
    try:
        yield
    finally:
        _allocation._allocator.reset(token)


def attention_ws(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, *, softmax_scale: float,
                 block_m: int | None = None, block_n: int | None = None,
                 num_warps: int | None = None, num_stages: int | None = None):
    """q (B,Sq,H,D), k/v (B,Sk,H,D) -> out (B,Sq,H,D) in q.dtype, lse float32 (B,H,Sq), natural log.

    Non-causal attention of q over k/v, where :func:`supported` holds (checked here).
    ``block_m``/``block_n``/``num_warps``/``num_stages`` override the per-head-dim
    defaults of ``tuning.WS_CONFIGS`` (for tuning)."""
    if not _runnable(q, k, v):
        raise ValueError("attention_ws: needs 16-bit q/k/v (B,S,H,D) with packed heads, D in {64, 128}, "
                         "no memory, non-causal, on sm_90; use attention.attention_with_lse")
    B, Sq, H, D = q.shape
    Sk = k.shape[1]
    scale = float(softmax_scale)
    if scale < 0.0:  # the kernel applies the scale after a row max: keep it positive
        q, scale = -q, -scale
    bm, bn, nw, ns = tuning.WS_CONFIG_INTERPRET if interpreting() else tuning.WS_CONFIGS[D]
    bm, bn, nw, ns = block_m or bm, block_n or bn, num_warps or nw, num_stages or ns
    if ns > tuning.WS_MAX_STAGES and not interpreting():
        raise ValueError(f"attention_ws: num_stages={ns} > {tuning.WS_MAX_STAGES} gives wrong results "
                         "on sm_90 (Triton 3.6)")
    out = torch.empty((B, Sq, H, D), dtype=q.dtype, device=q.device)
    lse = torch.empty((B, H, Sq), dtype=torch.float32, device=q.device)
    row_strides = [_row_table(x)[1][0] for x in (q, k, v)]
    not_recordable()  # launched by Triton itself (in-kernel descriptors need its allocator)
    with on_device(q.device), _scratch_allocator():  # Triton launches (and allocates) on the current device
        _attn_ws_kernel[(cdiv(Sq, bm), B * H)](
            q, k, v, out, lse,
            *row_strides, out.stride(1), *lse.stride()[:2],
            B, H, Sq, Sk, scale * LOG2E,
            HEAD_DIM=D, BLOCK_M=bm, BLOCK_N=bn, EVEN_N=Sk % bn == 0,
            UPCAST=interpreting() and q.dtype == torch.bfloat16,
            num_warps=nw, num_stages=ns,
        )
    return out, lse


__all__ = ["attention_ws", "long_grid", "preferred", "supported"]
