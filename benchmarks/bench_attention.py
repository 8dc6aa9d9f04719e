"""Benchmark kernel 1 (attention with LSE over [memory ; current]) against SDPA and FlexAttention.

Shapes follow DESIGN.md section 6 (bf16, H = 16): a StreamVGGT frame (Nq = 1041) over
its own tokens, over the anchor frame (L_qa layers) and over a regulated memory at
t = 1000 (L_qs layers), plus a long square attention at B = 4.

Every implementation returns the LSE. Baselines get the memory and the current frame
already concatenated (outside the timed region), in their (B, H, S, D) layout; ours
reads the two sources in place. Times are CUDA-event medians from
``triton.testing.do_bench`` (L2 flushed before each call).

    python benchmarks/bench_attention.py [--csv PATH] [--shapes NAME ...] [--sweep]

``--sweep`` also times our kernel under alternative tile / warp / stage / split settings
(rows named ``regvggt[...]``) to retune the defaults in kernels/attention.py.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]

# name -> (B, Sq, Sk, L, H, D); the context is L (memory) + Sk (current frame).
SHAPES = {
    "1041x1041": (1, 1041, 1041, 0, 16, 64),
    "1041x2082": (1, 1041, 1041, 1041, 16, 64),
    "1041x12072": (1, 1041, 1041, 11031, 16, 64),
    "B4-8192x8192-D64": (4, 8192, 8192, 0, 16, 64),
    "B4-8192x8192-D128": (4, 8192, 8192, 0, 16, 128),
}

# Alternative launches for --sweep: (block_m, block_n, num_warps, num_stages).
SWEEP_CONFIGS = [
    (128, 64, 4, 3), (128, 64, 4, 4), (128, 64, 8, 3), (128, 128, 8, 2),
    (128, 128, 8, 3), (64, 64, 4, 3), (64, 128, 4, 3),
]
SWEEP_SPLITS = [1, (1, 4), (1, 8), (1, 16), 2, 4, 8]

CSV_COLUMNS = ["card", "torch", "triton", "shape", "impl", "median_us", "p20_us", "p80_us", "tflops"]


def _import_kernel():
    try:
        from regvggt.kernels import attention
    except ImportError:  # source checkout
        sys.path.insert(0, str(ROOT))
        from kernels import attention
    return attention


def _bench(fn):
    """(median, p20, p80) in microseconds, or None if ``fn`` raises."""
    import triton.testing

    try:
        for _ in range(100):  # compile, fill the launch caches, ramp the clocks: do_bench's warm-up is time-boxed
            fn()
        torch.cuda.synchronize()
        ms = triton.testing.do_bench(fn, warmup=25, rep=100, quantiles=[0.5, 0.2, 0.8])
    except Exception as e:  # a baseline missing on this build / card
        print(f"    ({type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''})")
        return None
    return tuple(1e3 * t for t in ms)


def _baselines(qh, kh, vh, scale):
    """Callables returning (out (B,H,Sq,D), lse) on the concatenated (B,H,S,D) inputs."""
    aten = torch.ops.aten

    def cudnn():
        r = aten._scaled_dot_product_cudnn_attention(qh, kh, vh, None, True, 0.0, False, False, scale=scale)
        return r[0], r[1]

    def flash():
        r = aten._scaled_dot_product_flash_attention(qh, kh, vh, 0.0, False, False, scale=scale)
        return r[0], r[1]

    try:
        from torch.nn.attention import flex_attention as fa

        flex_c = torch.compile(fa.flex_attention, dynamic=False)
        if hasattr(fa, "AuxRequest"):
            def flex():
                out, aux = flex_c(qh, kh, vh, scale=scale, return_aux=fa.AuxRequest(lse=True))
                return out, aux.lse
        else:
            def flex():
                return flex_c(qh, kh, vh, scale=scale, return_lse=True)
    except Exception as e:
        def flex(e=e):
            raise RuntimeError(f"flex_attention unavailable: {e}")
    return {"cudnn-sdpa": cudnn, "flash-sdpa": flash, "flex": flex}


def _max_err(a, b):
    return (a.float() - b.float()).abs().max().item()


def run(args):
    import triton

    kattn = _import_kernel()
    card = torch.cuda.get_device_name()
    meta = dict(card=card, torch=torch.__version__, triton=triton.__version__)
    print(f"{card} | torch {torch.__version__} | triton {triton.__version__} | "
          f"{torch.cuda.get_device_properties(0).multi_processor_count} SMs")
    rows = []
    summary = []
    names = args.shapes or list(SHAPES)
    for name in names:
        B, Sq, Sk, L, H, D = SHAPES[name]
        Lk = L + Sk
        flops = 4.0 * B * H * Sq * Lk * D
        scale = 1.0 / math.sqrt(D)
        gen = torch.Generator(device="cuda").manual_seed(0)
        mk = lambda *s: torch.randn(*s, device="cuda", dtype=torch.bfloat16, generator=gen)
        q, k, v = mk(B, Sq, H, D), mk(B, Sk, H, D), mk(B, Sk, H, D)
        kc, vc = (mk(B, H, L, D), mk(B, H, L, D)) if L else (None, None)
        # Baseline inputs: contiguous (B,H,S,D), memory and current frame concatenated.
        qh = q.transpose(1, 2).contiguous()
        kh = torch.cat([kc, k.transpose(1, 2)], 2) if L else k.transpose(1, 2).contiguous()
        vh = torch.cat([vc, v.transpose(1, 2)], 2) if L else v.transpose(1, 2).contiguous()

        plan = kattn.attention_plan(B, Sq, H, D, Sk, L, q.dtype, q.device)
        print(f"\n== {name}: B={B} H={H} D={D} Sq={Sq} L={L} Sk={Sk} (Lk={Lk}) | plan {tuple(plan)}")

        ours = lambda: kattn.attention_with_lse(q, k, v, kc, vc, softmax_scale=scale)
        impls = {"regvggt": ours, **_baselines(qh, kh, vh, scale)}

        # Correctness of ours against the first SDPA that runs.
        out, lse = ours()
        for ref_name in ("flash-sdpa", "cudnn-sdpa"):
            try:
                r_out, r_lse = impls[ref_name]()
                err_out = _max_err(out, r_out.transpose(1, 2))
                err_lse = _max_err(lse, r_lse.reshape(lse.shape))
                print(f"  max |err| vs {ref_name}: out {err_out:.3e}  lse {err_lse:.3e}")
                break
            except Exception as e:
                print(f"  check vs {ref_name} failed: {type(e).__name__}: {str(e)[:120]}")

        results = {}
        for impl, fn in impls.items():
            results[impl] = _bench(fn)
        if args.sweep:
            for bm, bn, nw, ns in SWEEP_CONFIGS:
                for splits in [None] + (SWEEP_SPLITS if Sq * B * H <= 4 * 1041 * 16 else []):
                    sp = "auto" if splits is None else "+".join(map(str, splits)) if isinstance(splits, tuple) else splits
                    tag = f"regvggt[bm{bm}/bn{bn}/w{nw}/s{ns}/splits={sp}]"
                    fn = lambda bm=bm, bn=bn, nw=nw, ns=ns, sp=splits: kattn.attention_with_lse(
                        q, k, v, kc, vc, softmax_scale=scale, num_splits=sp,
                        block_m=bm, block_n=bn, num_warps=nw, num_stages=ns)
                    results[tag] = _bench(fn)

        base = results.get("cudnn-sdpa")
        print(f"  {'impl':44s} {'median us':>10s} {'p20':>9s} {'p80':>9s} {'TFLOP/s':>8s} {'vs cuDNN':>8s}")
        for impl, r in results.items():
            if r is None:
                print(f"  {impl:44s} {'n/a':>10s}")
                continue
            med, p20, p80 = r
            tflops = flops / (med * 1e-6) / 1e12
            speed = f"{base[0] / med:.2f}x" if base else "n/a"
            print(f"  {impl:44s} {med:10.1f} {p20:9.1f} {p80:9.1f} {tflops:8.1f} {speed:>8s}")
            rows.append(dict(meta, shape=name, impl=impl, median_us=f"{med:.2f}", p20_us=f"{p20:.2f}",
                             p80_us=f"{p80:.2f}", tflops=f"{tflops:.1f}"))
        if results.get("regvggt") and base:
            summary.append((name, results["regvggt"][0], base[0]))
        del q, k, v, kc, vc, qh, kh, vh
        torch.cuda.empty_cache()

    if summary:
        print("\nregvggt vs cuDNN SDPA (median):")
        for name, ours_us, cudnn_us in summary:
            print(f"  {name:20s} {ours_us:9.1f} us vs {cudnn_us:9.1f} us  -> {cudnn_us / ours_us:.2f}x")

    path = Path(args.csv)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        w.writeheader()
        w.writerows(rows)
    print(f"\nwrote {path}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--csv", default=str(ROOT / "benchmarks" / "out" / "attention.csv"))
    p.add_argument("--shapes", nargs="*", choices=list(SHAPES), help="subset of shapes (default: all)")
    p.add_argument("--sweep", action="store_true", help="also time alternative launch settings of ours")
    args = p.parse_args(argv)
    if not torch.cuda.is_available() or os.environ.get("TRITON_INTERPRET") == "1":
        print("bench_attention: needs a CUDA GPU (and TRITON_INTERPRET unset); nothing to do.")
        return 0
    run(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
