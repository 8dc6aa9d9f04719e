"""Quick start: stream frames through regulated attention and watch the memory stay small.

    python benchmarks/quickstart.py    # GPU: StreamVGGT-sized frames (N=1041, 16 heads), Triton kernels
                                       # CPU: small frames, the same kernels in the Triton interpreter

Every frame's output is compared with the pure-PyTorch reference of the same
step; memory is the arena's, beside what a full KV cache would hold.
"""

from __future__ import annotations

import argparse
import os
import time

import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")  # before triton is imported

import regvggt


def reference_attention(q, k, v, mem_k, mem_v):
    """softmax(q [mem_k ; k]^T / sqrt(d)) [mem_v ; v] in float32; q, k, v (B, S, H, D), memory (B, H, L, D)."""
    qh, kh, vh = (t.transpose(1, 2).float() for t in (q, k, v))
    if mem_k is not None:
        kh, vh = torch.cat([mem_k.float(), kh], dim=2), torch.cat([mem_v.float(), vh], dim=2)
    probs = torch.softmax(qh @ kh.transpose(-1, -2) / q.shape[-1] ** 0.5, dim=-1)
    return (probs @ vh).transpose(1, 2)


def pick_backend(device: torch.device, dtype: torch.dtype):
    """"triton" when the Triton kernels run on these tensors, else None (the best available backend)."""
    x = torch.zeros(1, 16, 1, 64, device=device, dtype=dtype)
    try:
        regvggt.flash_attn_with_saliency(x, x, x, backend="triton")
        return "triton"
    except RuntimeError as exc:
        print(f"(Triton kernels unavailable: {exc})")
        return None


def main() -> int:
    cuda = torch.cuda.is_available()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=200 if cuda else 8)
    p.add_argument("--grid", type=int, nargs=2, default=(28, 37) if cuda else (6, 7), metavar=("H", "W"))
    p.add_argument("--heads", type=int, default=16 if cuda else 4)
    p.add_argument("--retention", type=float, default=0.01 if cuda else 0.1)
    args = p.parse_args()

    device = torch.device("cuda" if cuda else "cpu")
    dtype = torch.bfloat16 if cuda else torch.float32
    gh, gw = args.grid
    n, h, d = 5 + gh * gw, args.heads, 64
    topk = max(1, int(args.retention * n))
    idx = regvggt.grid_query_index(gh, gw, stride=2, offset=5, device=device)
    backend = pick_backend(device, dtype)
    print(f"device {device}, {dtype}, backend {backend or 'auto'}: {args.frames} frames of N={n} tokens, "
          f"{h} heads, keep top-{topk} per head per frame from {idx.numel()} sampled queries")

    arena = regvggt.KVArena(1, h, d, dtype=dtype, device=device)
    worst, seconds = 0.0, []
    print(f"{'frame':>6} {'tokens/head':>12} {'arena MiB':>10} {'full-cache MiB':>15} {'max |err|':>10} {'ms':>8}")
    for t in range(args.frames):
        q, k, v = (torch.randn(1, n, h, d, device=device, dtype=dtype) for _ in range(3))
        mem_k, mem_v = (arena.k.clone(), arena.v.clone()) if len(arena) else (None, None)
        if cuda:
            torch.cuda.synchronize()
        start = time.perf_counter()
        out = regvggt.regulated_attention(q, k, v, arena, saliency_queries=idx, topk=topk, backend=backend)
        if cuda:
            torch.cuda.synchronize()
        seconds.append(time.perf_counter() - start)
        want = reference_attention(q, k, v, mem_k, mem_v)
        err = (out.float() - want).abs().max().item()
        worst = max(worst, err)
        full = 2 * (t + 1) * n * h * d * k.element_size() / 2**20
        if t < 3 or (t + 1) % max(1, args.frames // 8) == 0:
            print(f"{t + 1:>6} {len(arena):>12} {arena.used_bytes / 2**20:>10.2f} {full:>15.2f} {err:>10.2e} "
                  f"{seconds[-1] * 1e3:>8.2f}")
    print(f"memory: {len(arena)} tokens per head (= N + (T-1)*k = {n + (args.frames - 1) * topk}), "
          f"{arena.used_bytes / 2**20:.2f} MiB vs {full:.2f} MiB for a full cache; worst |err| {worst:.2e}")
    return 0 if worst < (5e-2 if dtype == torch.bfloat16 else 1e-4) else 1


if __name__ == "__main__":
    raise SystemExit(main())
