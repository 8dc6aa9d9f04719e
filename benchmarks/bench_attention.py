"""Benchmark kernel 1 (attention with LSE over [memory ; current]) against SDPA and FlexAttention.

Shapes (bf16, H = 16): a StreamVGGT frame (Nq = 1041) over
its own tokens, over the anchor frame (L_qa layers) and over a regulated memory at
t = 1000 and t = 10,000 (L_qs layers), plus a long square attention at B = 4.

Every implementation returns the LSE. Baselines get the memory and the current frame
already concatenated (outside the timed region), in their (B, H, S, D) layout; ours
reads the two sources in place. Times are CUDA-event medians from
``triton.testing.do_bench`` (L2 flushed before each call; the host's launch cost shows
where it exceeds the GPU work) and from CUDA-graph replays (``do_bench_cudagraph``:
the GPU work alone). ``regvggt`` is the internal launcher ``attention_with_lse``,
``regvggt-api`` the public ``flash_attn_with_saliency`` users call. ``regvggt-ws`` is the warp-specialized variant (kernels/attention_ws.py)
where it applies (no memory); where ``regvggt`` itself routes to it (long D = 128 grids),
``regvggt-uniform`` is the uniform kernel 1. On the shapes with a memory, ``regvggt+regulate`` is one
regulated layer: kernel 1, then kernel 2 (saliency of the 2x2-grid queries, top-10,
gather into an arena) on its LSE.

    python benchmarks/bench_attention.py [--csv PATH] [--shapes NAME ...] [--sweep]

``--sweep`` also times our kernel under alternative tile / warp / stage / split settings
(rows named ``regvggt[...]``) to retune the defaults in kernels/tuning.py.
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
    "1041x102072": (1, 1041, 1041, 101031, 16, 64),  # a regulated layer's memory at frame 10,000
    "B8-1041x1041": (8, 1041, 1041, 0, 16, 64),  # 8 streams' frame and DINOv2 blocks
    "B8-1041x2082": (8, 1041, 1041, 1041, 16, 64),  # 8 streams' global blocks over the first frame
    "B4-8192x8192-D64": (4, 8192, 8192, 0, 16, 64),
    "B4-8192x8192-D128": (4, 8192, 8192, 0, 16, 128),
}

# Alternative launches for --sweep: (block_m, block_n, num_warps, num_stages).
SWEEP_CONFIGS = [
    (128, 64, 4, 3), (128, 64, 4, 4), (128, 64, 8, 3), (128, 128, 8, 2),
    (128, 128, 8, 3), (64, 64, 4, 3), (64, 128, 4, 3),
]
# The warp-specialized kernel's alternatives to its defaults per head dim (no memory, non-causal shapes):
# (block_m, block_n, producer warps, stages).
WS_CONFIGS = {64: [(128, 64, 4, 2), (256, 64, 4, 2)], 128: [(128, 64, 4, 2), (256, 64, 4, 2)]}  # <= 2 stages
SWEEP_SPLITS = [1, (1, 4), (1, 8), (1, 16), 2, (2, 6), 4, 8]

CSV_COLUMNS = ["card", "torch", "triton", "shape", "impl", "median_us", "p20_us", "p80_us", "tflops", "gbps",
               "graph_median_us"]
GRID_H, GRID_W, SPECIAL, TOPK = 28, 37, 5, 10  # the 518x392 frame: 5 special tokens + 28 x 37 patches


def _bench(fn, graph=True):
    """(median, p20, p80, CUDA-graph median) in microseconds, or None if ``fn`` raises."""
    import triton.testing

    try:
        for _ in range(100):  # compile, fill the launch caches, ramp the clocks: do_bench's warm-up is time-boxed
            fn()
        torch.cuda.synchronize()
        ms = triton.testing.do_bench(fn, warmup=25, rep=100, quantiles=[0.5, 0.2, 0.8])
    except Exception as e:  # a baseline missing on this build / card
        print(f"    ({type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''})")
        return None
    g = float("nan")
    if graph:
        try:
            g = triton.testing.do_bench_cudagraph(fn, rep=50, return_mode="median")
        except Exception as e:  # not capturable: no GPU-only time
            print(f"    (no CUDA-graph time: {type(e).__name__})")
    return tuple(1e3 * t for t in ms) + (1e3 * g,)


BASELINES = ("cudnn-sdpa", "flash-sdpa", "flex")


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


def _agrees(tag, fn, out, lse, tol=1.6e-2):
    """Whether an alternative launch returns our default's result (bf16 rounding apart); says so if not."""
    alt_out, alt_lse = fn()
    err_out, err_lse = _max_err(alt_out, out), _max_err(alt_lse, lse)
    if not (err_out <= tol and err_lse <= 1e-3):  # NaN fails too
        print(f"  {tag}: WRONG (max |err| vs the default: out {err_out:.3e}, lse {err_lse:.3e}); not timed")
        return False
    return True


