"""The MLP's fc1 with the GELU in its epilogue against cuBLAS then ``F.gelu``, at a frame's rows.

Every aggregator and DINOv2 block multiplies its (B x 1041, 1024) bf16 tokens by fc1 (4096 x 1024) and takes
the exact GELU of the result. ``triton.testing.do_bench_cudagraph`` times ``regvggt.ops.linear_gelu``
(the public op) against ``F.gelu(F.linear(x, w, b))`` (what the eager model runs) and against ``F.linear``
alone (the product's floor without the GELU's pass), each checked against the eager ops first. TFLOP/s
counts the product's 2 M N K. Medians in microseconds. With ``--sweep`` the kernel is also timed at each
of ``TILES`` (``kernels.linear_gelu.Tiles``), each checked first, and the fastest named.

    python benchmarks/bench_linear_gelu.py [--sweep] [--csv benchmarks/out/linear_gelu.csv]
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import torch
import torch.nn.functional as F

TOKENS, N_IN, N_OUT = 1041, 1024, 4096  # a frame's tokens, the blocks' width and fc1's
STREAMS = (1, 2, 4, 8)
# (BLOCK_M, BLOCK_N, BLOCK_K, GROUP_M, warps, stages, programs per SM, epilogue in halves, loops flattened)
TILES = [(128, 256, 64, 8, 8, 3, 1, True, False), (128, 256, 64, 8, 8, 3, 1, True, True),
         (128, 256, 64, 8, 8, 3, 1, False, False), (128, 256, 64, 8, 8, 4, 1, True, False),
         (128, 128, 64, 8, 4, 3, 2, True, False), (128, 128, 64, 8, 4, 3, 2, True, True),
         (128, 128, 64, 8, 8, 4, 1, True, False), (64, 256, 64, 8, 4, 3, 2, True, False),
         (256, 128, 64, 8, 8, 3, 1, True, False)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--csv", default="benchmarks/out/linear_gelu.csv")
    ap.add_argument("--sweep", action="store_true", help="also time the kernel's other tiles")
    args = ap.parse_args(argv)
    if not torch.cuda.is_available():
        print("bench_linear_gelu: no GPU, nothing timed")
        return 0
    from triton.testing import do_bench_cudagraph

    from regvggt.kernels.linear_gelu import default_tiles, linear_gelu as kernel
    from regvggt.ops.linear_gelu import linear_gelu

    card = torch.cuda.get_device_name()
    print(f"bench_linear_gelu: {card}, torch {torch.__version__}, bf16, fc1 {N_IN} -> {N_OUT}")
    print(f"  {'rows':>5} {'ours us':>8} {'TFLOP/s':>7} {'cuBLAS+GELU us':>14} {'ratio':>6} {'cuBLAS alone us':>15}")
    out = Path(args.csv)
    out.parent.mkdir(parents=True, exist_ok=True)
    w = torch.randn(N_OUT, N_IN, device="cuda", dtype=torch.bfloat16) / N_IN**0.5
    b = torch.randn(N_OUT, device="cuda", dtype=torch.bfloat16) / 4
    with out.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["rows", "impl", "us", "tflop_s"])
        for streams in STREAMS:
            rows = streams * TOKENS
            x = torch.randn(rows, N_IN, device="cuda", dtype=torch.bfloat16)
            flop = 2 * rows * N_IN * N_OUT
            eager = lambda: F.gelu(F.linear(x, w, b))  # noqa: E731
            fns = {"ours": lambda: linear_gelu(x, w, b), "cublas_gelu": eager, "cublas": lambda: F.linear(x, w, b)}
            torch.testing.assert_close(fns["ours"](), eager(), rtol=2**-7, atol=2**-7)
            times = {impl: do_bench_cudagraph(fn, rep=200) for impl, fn in fns.items()}
            for impl, ms in times.items():
                writer.writerow([rows, impl, f"{ms * 1e3:.2f}", f"{flop / (ms * 1e-3) / 1e12:.0f}"])
            print(f"  {rows:>5} {times['ours'] * 1e3:>8.2f} {flop / (times['ours'] * 1e-3) / 1e12:>7.0f} "
                  f"{times['cublas_gelu'] * 1e3:>14.2f} {times['cublas_gelu'] / times['ours']:>5.2f}x "
                  f"{times['cublas'] * 1e3:>15.2f}   (default tiles {default_tiles(rows, N_OUT)})")
            if args.sweep:
                swept = {}
                for tiles in TILES:
                    fn = lambda: kernel(x, w, b, tiles=tiles)  # noqa: E731
                    try:
                        torch.testing.assert_close(fn(), eager(), rtol=2**-7, atol=2**-7)
                    except Exception as exc:  # tiles the card cannot hold (shared memory): named, skipped
                        print(f"    tiles {tiles}: {type(exc).__name__}: {str(exc).splitlines()[0][:100]}")
                        continue
                    swept[tiles] = do_bench_cudagraph(fn, rep=100)
                    writer.writerow([rows, "ours_m{}_n{}_k{}_g{}_w{}_s{}_p{}_sub{:d}_flat{:d}".format(*tiles),
                                     f"{swept[tiles] * 1e3:.2f}",
                                     f"{flop / (swept[tiles] * 1e-3) / 1e12:.0f}"])
                ranked = sorted(swept, key=swept.get)
                print("    sweep: " + ", ".join(f"{t}: {swept[t] * 1e3:.2f}" for t in ranked[:4]))
    print(f"rows: {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
