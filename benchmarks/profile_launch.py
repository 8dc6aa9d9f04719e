"""Where a kernel call's host time goes: wall time per call, a cProfile of the
launch path, and GPU-only times from CUDA-graph replays (ours beside cuDNN).
Rows ``*-triton-launch`` take Triton's own launch path
(``regvggt.kernels._launch.set_fast_launch(False)``) instead of our cached compiled-kernel launch.

    python benchmarks/profile_launch.py
"""

from __future__ import annotations

import contextlib
import cProfile
import io
import pstats
import time

import torch
import triton.testing

import regvggt
from regvggt.kernels import _launch
from regvggt.kernels.attention import attention_with_lse
from regvggt.kernels.regulate import regulate


def wall_us(fn, n=300):
    for _ in range(20):
        fn()
    torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    torch.cuda.synchronize()
    return (time.perf_counter() - t) / n * 1e6


def profile(fn, label, n=300):
    pr = cProfile.Profile()
    pr.enable()
    for _ in range(n):
        fn()
    pr.disable()
    torch.cuda.synchronize()
    s = io.StringIO()
    pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(12)
    print(f"--- cProfile {label} ({n} calls)\n" + "\n".join(s.getvalue().splitlines()[:40]))


@contextlib.contextmanager
def triton_launch_path(enabled: bool):
    """Triton's own ``kernel[grid](...)`` path (``enabled``) or our cached compiled-kernel launch."""
    previous = _launch.set_fast_launch(not enabled)
    try:
        yield
    finally:
        _launch.set_fast_launch(previous)


def time_all(fn):
    """-> (host wall us/call, do_bench median us, CUDA-graph replay median us)."""
    g = triton.testing.do_bench_cudagraph(fn, rep=50, return_mode="median") * 1e3
    e = triton.testing.do_bench(fn, warmup=25, rep=100, return_mode="median") * 1e3
    return wall_us(fn), e, g


def main():
    if not torch.cuda.is_available():
        print("profile_launch: needs a CUDA GPU")
        return 0
    dev, dt = "cuda", torch.bfloat16
    n, h, d = 1041, 16, 64
    scale = d ** -0.5
    q, k, v = (torch.randn(1, n, h, d, device=dev, dtype=dt) for _ in range(3))
    rows = []
    for L in (0, 1041, 11031):
        kc = torch.randn(1, h, L, d, device=dev, dtype=dt) if L else None
        vc = torch.randn(1, h, L, d, device=dev, dtype=dt) if L else None
        ours = lambda: attention_with_lse(q, k, v, kc, vc, softmax_scale=scale)  # noqa: E731
        api = lambda: regvggt.flash_attn_with_saliency(q, k, v, kc, vc, return_lse=True)  # noqa: E731
        qt, kt, vt = q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)
        if L:
            kt, vt = torch.cat([kc, kt], 2).contiguous(), torch.cat([vc, vt], 2).contiguous()
        qt = qt.contiguous()
        cudnn = lambda: torch.ops.aten._scaled_dot_product_cudnn_attention(qt, kt, vt, None, True, 0.0, False, False)  # noqa: E731
        for name, fn in (("kernel", ours), ("api", api), ("cudnn", cudnn)):
            rows.append((f"1041x{L + n}", name, *time_all(fn)))
        for name, fn in (("kernel", ours), ("api", api)):
            with triton_launch_path(True):
                rows.append((f"1041x{L + n}", f"{name}-triton-launch", *time_all(fn)))
    arena_k = torch.empty(1, h, 4096, d, device=dev, dtype=dt)
    arena_v = torch.empty_like(arena_k)
    idx = regvggt.grid_query_index(28, 37, device=dev)
    lse = attention_with_lse(q, k, v, softmax_scale=scale)[1]
    reg = lambda: regulate(q, k, v, lse, idx, 10, arena_k, arena_v, 2082, softmax_scale=scale)  # noqa: E731
    rows.append(("regulate", "kernel", *time_all(reg)))
    with triton_launch_path(True):
        rows.append(("regulate", "kernel-triton-launch", *time_all(reg)))
    api_arena = regvggt.KVArena(1, h, d, dtype=dt, device=dev, capacity=1 << 16)

    def api_regulate():  # the public call, arena bookkeeping included
        if len(api_arena) + 10 > api_arena.capacity:
            api_arena.clear()  # stay inside the preallocated rows: no growth copies in the timing
        api_arena.regulate(q, k, v, lse, saliency_queries=idx, topk=10)

    rows.append(("regulate", "api", *time_all(api_regulate)))
    # the camera trunk's cached attention: one fp32 query per head over 4 entries per past frame
    for L in (4000, 40000):
        cq, ck, cv = (torch.randn(1, 1, 16, 128, device=dev) for _ in range(3))
        ckc, cvc = (torch.randn(1, 16, L, 128, device=dev) for _ in range(2))
        full_k, full_v = torch.cat([ckc, ck.transpose(1, 2)], 2), torch.cat([cvc, cv.transpose(1, 2)], 2)
        api = lambda: regvggt.flash_attn_with_saliency(cq, ck, cv, ckc, cvc)  # noqa: E731
        sdpa = lambda: torch.nn.functional.scaled_dot_product_attention(cq.transpose(1, 2), full_k, full_v)  # noqa: E731
        for name, fn in (("api", api), ("sdpa", sdpa)):
            rows.append((f"cam fp32 1x{L + 1}", name, *time_all(fn)))
    a, b = (torch.randn(8192, 8192, device=dev, dtype=dt) for _ in range(2))
    mm = triton.testing.do_bench(lambda: a @ b, warmup=25, rep=200, return_mode="median") * 1e-3
    print(f"card bf16 matmul 8192^3: {2 * 8192**3 / mm / 1e12:.0f} TFLOP/s (the compute ceiling)")
    print(f"{'shape':<18} {'impl':<22} {'host wall us/call':>18} {'do_bench us':>12} {'cuda-graph us':>14}")
    for r in rows:
        print(f"{r[0]:<18} {r[1]:<22} {r[2]:>18.1f} {r[3]:>12.1f} {r[4]:>14.1f}")
    kc = torch.randn(1, h, 1041, d, device=dev, dtype=dt)
    profile(lambda: attention_with_lse(q, k, v, kc, kc, softmax_scale=scale), "attention_with_lse 1041x2082")
    profile(reg, "regulate")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