def _regulated_layer(q, k, v, kc, vc, scale):
    """Kernel 1 over [memory ; frame], then kernel 2 on its LSE into a separate arena (rows fixed per call)."""
    from regvggt import grid_query_index
    from regvggt.kernels import attention as kattn
    from regvggt.kernels import regulate as kreg

    B, _, H, D = q.shape
    idx = grid_query_index(GRID_H, GRID_W, stride=2, offset=SPECIAL, device=q.device)
    arena_k = torch.zeros(B, H, TOPK, D, device=q.device, dtype=q.dtype)
    arena_v = torch.zeros_like(arena_k)

    def layer():
        out, lse = kattn.attention_with_lse(q, k, v, kc, vc, softmax_scale=scale)
        kreg.regulate(q, k, v, lse, idx, TOPK, arena_k, arena_v, 0, softmax_scale=scale)
        return out, lse

    return layer


def run(args):
    import triton

    from regvggt.kernels import attention as kattn
    from regvggt.kernels import attention_ws as kws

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
        flops = 4.0 * B * H * Sq * Lk * D  # QK^T and PV, 2 flops per multiply-add
        hbm_bytes = 2.0 * (2 * B * Sq * H * D + 2 * B * Lk * H * D) + 4.0 * B * H * Sq  # bf16 q, out, k, v once; fp32 LSE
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
        routed = kws.preferred(q, k, v, kc)  # "regvggt" is then the warp-specialized kernel
        print(f"\n== {name}: B={B} H={H} D={D} Sq={Sq} L={L} Sk={Sk} (Lk={Lk}) | "
              + ("routed to the warp-specialized kernel" if routed else f"plan {tuple(plan)}"))

        ours = lambda: kattn.attention_with_lse(q, k, v, kc, vc, softmax_scale=scale)
        import regvggt

        api = lambda: regvggt.flash_attn_with_saliency(q, k, v, softmax_scale=scale, k_cache=kc, v_cache=vc,  # noqa: E731
                                                       return_lse=True)
        impls = {"regvggt": ours, "regvggt-api": lambda: tuple(api()[:2]),
                 **{n: f for n, f in _baselines(qh, kh, vh, scale).items() if n in args.baselines}}
        if kws.supported(q, k, kc):
            impls["regvggt-ws"] = lambda: kws.attention_ws(q, k, v, softmax_scale=scale)
        if routed:  # the uniform kernel 1 too
            impls["regvggt-uniform"] = lambda: kattn.attention_with_lse(q, k, v, kc, vc, softmax_scale=scale,
                                                                        num_splits=1)
        if L and Sk == SPECIAL + GRID_H * GRID_W:
            impls["regvggt+regulate"] = _regulated_layer(q, k, v, kc, vc, scale)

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
        if "regvggt-ws" in impls:
            ws_out, ws_lse = impls["regvggt-ws"]()
            print(f"  regvggt-ws max |err| vs regvggt: out {_max_err(ws_out, out):.3e}  lse {_max_err(ws_lse, lse):.3e}")

        results = {}
        for impl, fn in impls.items():
            results[impl] = _bench(fn, graph=impl != "flex")  # a compiled callable is not ours to capture
        if "regvggt-ws" in impls and Sq >= 4096:  # its alternative tiles too, while it is experimental
            for bm, bn, nw, ns in WS_CONFIGS[D]:
                fn = lambda bm=bm, bn=bn, nw=nw, ns=ns: kws.attention_ws(
                    q, k, v, softmax_scale=scale, block_m=bm, block_n=bn, num_warps=nw, num_stages=ns)
                tag = f"regvggt-ws[bm{bm}/bn{bn}/w{nw}/s{ns}]"
                results[tag] = _bench(fn) if _agrees(tag, fn, out, lse) else None
        if args.sweep:
            for bm, bn, nw, ns in SWEEP_CONFIGS:
                for splits in [None] + (SWEEP_SPLITS if Sq * B * H <= 4 * 1041 * 16 else []):
                    sp = "auto" if splits is None else "+".join(map(str, splits)) if isinstance(splits, tuple) else splits
                    tag = f"regvggt[bm{bm}/bn{bn}/w{nw}/s{ns}/splits={sp}]"
                    fn = lambda bm=bm, bn=bn, nw=nw, ns=ns, sp=splits: kattn.attention_with_lse(
                        q, k, v, kc, vc, softmax_scale=scale, num_splits=sp,
                        block_m=bm, block_n=bn, num_warps=nw, num_stages=ns)
                    results[tag] = _bench(fn) if _agrees(tag, fn, out, lse) else None

        base = results.get("cudnn-sdpa")
        print(f"  {'impl':44s} {'median us':>10s} {'p20':>9s} {'p80':>9s} {'TFLOP/s':>8s} {'GB/s':>7s}"
              f" {'vs cuDNN':>8s} {'graph us':>9s} {'vs cuDNN':>8s}   (TFLOP/s, GB/s: kernel 1's work over the median)")
        for impl, r in results.items():
            if r is None:
                print(f"  {impl:44s} {'n/a':>10s}")
                continue
            med, p20, p80, graph = r
            tflops = flops / (med * 1e-6) / 1e12
            gbps = hbm_bytes / (med * 1e-6) / 1e9
            speed = f"{base[0] / med:.2f}x" if base else "n/a"
            graph_speed = f"{base[3] / graph:.2f}x" if base else "n/a"
            print(f"  {impl:44s} {med:10.1f} {p20:9.1f} {p80:9.1f} {tflops:8.1f} {gbps:7.0f} {speed:>8s}"
                  f" {graph:9.1f} {graph_speed:>8s}")
            rows.append(dict(meta, shape=name, impl=impl, median_us=f"{med:.2f}", p20_us=f"{p20:.2f}",
                             p80_us=f"{p80:.2f}", tflops=f"{tflops:.1f}", gbps=f"{gbps:.0f}",
                             graph_median_us=f"{graph:.2f}"))
        for impl in ("regvggt", "regvggt-ws", "regvggt-uniform", "regvggt+regulate"):
            if results.get(impl) and base:
                summary.append((name, impl, results[impl], base))
        impl = "regvggt+regulate"
        if results.get(impl) and results.get("regvggt"):
            layer, alone = results[impl][3], results["regvggt"][3]
            print(f"  {impl}: kernel 2 adds {layer - alone:.1f} us = {(layer - alone) / alone:.2f} of"
                  f" kernel 1's {alone:.1f} us (CUDA graph)")
        del q, k, v, kc, vc, qh, kh, vh
        torch.cuda.empty_cache()

    if summary:
        print("\nvs cuDNN SDPA, medians (do_bench | CUDA graph):")
        for name, impl, ours_t, cudnn_t in summary:
            print(f"  {name:20s} {impl:27s} {ours_t[0]:8.1f} vs {cudnn_t[0]:8.1f} us -> {cudnn_t[0] / ours_t[0]:.2f}x"
                  f" | {ours_t[3]:8.1f} vs {cudnn_t[3]:8.1f} us -> {cudnn_t[3] / ours_t[3]:.2f}x")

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
    p.add_argument("--baselines", nargs="*", default=list(BASELINES), choices=list(BASELINES),
                   help="baselines to time (default: all; cuDNN is what the targets compare with)")
    args = p.parse_args(argv)
    if not torch.cuda.is_available() or os.environ.get("TRITON_INTERPRET") == "1":
        print("bench_attention: needs a CUDA GPU (and TRITON_INTERPRET unset); nothing to do.")
        return 0
    run(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
