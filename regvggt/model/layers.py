"""Transformer building blocks shared by DINOv2, the aggregator and the camera trunk.

Token layout is ``(B, N, C)``; attention works on ``(B, N, H, D)`` so that the
global blocks can hand their q/k/v straight to the kernel API (flash-attn
layout). Module and parameter names follow the official checkpoint
(``norm1, attn.qkv, attn.q_norm, attn.k_norm, attn.proj, ls1.gamma, norm2,
mlp.fc1, mlp.fc2, ls2.gamma``).

Where the Triton backend runs (a GPU) and ``torch.compile`` is not tracing, a
block's memory-bound work between its matrix products is two fused kernels
(``regvggt.ops.add_layer_norm`` for each norm with the residual add before it,
``regvggt.ops.qk_norm_rope`` for q and k), and a frame block's attention is
kernel 1. A block followed by another hands its last residual add on as a
``Residual`` for the next block's first norm to take in its kernel (one
``addcmul`` where no block follows). Elsewhere it is the eager formulas and
PyTorch's SDPA, which define the result.
"""

from __future__ import annotations

from typing import Any, Callable, Generator, NamedTuple, Optional, Union

import torch
import torch.nn.functional as F
from torch import nn

from ..ops.attention import flash_attn_with_saliency
from ..ops.dispatch import select_backend
from ..ops.layer_norm import add_layer_norm
from ..ops.linear_rows import MAX_ROWS, linear_rows
from ..ops.qk_norm_rope import qk_norm_rope
from ..ops.reference import rope_2d_reference

# attend(q, k, v) -> out, all (B, N, H, D): where a block's attention actually happens.
AttendFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
# rope(x) -> x rotated, (B, N, H, D).
RopeFn = Callable[[torch.Tensor], torch.Tensor]


class Beside(NamedTuple):
    """A request for work without attention that may run beside the rest of the forward: ``fn(*args)``.

    The answer is ``fn``'s result. A forward that yields one reads that result
    only after its last attention request, and keeps ``args`` referenced until
    then: a caller may run ``fn`` on a second CUDA stream while the pieces and
    attention calls in between run on the first (``PieceGraphs``).
    """
    fn: Callable[..., Any]
    args: tuple


# A module's forward written as a generator: it yields attention requests
# (tag, q, k, v) and is sent each request's output (q's shape, v's dtype);
# it may also yield ``Beside`` requests.
AttentionSteps = Generator[Union[tuple[Any, torch.Tensor, torch.Tensor, torch.Tensor], Beside], Any, Any]


def run_steps(steps: AttentionSteps, attend: Callable[..., torch.Tensor]):
    """Drive ``steps`` to the end, answering each request with ``attend(tag, q, k, v)`` (a ``Beside`` with its
    own call, in turn); -> its return value.

    Splitting a forward at its attention calls lets a caller run the pieces in
    between any way it likes (``StreamSession`` replays them as CUDA graphs).
    """
    try:
        request = next(steps)
        while True:
            request = steps.send(request.fn(*request.args) if isinstance(request, Beside) else attend(*request))
    except StopIteration as done:
        return done.value


