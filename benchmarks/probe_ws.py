"""Probe the warp-specialized kernel 1 (kernels/attention_ws.py) on a GPU, one stage at a time.

Its first launch hung on an H100 (host-built TMA descriptors, B=4 8192^2 D=128). This
prints a line after each stage, so a run killed by ``timeout`` shows where it stopped:
the compile alone (``warmup``), the first launch and its sync, the result against
``attention_with_lse``, then do_bench medians of both. Run each case in its own
process with a timeout (benchmarks/gpu_suite.sh step ``ws_probe``):

    timeout 60 python benchmarks/probe_ws.py --descriptors device --shape 1,1024,64
    REGVGGT_EXPERIMENTAL_WS=1 timeout 60 python benchmarks/probe_ws.py --descriptors host --shape 1,1024,64
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_attention import _import_kernel  # noqa: E402  (installed kernels, or the checkout's)


def _stage(t0: float, what: str) -> None:
    print(f"  {time.perf_counter() - t0:7.2f} s  {what}", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--descriptors", choices=("device", "host"), default="device")
    ap.add_argument("--shape", default="1,1024,64", help="B,S,D (H = 16, Sq = Sk = S)")
    ap.add_argument("--no-time", action="store_true", help="stop after the correctness check")
    args = ap.parse_args()
    if not torch.cuda.is_available():
        print("probe_ws: no CUDA GPU visible. Nothing to do.")
        return 0
    kattn, kws = _import_kernel("attention"), _import_kernel("attention_ws")

    B, S, D = (int(x) for x in args.shape.split(","))
    H, scale = 16, D**-0.5
    print(f"probe_ws: descriptors={args.descriptors} B={B} S={S} H={H} D={D} "
          f"{kws.GPU_OPT_IN}={os.environ.get(kws.GPU_OPT_IN)}", flush=True)
    g = torch.Generator(device="cuda").manual_seed(0)
    q, k, v = (torch.randn(B, S, H, D, device="cuda", generator=g, dtype=torch.bfloat16) for _ in range(3))
    if not kws.supported(q, k):
        print("  not supported here (sm_90 and the opt-in are needed)")
        return 1
    t0 = time.perf_counter()
    out, lse = kws.attention_ws(q, k, v, softmax_scale=scale, descriptors=args.descriptors)
    _stage(t0, "compiled and launched (returned to the host)")
    torch.cuda.synchronize()
    _stage(t0, "first launch finished (synchronized)")
    ref_out, ref_lse = kattn.attention_with_lse(q, k, v, softmax_scale=scale)
    err_out = (out.float() - ref_out.float()).abs().max().item()
    err_lse = (lse - ref_lse).abs().max().item()
    _stage(t0, f"max |err| vs attention_with_lse: out {err_out:.3e}  lse {err_lse:.3e}")
    if args.no_time:
        return 0
    from triton.testing import do_bench

    ws = do_bench(lambda: kws.attention_ws(q, k, v, softmax_scale=scale, descriptors=args.descriptors),
                  warmup=25, rep=200, return_mode="median")
    ours = do_bench(lambda: kattn.attention_with_lse(q, k, v, softmax_scale=scale), warmup=25, rep=200,
                    return_mode="median")
    flops = 4.0 * B * H * S * S * D
    print(f"  do_bench median: ws {ws * 1e3:.1f} us ({flops / ws / 1e9:.0f} TFLOP/s), "
          f"attention_with_lse {ours * 1e3:.1f} us ({flops / ours / 1e9:.0f} TFLOP/s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
