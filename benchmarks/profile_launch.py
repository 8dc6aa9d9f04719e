"""Host time of what users call, beside cuDNN and SDPA: the public API, the internal launchers,
``arena.regulate``, one ``regulated_attention`` step (at one memory length, and along a stream whose
memory grows 10 rows a call from the anchor frame) and ``arena_attention`` (a frame over the anchor
memory, the same over a memory growing 10 rows a call, and the camera trunk's one float32 query, D = 128,
over a memory growing 4 rows a call), at StreamVGGT shapes (bf16, B=1, H=16, D=64, 1041 queries), plus
cProfiles of the public call's launch path.

Columns (medians of 5 rounds):
* ``host us``: wall time per call of 200 calls issued back to back without a sync (the host's
  cost alone: the GPU queue absorbs them);
* ``back-to-back us``: the same 200 calls with a sync at the end, per call (what a loop of calls
  pays: the larger of host and GPU time);
* ``gpu us``: CUDA-graph replay (``do_bench_cudagraph``), the GPU work alone.

    python benchmarks/profile_launch.py [--csv out.csv]
"""

from __future__ import annotations

import argparse
import cProfile
import csv
import io
import pstats
import statistics
import time

import torch
import torch.nn.functional as F
import triton.testing

import regvggt
from regvggt.kernels import _launch
from regvggt.kernels.attention import attention_with_lse
from regvggt.kernels.regulate import regulate

CALLS, ROUNDS = 200, 5


def per_call_us(fn, sync: bool) -> float:
    times = []
    for _ in range(ROUNDS):
        torch.cuda.synchronize()
        t = time.perf_counter()
        for _ in range(CALLS):
            fn()
        if sync:
            torch.cuda.synchronize()
        times.append((time.perf_counter() - t) / CALLS * 1e6)
        torch.cuda.synchronize()
    return statistics.median(times)


def measure(fn) -> tuple[float, float, float]:
    for _ in range(30):
        fn()
    gpu = triton.testing.do_bench_cudagraph(fn, rep=50, return_mode="median") * 1e3
    return per_call_us(fn, sync=False), per_call_us(fn, sync=True), gpu


def filled_arena(heads: int, headdim: int, dtype, rows: int) -> regvggt.KVArena:
    """An arena of ``rows`` random rows; a benchmark sets its length (``_length``) at will below that."""
    arena = regvggt.KVArena(1, heads, headdim, dtype=dtype, device="cuda", capacity=rows)
    arena.append(*(torch.randn(1, rows, heads, headdim, device="cuda", dtype=dtype) for _ in range(2)))
    return arena