def sdpa(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Unmasked softmax attention, q (B,Sq,H,D), k/v (B,Sk,H,D) -> (B,Sq,H,D): kernel 1 where the blocks' fused
    kernels run (``fused_kernels``), else PyTorch's SDPA."""
    if q.dtype == k.dtype == v.dtype and fused_kernels(q):
        return flash_attn_with_saliency(q, k, v)
    return torch_sdpa(q, k, v)


def torch_sdpa(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``sdpa`` through PyTorch's ``scaled_dot_product_attention``, in the blocks' (B,N,H,D) layout."""
    out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2))
    return out.transpose(1, 2)


class LayerScale(nn.Module):
    """Per-channel residual scale ``x * gamma``."""

    def __init__(self, dim: int, init_values: float = 1e-5):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    """fc1 -> GELU (exact) -> fc2."""

    def __init__(self, in_features: int, hidden_features: int, out_features: Optional[int] = None):
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features, out_features or in_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if few_rows(x, self.fc1) and few_rows(x, self.fc2):  # the GELU in fc1's kernel
            return linear(self.fc2, linear(self.fc1, x, gelu=True))
        return self.fc2(self.act(self.fc1(x)))


# linear_rows reads each weight once for up to 8 float32 rows: cuBLAS takes 1.04x its time for a trunk block's four
# products at 1 row, 1.6x at 8 (its small-N gemm: 84 against 37 us for fc2; H200). False: all through F.linear
few_rows_kernel = True


def few_rows(x: torch.Tensor, layer: nn.Linear) -> bool:
    """With ``few_rows_kernel``: whether ``layer(x)`` is a float32 product over at most ``MAX_ROWS`` rows on a
    GPU outside autocast (the camera trunk's, float32 heads) that ``linear_rows`` computes reading the weight
    once. Half-precision rows (bf16 heads) stay with cuBLAS, whose tensor-core kernels read them as fast."""
    return (few_rows_kernel and x.is_cuda and x.shape[:-1].numel() <= MAX_ROWS
            and not torch.is_autocast_enabled(x.device.type)
            and x.dtype == layer.weight.dtype == torch.float32
            and (layer.bias is None or layer.bias.dtype == torch.float32))


def linear(layer: nn.Linear, x: torch.Tensor, gelu: bool = False) -> torch.Tensor:
    """``layer(x)`` (then the exact GELU with ``gelu``), as ``linear_rows`` where ``few_rows``."""
    if few_rows(x, layer):
        return linear_rows(x.to(layer.weight.dtype), layer.weight, layer.bias, gelu=gelu)
    out = layer(x)
    return F.gelu(out) if gelu else out


class RotaryEmbedding2D:
    """2D rotary position embedding of a token grid (no parameters).

    The first half of the head dim rotates with the token's y, the second
    half with its x, each half with the rotate-half convention and
    frequencies ``base ** (-2i / (D/2))``. The angle table is computed in
    float32 and then cast, as the checkpoint's training code does; this
    matters at float64 tolerances.
    """

    def __init__(self, base: float = 100.0):
        self.base = float(base)

    def tables(self, positions: torch.Tensor, head_dim: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """positions (N, 2) int (y, x) -> cos, sin (N, 1, head_dim) in ``dtype``, broadcastable to (B,N,H,D)."""
        if head_dim % 4:
            raise ValueError(f"head_dim must be a multiple of 4 for 2D RoPE, got {head_dim}")
        half = head_dim // 2
        device = positions.device
        inv_freq = 1.0 / (self.base ** (torch.arange(0, half, 2, device=device).float() / half))
        steps = torch.arange(int(positions.max()) + 1, device=device, dtype=torch.float32)
        angles = torch.outer(steps, inv_freq).to(dtype)
        angles = torch.cat((angles, angles), dim=-1)  # (P, half)
        cos_t, sin_t = angles.cos(), angles.sin()
        cos = torch.cat((cos_t[positions[:, 0]], cos_t[positions[:, 1]]), dim=-1)  # (N, head_dim)
        sin = torch.cat((sin_t[positions[:, 0]], sin_t[positions[:, 1]]), dim=-1)
        return cos[:, None, :], sin[:, None, :]

    @staticmethod
    def apply(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        """x (B,N,H,D) -> x*cos + rotate_half_per_axis(x)*sin."""
        return rope_2d_reference(x, cos, sin)


class Rope2D:
    """One frame size's 2D RoPE: ``rope(x)`` rotates x (B,N,H,D); the blocks' fused q/k kernel reads the tables.

    cos, sin: (N, 1, D) from ``RotaryEmbedding2D.tables``.
    """

    def __init__(self, cos: torch.Tensor, sin: torch.Tensor):
        self.cos, self.sin = cos, sin

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return RotaryEmbedding2D.apply(x, self.cos.to(x.dtype), self.sin.to(x.dtype))


def fused_kernels(x: torch.Tensor) -> bool:
    """Whether a block runs its norms, RoPE and residual adds as the fused kernels (``regvggt.ops``): where the
    Triton backend takes x, without autograd (the kernels have no backward; a training step gets the eager
    formulas) and outside ``torch.compile`` (which fuses the eager formulas itself)."""
    return (not torch.is_grad_enabled() and not torch.compiler.is_compiling()
            and select_backend(x.device, x.dtype).name == "triton")


class Residual(NamedTuple):
    """``x + delta * gamma`` with the sum not yet taken: a block's last residual add (LayerScale included), left
    for the next block's first norm to add in its kernel instead of in a launch of its own.

    x, delta: (B,N,C); gamma: (C,). Made only where the fused kernels run (``Block.post_attention(defer=True)``).
    """

    x: torch.Tensor
    delta: torch.Tensor
    gamma: torch.Tensor

    def total(self) -> torch.Tensor:
        return torch.addcmul(self.x, self.delta, self.gamma)


Tokens = Union[torch.Tensor, Residual]  # (B,N,C), summed or not


def summed(x: Tokens) -> torch.Tensor:
    """x as a tensor: a ``Residual``'s sum taken."""
    return x.total() if isinstance(x, Residual) else x


def add_layer_norm_of(x: Tokens, norm: nn.LayerNorm, out_dtype: Optional[torch.dtype] = None):
    """(x summed, norm(x) in ``out_dtype``) with the fused kernel: a ``Residual``'s add taken in the same pass."""
    if isinstance(x, Residual):
        return add_layer_norm(x.x, norm.weight, norm.bias, norm.eps, residual=x.delta, gamma=x.gamma,
                              out_dtype=out_dtype)
    return add_layer_norm(x, norm.weight, norm.bias, norm.eps, out_dtype=out_dtype)


def matmul_dtype(x: torch.Tensor) -> torch.dtype:
    """The dtype a Linear fed x computes in: autocast's for float32 x, else x's."""
    if x.dtype == torch.float32 and torch.is_autocast_enabled(x.device.type):
        return torch.get_autocast_dtype(x.device.type)
    return x.dtype


class Attention(nn.Module):
    """Multi-head self-attention with optional per-head LayerNorm on q and k and 2D RoPE.

    ``forward(x, rope, attend)``: x (B,N,C) -> (B,N,C). q/k are normed and
    rotated before ``attend`` sees them, so a KV memory stores them final.
    """

    def __init__(self, dim: int, num_heads: int, qk_norm: bool = False, norm_eps: float = 1e-5):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim ({dim}) must be divisible by num_heads ({num_heads})")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)

    def project_qkv(self, x: torch.Tensor, rope: Optional[RopeFn] = None):
        """x (B,N,C) -> q, k, v (B,N,H,D), q/k normed and rotated (q/k in v's dtype where one kernel does it)."""
        b, n, _ = x.shape
        qkv = linear(self.qkv, x).reshape(b, n, 3, self.num_heads, self.head_dim)
        if isinstance(self.q_norm, nn.LayerNorm) and isinstance(rope, Rope2D) and fused_kernels(qkv):
            v = qkv[:, :, 2]
            q, k = qk_norm_rope(qkv, self.q_norm.weight, self.q_norm.bias, self.k_norm.weight, self.k_norm.bias,
                                rope.cos[:, 0], rope.sin[:, 0], self.q_norm.eps, out_dtype=v.dtype)
            return q, k, v
        q, k, v = qkv.unbind(2)
        q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q, k = rope(q), rope(k)
        return q, k, v

    def project_out(self, out: torch.Tensor) -> torch.Tensor:
        """Attention output (B,N,H,D) -> (B,N,C)."""
        b, n = out.shape[:2]
        return linear(self.proj, out.reshape(b, n, -1))

    def forward(self, x: torch.Tensor, rope: Optional[RopeFn] = None, attend: Optional[AttendFn] = None) -> torch.Tensor:
        return self.project_out((attend or sdpa)(*self.project_qkv(x, rope)))


class Block(nn.Module):
    """Pre-norm transformer block: x + ls1(attn(norm1 x)); x + ls2(mlp(norm2 x))."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        qk_norm: bool = False,
        norm_eps: float = 1e-5,
        init_values: float = 0.01,
    ):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qk_norm=qk_norm)  # q/k norms keep LayerNorm's default eps
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x: Tokens, rope: Optional[RopeFn] = None, attend: Optional[AttendFn] = None,
                defer: bool = False) -> Tokens:
        """x (B,N,C) or a ``Residual`` -> the block's output (B,N,C); with ``defer`` it may come back as a
        ``Residual`` (where the fused kernels run), for a next block or ``summed``."""
        x, q, k, v = self.pre_attention(x, rope)
        return self.post_attention(x, (attend or sdpa)(q, k, v), defer)

    def pre_attention(self, x: Tokens, rope: Optional[RopeFn] = None):
        """x (B,N,C) or a ``Residual`` -> (x summed, q, k, v (B,N,H,D) in one dtype, q/k normed and rotated)."""
        stream = x.x if isinstance(x, Residual) else x
        if fused_kernels(stream):  # the norm (and the add) in one kernel, in the qkv projection's dtype
            x, h = add_layer_norm_of(x, self.norm1, matmul_dtype(stream))
        else:
            x = summed(x)
            h = self.norm1(x)
        q, k, v = self.attn.project_qkv(h, rope)
        # Under autocast q/k leave their LayerNorm in float32 and v its Linear in half precision;
        # attention (and any KV memory) takes one dtype, v's, as autocast's SDPA would.
        return x, q.to(v.dtype), k.to(v.dtype), v

    def post_attention(self, x: torch.Tensor, out: torch.Tensor, defer: bool = False) -> Tokens:
        """x (B,N,C), attention output (B,N,H,D) -> the block's output (B,N,C), a ``Residual`` if ``defer``
        where the fused kernels run."""
        if fused_kernels(x):  # LayerScale, residual add and norm2 in one kernel
            first = Residual(x, self.attn.project_out(out), self.ls1.gamma)
            x, h = add_layer_norm_of(first, self.norm2, matmul_dtype(x))
            rest = Residual(x, self.mlp(h), self.ls2.gamma)
            return rest if defer else rest.total()
        x = x + self.ls1(self.attn.project_out(out))
        return x + self.ls2(self.mlp(self.norm2(x)))

    def steps(self, x: Tokens, rope: Optional[RopeFn] = None, tag: Any = None, defer: bool = False) -> AttentionSteps:
        """``forward`` as a generator: yields ``(tag, q, k, v)``, is sent the attention output; returns x."""
        pre, post = self.__dict__.get("_compiled_pieces", (self.pre_attention, self.post_attention))
        x, q, k, v = pre(x, rope)
        out = yield tag, q, k, v
        return post(x, out, defer)
