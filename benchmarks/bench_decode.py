"""Kernel 1's one-query launch (the camera trunk's cached attention) against SDPA, and its merge a chunk at a time.

Each of the camera trunk's 16 attentions a frame is one query per head (16 heads, D = 128) over 4 entries of
every past frame plus the current one, float32 with the default heads (bf16 with ``heads_dtype=torch.bfloat16``).
``triton.testing.do_bench_cudagraph`` times ``kernels.attention.attention_with_lse`` over ``[k_cache ; k]`` at
the memory of frames 10, 60, 250, 1,000 and 10,000, with the last split's merge reading
``tuning.DECODE_MERGE_CHUNK`` partials a step (the default) and one at a time (chunk 1), beside
``F.scaled_dot_product_attention`` over the concatenated keys, each checked against SDPA first. Medians in
microseconds. With ``--sweep`` also at other split counts.

    python benchmarks/bench_decode.py [--sweep] [--csv benchmarks/out/decode.csv]
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import torch
import torch.nn.functional as F

HEADS, HEAD_DIM = 16, 128
MEMORY = (40, 240, 1000, 4000, 40000)  # camera entries after frames 10, 60, 250, 1,000 and 10,000
STREAMS = (1, 8)
DTYPES = (torch.float32, torch.bfloat16)
SWEEP_SPLITS = (1, 2, 4, 8, 16, 33, 64)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--csv", default="benchmarks/out/decode.csv")
    ap.add_argument("--sweep", action="store_true", help="also time other split counts")
    args = ap.parse_args(argv)
    if not torch.cuda.is_available():
        print("bench_decode: no GPU, nothing timed")
        return 0
    from triton.testing import do_bench_cudagraph

    from regvggt.kernels import attention_decode, tuning
    from regvggt.kernels.attention import attention_with_lse

    print(f"bench_decode: {torch.cuda.get_device_name()}, torch {torch.__version__}, H={HEADS} D={HEAD_DIM}")
    print(f"  {'B':>2} {'dtype':<9} {'memory':>6} {'splits':>6} {'ours us':>8} {'chunk 1 us':>10} {'SDPA us':>8}")
    out = Path(args.csv)
    out.parent.mkdir(parents=True, exist_ok=True)
    chunk = tuning.DECODE_MERGE_CHUNK
    with out.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["streams", "dtype", "memory", "impl", "splits", "us"])
        for dtype in DTYPES:
            for b in STREAMS:
                for memory in MEMORY:
                    q, k, v = (torch.randn(b, 1, HEADS, HEAD_DIM, device="cuda", dtype=dtype) for _ in range(3))
                    kc, vc = (torch.randn(b, HEADS, memory, HEAD_DIM, device="cuda", dtype=dtype) for _ in range(2))
                    keys, values = torch.cat([kc, k.transpose(1, 2)], 2), torch.cat([vc, v.transpose(1, 2)], 2)
                    sdpa = lambda: F.scaled_dot_product_attention(q.transpose(1, 2), keys, values)  # noqa: E731
                    want = sdpa().transpose(1, 2)
                    tol = 1e-5 if dtype == torch.float32 else 1.6e-2
                    splits, _ = attention_decode.decode_plan(q, k, memory)

                    def timed(impl, fn, n_splits):
                        torch.testing.assert_close(fn()[0], want, rtol=tol, atol=tol)
                        us = do_bench_cudagraph(fn, rep=100) * 1e3
                        writer.writerow([b, str(dtype).removeprefix("torch."), memory, impl, n_splits, f"{us:.2f}"])
                        return us

                    ours = timed("ours", lambda: attention_with_lse(q, k, v, kc, vc), splits)
                    tuning.DECODE_MERGE_CHUNK = 1
                    try:
                        one_by_one = timed("chunk1", lambda: attention_with_lse(q, k, v, kc, vc), splits)
                    finally:
                        tuning.DECODE_MERGE_CHUNK = chunk
                    base = timed("sdpa", lambda: (sdpa(),), 0)
                    print(f"  {b:>2} {str(dtype).removeprefix('torch.'):<9} {memory:>6} {splits:>6} {ours:>8.2f} "
                          f"{one_by_one:>10.2f} {base:>8.2f}")
                    if args.sweep:
                        swept = {n: timed("swept", lambda n=n: attention_with_lse(q, k, v, kc, vc, num_splits=n), n)
                                 for n in SWEEP_SPLITS}
                        print("     splits: " + ", ".join(f"{n}: {us:.2f}" for n, us in swept.items()))
    print(f"rows: {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
