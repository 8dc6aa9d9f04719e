"""Kernel 2 benchmark: fused saliency + top-k + gather into the arena, one StreamVGGT layer.

Shape: B=1, H=16, D=64, one 518x392 frame (N = 5 + 28*37 = 1041 tokens), a memory
of L=1041 tokens, sampled queries = the 2x2 grid of the 28x37 patches (266),
topk=10, bf16. Every row is timed twice: ``triton.testing.do_bench`` (L2 flushed
between calls; host launch cost shows when it exceeds the GPU work) and CUDA-graph
replays (``do_bench_cudagraph``: the GPU work alone, which the "<= 15% of attention"
target is about), with TFLOP/s and GB/s from the explicit counts of ``_work``:

* triton_fused        -- kernels/regulate.py, one launch (default config, then a sweep, each
                         setting checked against the default's choice before it is timed, then
                         the default again; with the sweep's fastest setting it also times topk=1
                         and 20: the tail's fixed cost and cost per pick)
* triton_saliency     -- the saliency pass alone, for context (the sweep also times it over the
                         first one and two query tiles: its fixed cost and cost per query tile)
* eager_reference     -- regulate_reference on the GPU (materializes the scores)
* cpp_gather_append   -- the C++/CUDA gather-append alone (if regvggt._C has CUDA)
* cudnn_attention_lse -- attention of the frame over [memory; frame] with LSE (context)
* regvggt_attention_lse -- kernel 1 on the same frame: "/ k1" is each row's GPU time over it
* layer_*             -- the regulated layer: kernel 1, then kernel 2 on its LSE (default and
                         the sweep's fastest setting); its flop and byte counts are kernel 1's

    python benchmarks/bench_regulate.py [--csv benchmarks/out/regulate.csv]
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

import torch

B, H, D, PH, PW, SPECIAL, L, TOPK = 1, 16, 64, 28, 37, 5, 1041, 10
TILES = [  # (block_n, block_m, num_warps, num_stages); the kernel's default for D = 64 is skipped
    (32, 128, 4, 3), (32, 64, 8, 4), (32, 64, 4, 3),  # D = 128's 64-query tiles, and their 4-warp variant
    (32, 128, 4, 2), (32, 128, 4, 4), (32, 128, 8, 3), (16, 128, 4, 3), (64, 128, 4, 3),
    (32, 256, 4, 2), (32, 256, 8, 3), (16, 256, 8, 3),  # 2 tile steps
]
SWEEP = (
    [dict(block_n=bn, block_m=bm, num_warps=w, num_stages=st) for bn, bm, w, st in TILES]
    + [dict(max_picks=0)]  # the default tiles, picks ranked through the index row
)
TAIL_PICKS = (1, 20)  # timed with the fastest config
SHORT = dict(block_n="bn", block_m="bm", num_warps="w", num_stages="s", max_picks="picks")


def _config_name(cfg: dict) -> str:
    return "_".join(SHORT[key] if val is True else f"{SHORT[key]}{val}" for key, val in cfg.items())


def _work(name: str, nq: int, sk: int, attention_name: str) -> tuple[float, float]:
    """(flops, HBM bytes) of one row's call, each tensor crossing once (bf16 = 2 bytes):

    * regulate (topk picks): 2*B*H*Nq*Sk*D flops for the sampled scores (the exp and sums
      not counted); reads the Nq sampled q rows, the Sk keys, Nq LSE floats and the topk
      chosen K/V rows, writes those rows into the arena and topk int64 indices;
    * saliency: the same scores; reads q rows, keys and LSE, writes Sk floats;
    * gather-append: topk K/V rows read and written, the indices read;
    * attention: 4*B*H*Sq*(L+Sq)*D flops; q, out, [memory; frame] K/V, fp32 LSE.
    """
    bh, row = B * H, 2.0 * D
    if name in (attention_name, "regvggt_attention_lse") or name.startswith("layer_"):
        return 4.0 * bh * sk * (L + sk) * D, bh * (2 * sk * row + 2 * (L + sk) * row + 4.0 * sk)
    if name == "cpp_gather_append":
        return 0.0, bh * (4 * TOPK * row + 8.0 * TOPK)
    if name.startswith("triton_saliency"):
        nq = int(name[len("triton_saliency_q"):]) if name.startswith("triton_saliency_q") else nq
        return 2.0 * bh * nq * sk * D, bh * (nq * row + sk * row + 4.0 * nq + 4.0 * sk)
    topk = int(name[len("triton_fused_topk"):]) if name.startswith("triton_fused_topk") else TOPK
    return 2.0 * bh * nq * sk * D, bh * (nq * row + sk * row + 4.0 * nq + 4 * topk * row + 8.0 * topk)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--csv", default="benchmarks/out/regulate.csv", help="where to write the CSV")
    ap.add_argument("--no-sweep", action="store_true", help="time the default kernel config only")
    args = ap.parse_args()
    if not torch.cuda.is_available():
        print("bench_regulate: no CUDA GPU visible; this benchmark runs on a GPU only. Nothing to do.")
        return 0

    import triton
    from triton.testing import do_bench, do_bench_cudagraph

    from regvggt import grid_query_index
    from regvggt.kernels import attention as ka
    from regvggt.kernels import regulate as kr
    from regvggt.ops import gather_append as native
    from regvggt.ops.reference import gather_append_reference, regulate_reference, saliency_reference, topk_reference

    dev = torch.device("cuda")
    torch.manual_seed(0)
    S = SPECIAL + PH * PW
    scale = 1.0 / math.sqrt(D)
    dt = torch.bfloat16
    q, k, v = (torch.randn(B, S, H, D, device=dev).to(dt) for _ in range(3))
    mem_k, mem_v = (torch.randn(B, H, L, D, device=dev).to(dt) for _ in range(2))
    idx = grid_query_index(PH, PW, stride=2, offset=SPECIAL, device=dev)
    capacity = L + 64 * TOPK
    arena_k = torch.zeros(B, H, capacity, D, device=dev, dtype=dt)
    arena_v = torch.zeros_like(arena_k)
    arena_k[:, :, :L], arena_v[:, :, :L] = mem_k, mem_v
    start = L

    # exact fp32 LSE over [memory; frame] from the same bf16 values
    kk = torch.cat([mem_k, k.transpose(1, 2)], dim=2)
    vv = torch.cat([mem_v, v.transpose(1, 2)], dim=2)
    qh = q.transpose(1, 2)
    lse = torch.logsumexp((qh.float() @ kk.float().transpose(-1, -2)) * scale, dim=-1)  # (B,H,S)

    def cudnn_attention():
        return torch.ops.aten._scaled_dot_product_cudnn_attention(qh, kk, vv, None, True, 0.0, False, False,
                                                                   scale=scale)

    attention, attention_name = cudnn_attention, "cudnn_attention_lse"
    try:
        att_lse = cudnn_attention()[1].reshape(B, H, S).float()
    except RuntimeError as exc:  # no cuDNN attention on this build/card: fall back to flash
        print(f"cuDNN SDPA unavailable ({str(exc).splitlines()[0]}); timing SDPA flash instead")
        attention_name = "flash_attention_lse"

        def attention():
            return torch.ops.aten._scaled_dot_product_flash_attention(qh, kk, vv, 0.0, False, False, scale=scale)

        att_lse = attention()[1].reshape(B, H, S).float()

    # ---- correctness, once
    chosen = kr.regulate(q, k, v, lse, idx, TOPK, arena_k, arena_v, start, softmax_scale=scale)
    torch.cuda.synchronize()
    ours_sal = kr.saliency(q, k, lse, idx, softmax_scale=scale)
    ref_sal = saliency_reference(q, k, lse, idx, scale)
    ref_idx = topk_reference(ref_sal, TOPK)
    same_values = torch.equal(chosen, topk_reference(ours_sal, TOPK))
    heads_match = int((chosen == ref_idx).all(dim=-1).sum())
    rk, rv = arena_k.clone(), arena_v.clone()
    gather_append_reference(k, v, chosen, rk, rv, start)
    rows_ok = torch.equal(rk, arena_k) and torch.equal(rv, arena_v)
    rel = ((ours_sal - ref_sal).abs() / ref_sal.abs().clamp_min(1e-30)).max().item()
    print(f"device: {torch.cuda.get_device_name()}, torch {torch.__version__}, triton {triton.__version__}")
    print(f"sampled queries: {idx.numel()}, keys: {S}, topk: {TOPK}, dtype: {dt}")
    print(f"indices == reference top-k (reference saliency): {heads_match}/{B * H} heads"
          f"{'  MATCH' if heads_match == B * H else '  (differences can only be near-ties, see max rel err)'}")
    print(f"indices == top-k of our own saliency values (exact rule): {same_values}")
    print(f"arena rows == gather_append_reference: {rows_ok}")
    print(f"saliency max relative error vs reference: {rel:.2e}")
    print(f"{attention_name} LSE vs fp32 logsumexp: max abs diff {(att_lse - lse).abs().max().item():.2e}")

    # ---- timings
    def bench(fn):
        ms = do_bench(fn, quantiles=[0.5, 0.2, 0.8])
        try:
            graph = 1000.0 * do_bench_cudagraph(fn, rep=50, return_mode="median")
        except RuntimeError:  # not capturable (e.g. a host sync): no GPU-only time
            graph = float("nan")
        return [1000.0 * x for x in ms] + [graph]

    rows = []
    rows.append(("triton_fused", bench(lambda: kr.regulate(q, k, v, lse, idx, TOPK, arena_k, arena_v, start,
                                                           softmax_scale=scale))))

    def fused(cfg, topk=TOPK):
        return lambda: kr.regulate(q, k, v, lse, idx, topk, arena_k, arena_v, start, softmax_scale=scale,
                                   _config=cfg)

    best = (rows[0][1][3], {})  # (graph time, config): the sweep's fastest, default included
    default = dict(zip(kr.SALIENCY_SETTINGS, kr.default_tiles(dt, D, interpreted=False)))
    if not args.no_sweep:
        for cfg in (cfg for cfg in SWEEP if cfg != default):
            name = "triton_fused_" + _config_name(cfg)
            try:
                agrees = torch.equal(fused(cfg)(), chosen)
            except Exception as exc:  # a config this card cannot compile (shared memory, registers)
                print(f"{name}: failed: {str(exc).splitlines()[0][:200]}")
                continue
            if not agrees:
                print(f"{name}: indices differ from the default config's; not timed")
                continue
            rows.append((name, bench(fused(cfg))))
            if rows[-1][1][3] < best[0]:
                best = (rows[-1][1][3], cfg)
        best_cfg = best[1]
        print(f"fastest sweep config (graph): {_config_name(best_cfg) or 'the default'} ({best[0]:.2f} us)")
        rows.append(("triton_fused_again", bench(fused({}))))  # the default once more: the spread between rows
        for picks in TAIL_PICKS:  # where the tail's time goes: its fixed cost and its cost per pick
            rows.append((f"triton_fused_topk{picks}", bench(fused(best_cfg, picks))))
    else:
        best_cfg = {}
    saliency_cfg = {key: val for key, val in best_cfg.items() if key in kr.SALIENCY_SETTINGS}
    rows.append(("triton_saliency", bench(lambda: kr.saliency(q, k, lse, idx, softmax_scale=scale,
                                                               _config=saliency_cfg))))
    tile = saliency_cfg.get("block_m", default["block_m"])
    saliency_queries = (tile, 2 * tile)  # one and two query tiles
    if not args.no_sweep:
        for nq in saliency_queries:  # where the saliency pass's time goes: fixed cost, cost per query tile
            rows.append((f"triton_saliency_q{nq}", bench(
                lambda nq=nq: kr.saliency(q, k, lse, idx[:nq], softmax_scale=scale, _config=saliency_cfg))))
    rows.append(("eager_reference", bench(lambda: regulate_reference(q, k, v, lse, idx, TOPK, arena_k, arena_v,
                                                                     start, scale))))
    if native.cuda_available():
        rows.append(("cpp_gather_append", bench(lambda: native.gather_append_native(k, v, chosen, arena_k, arena_v,
                                                                                    start))))
    else:
        print(f"cpp_gather_append: skipped ({native.unavailable_reason(cuda=True)})")
    rows.append((attention_name, bench(attention)))
    # kernel 1 on the same frame: kernel 2's budget is 15% of its time
    rows.append(("regvggt_attention_lse", bench(lambda: ka.attention_with_lse(q, k, v, mem_k, mem_v,
                                                                             softmax_scale=scale))))

    def layer(cfg):  # kernel 1, then kernel 2 on its LSE: the regulated layer's two launches
        def run():
            lse1 = ka.attention_with_lse(q, k, v, mem_k, mem_v, softmax_scale=scale)[1]
            return kr.regulate(q, k, v, lse1, idx, TOPK, arena_k, arena_v, start, softmax_scale=scale, _config=cfg)
        return run

    for cfg in [{}] + ([best_cfg] if best_cfg else []):
        rows.append(("layer_" + (_config_name(cfg) or "default"), bench(layer(cfg))))

    times = dict((name, t) for name, t in rows)
    eager, att, ours = times["eager_reference"], times[attention_name], times["regvggt_attention_lse"]
    work = {name: _work(name, idx.numel(), S, attention_name) for name in times}
    print(f"\n{'impl':34s} {'median us':>10s} {'p20 us':>9s} {'p80 us':>9s} {'TFLOP/s':>8s} {'GB/s':>6s}"
          f" {'vs eager':>9s} {'/ attn':>7s} {'graph us':>9s} {'vs eager':>9s} {'/ attn':>7s} {'/ k1':>6s}"
          f"   (graph: CUDA-graph replay, GPU work alone; attn: {attention_name}; k1: regvggt_attention_lse;"
          f" TFLOP/s, GB/s: _work's counts over the median)")
    for name, (med, p20, p80, graph) in rows:
        flops, nbytes = work[name]
        print(f"{name:34s} {med:10.2f} {p20:9.2f} {p80:9.2f} {flops / med / 1e6:8.2f} {nbytes / med / 1e3:6.0f}"
              f" {eager[0] / med:8.1f}x {med / att[0]:7.3f} {graph:9.2f} {eager[3] / graph:8.1f}x {graph / att[3]:7.3f}"
              f" {graph / ours[3]:6.3f}")

    out = Path(args.csv)
    out.parent.mkdir(parents=True, exist_ok=True)
    card = torch.cuda.get_device_name()
    with out.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["card", "torch", "triton", "impl", "median_us", "p20_us", "p80_us", "tflops", "gbps",
                    "graph_median_us"])
        for name, (med, p20, p80, graph) in rows:
            flops, nbytes = work[name]
            w.writerow([card, torch.__version__, triton.__version__, name, f"{med:.3f}", f"{p20:.3f}", f"{p80:.3f}",
                        f"{flops / med / 1e6:.3f}", f"{nbytes / med / 1e3:.1f}", f"{graph:.3f}"])
    if not args.no_sweep:
        lo, hi = (times[f"triton_fused_topk{p}"][3] for p in TAIL_PICKS)
        print(f"\nkernel 2's tail (graph): {lo - times['triton_saliency'][3]:.2f} us beyond the saliency pass at "
              f"topk={TAIL_PICKS[0]}, then {(hi - lo) / (TAIL_PICKS[1] - TAIL_PICKS[0]):.3f} us per pick")
        one, two = (times[f"triton_saliency_q{nq}"][3] for nq in saliency_queries)
        print(f"saliency pass (graph): {one:.2f} us over one {tile}-row query tile, then {two - one:.2f} us per tile "
              f"({times['triton_saliency'][3]:.2f} us over all {idx.numel()} sampled queries)")
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