def profile(fn, label, n=2000):
    pr = cProfile.Profile()
    pr.enable()
    for _ in range(n):
        fn()
    pr.disable()
    torch.cuda.synchronize()
    s = io.StringIO()
    pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(16)
    print(f"--- cProfile {label} ({n} calls)\n" + "\n".join(s.getvalue().splitlines()[:36]))


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--csv", help="write the rows here too")
    args = parser.parse_args()
    if not torch.cuda.is_available():
        print("profile_launch: needs a CUDA GPU")
        return 0
    dev, dt, n, h, d = "cuda", torch.bfloat16, 1041, 16, 64
    scale = d ** -0.5
    q, k, v = (torch.randn(1, n, h, d, device=dev, dtype=dt) for _ in range(3))
    kc, vc = (torch.randn(1, h, n, d, device=dev, dtype=dt) for _ in range(2))
    idx = regvggt.grid_query_index(28, 37, device=dev)
    qt, kt, vt = (t.transpose(1, 2).contiguous() for t in (q, k, v))
    kt2, vt2 = torch.cat([kc, kt], 2).contiguous(), torch.cat([vc, vt], 2).contiguous()
    cudnn = torch.ops.aten._scaled_dot_product_cudnn_attention
    lse = attention_with_lse(q, k, v, kc, vc, softmax_scale=scale)[1]
    arena_k = torch.empty(1, h, 1 << 16, d, device=dev, dtype=dt)
    arena_v = torch.empty_like(arena_k)
    api_arena = regvggt.KVArena(1, h, d, dtype=dt, device=dev, capacity=1 << 16)
    step_arena = regvggt.KVArena(1, h, d, dtype=dt, device=dev, capacity=1 << 16)

    def api_regulate():
        if len(api_arena) + 10 > api_arena.capacity:
            api_arena.clear()  # inside the preallocated rows: no growth copies in the timing
        api_arena.regulate(q, k, v, lse, saliency_queries=idx, topk=10)

    def api_step():  # one regulated layer at frame 2: memory = the anchor frame
        if len(step_arena) != n:
            step_arena.clear()
            step_arena.append(k, v)
        regvggt.regulated_attention(q, k, v, step_arena, saliency_queries=idx, topk=10)
        step_arena._length = n  # the next call sees the same memory

    stream_arena = regvggt.KVArena(1, h, d, dtype=dt, device=dev, capacity=1 << 16)

    def api_stream_step():  # a stream's regulated layer: 10 more memory rows every call, each length new
        if len(stream_arena) == 0 or len(stream_arena) + 10 > stream_arena.capacity:
            stream_arena.clear()
            stream_arena.append(k, v)
        regvggt.regulated_attention(q, k, v, stream_arena, saliency_queries=idx, topk=10)

    anchor_arena = regvggt.KVArena(1, h, d, dtype=dt, device=dev, capacity=n)
    anchor_arena.append(k, v)
    growing_arena = filled_arena(h, d, dt, 1 << 14)

    def api_arena_stream():  # a global layer's memory, 10 more rows before every call: each length new
        growing_arena._length = n if growing_arena._length + 10 > growing_arena.capacity else growing_arena._length + 10
        regvggt.arena_attention(q, k, v, growing_arena)

    # the camera trunk: one float32 query per head over 4 entries per past frame (4,000 at frame 1,000)
    cq, ck, cv = (torch.randn(1, 1, h, 128, device=dev) for _ in range(3))
    camera_arena = filled_arena(h, 128, torch.float32, 1 << 13)
    camera_arena.truncate(4000)
    cqt, ckt, cvt = cq.transpose(1, 2), torch.cat([camera_arena.k, ck.transpose(1, 2)], 2), \
        torch.cat([camera_arena.v, cv.transpose(1, 2)], 2)

    def api_camera_stream():  # 4 more entries a call, from 4,000 (each length new)
        camera_arena._length = 4000 if camera_arena._length + 4 > camera_arena.capacity else camera_arena._length + 4
        regvggt.arena_attention(cq, ck, cv, camera_arena)

    cases = [
        ("1041x1041", "api flash_attn_with_saliency", lambda: regvggt.flash_attn_with_saliency(q, k, v)),
        ("1041x1041", "kernel attention_with_lse", lambda: attention_with_lse(q, k, v, softmax_scale=scale)),
        ("1041x1041", "cudnn sdpa (lse)", lambda: cudnn(qt, kt, vt, None, True, 0.0, False, False)),
        ("1041x1041", "F.scaled_dot_product_attention", lambda: F.scaled_dot_product_attention(qt, kt, vt)),
        ("1041x2082", "api memory + lse", lambda: regvggt.flash_attn_with_saliency(
            q, k, v, k_cache=kc, v_cache=vc, return_lse=True)),
        ("1041x2082", "api memory + lse + saliency", lambda: regvggt.flash_attn_with_saliency(
            q, k, v, k_cache=kc, v_cache=vc, saliency_queries=idx, return_lse=True)),
        ("1041x2082", "kernel attention_with_lse", lambda: attention_with_lse(q, k, v, kc, vc, softmax_scale=scale)),
        ("1041x2082", "cudnn sdpa (lse)", lambda: cudnn(qt, kt2, vt2, None, True, 0.0, False, False)),
        ("1041x2082", "F.scaled_dot_product_attention", lambda: F.scaled_dot_product_attention(qt, kt2, vt2)),
        ("regulate", "api arena.regulate", api_regulate),
        ("regulate", "kernel regulate", lambda: regulate(q, k, v, lse, idx, 10, arena_k, arena_v, 2082,
                                                         softmax_scale=scale)),
        ("layer 1041x2082", "api regulated_attention", api_step),
        ("layer, stream", "api regulated_attention, memory +10", api_stream_step),
        ("arena 1041x2082", "api arena_attention", lambda: regvggt.arena_attention(q, k, v, anchor_arena)),
        ("arena 1041x2082", "api k_cache=arena.k", lambda: regvggt.flash_attn_with_saliency(
            q, k, v, k_cache=anchor_arena.k, v_cache=anchor_arena.v)),
        ("arena, stream", "api arena_attention, memory +10", api_arena_stream),
        ("camera 1x4001", "api arena_attention", lambda: regvggt.arena_attention(cq, ck, cv, camera_arena)),
        ("camera 1x4001", "F.scaled_dot_product_attention", lambda: F.scaled_dot_product_attention(cqt, ckt, cvt)),
        ("camera, stream", "api arena_attention, memory +4", api_camera_stream),
    ]
    try:  # flash-attn's own call, where it is installed
        from flash_attn import flash_attn_func
    except ImportError:
        print("flash-attn is not installed here: its flash_attn_func is not timed")
    else:
        cases.insert(4, ("1041x1041", "flash-attn flash_attn_func", lambda: flash_attn_func(q, k, v)))
    rows = [(shape, impl, *measure(fn)) for shape, impl, fn in cases]
    previous = _launch.set_fast_launch(False)
    rows.append(("1041x2082", "kernel, Triton's launch path",
                 *measure(lambda: attention_with_lse(q, k, v, kc, vc, softmax_scale=scale))))
    _launch.set_fast_launch(previous)
    print(f"{torch.cuda.get_device_name()}, torch {torch.__version__}, triton {triton.__version__}")
    print(f"{'shape':<16} {'impl':<32} {'host us':>8} {'back-to-back us':>16} {'gpu us':>8}")
    for r in rows:
        print(f"{r[0]:<16} {r[1]:<32} {r[2]:>8.1f} {r[3]:>16.1f} {r[4]:>8.1f}")
    by = {(r[0], r[1]): r for r in rows}
    for shape, api in (("1041x1041", "api flash_attn_with_saliency"), ("1041x2082", "api memory + lse")):
        ratio = by[(shape, "cudnn sdpa (lse)")][3] / by[(shape, api)][3]
        print(f"throughput back to back, {shape}: {ratio:.2f}x cuDNN's")
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(["card", "case", "impl", "host_us", "back_to_back_us", "gpu_us"])
            for r in rows:
                w.writerow([torch.cuda.get_device_name(), *r[:2], *(f"{x:.2f}" for x in r[2:])])
    by_impl = {(shape, impl): fn for shape, impl, fn in cases}
    profile(by_impl[("1041x2082", "api memory + lse + saliency")], "api memory + lse + saliency")
    profile(by_impl[("1041x2082", "kernel attention_with_lse")], "kernel attention_with_lse 1041x2082")
    profile(api_regulate, "api arena.regulate")
    profile(api_camera_stream, "api arena_attention, camera stream", n=1000)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
