"""Streaming benchmark: full-size StreamVGGT (random weights) over N frames, RegVGGT() vs FullCache().

Every frame is a fresh random 518x392 image (N = 1041 tokens). For each
policy the benchmark streams until ``--frames`` or out of memory
(``torch.OutOfMemoryError`` is caught and reported as the frame it hit),
timing every ``session.step`` with CUDA events (synchronized per frame) and
recording ``torch.cuda.max_memory_allocated`` (peak since the policy
started: weights + KV memory + activations) and the KV bytes the session
holds. It prints a table at frames 10, 100, 1000 (and every ``--report``
frame) and writes one CSV row per frame. Each row also holds the work the memory adds to
that frame (attention TFLOP over the global layers' memory, GB read from the camera
caches); per policy, the latency's growth from frame 10 to the last frames is printed
beside that work's roofline time at this card's measured matmul rate and copy bandwidth.

    python benchmarks/bench_stream.py [--frames 1000] [--csv benchmarks/out/stream.csv]
        [--policies regvggt,full,regvggt-eager,xstream,infinite,evict3r] [--dtype bf16] [--max-seconds 240]
    python benchmarks/bench_stream.py --tiny --frames 20   # a tiny model: checks the script on any device
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import functools
import gc
import statistics
import sys
import time
from pathlib import Path

import torch

import regvggt
from regvggt.memory.budget import equal_budget, policy_at_equal_budget
from regvggt.kernels import linear_rows as linear_rows_kernel
from regvggt.kernels import tuning
from regvggt.model import StreamVGGT, StreamVGGTConfig, dpt_head, graphs, layers
from regvggt.ops.plans import clear_plans

MIB = 2**20
# key: (label, policy factory, extra stream() arguments)
POLICIES = {
    "regvggt": ("RegVGGT()", regvggt.RegVGGT, {}),
    "full": ("FullCache()", regvggt.FullCache, {}),
    "regvggt-eager": ("RegVGGT() eager", regvggt.RegVGGT, {"cuda_graphs": False}),
    "regvggt-compile": ("RegVGGT() compiled", regvggt.RegVGGT, {"compile": True}),
    "regvggt-compile-eager": ("RegVGGT() compiled eager", regvggt.RegVGGT, {"compile": True, "cuda_graphs": False}),
    "regvggt-bf16-heads": ("RegVGGT() bf16 heads", regvggt.RegVGGT, {"heads_dtype": torch.bfloat16}),
    "regvggt-compile-bf16-heads": ("RegVGGT() compiled bf16 heads", regvggt.RegVGGT,
                                   {"compile": True, "heads_dtype": torch.bfloat16}),
    # the default before the fused blocks: their norms, RoPE and residual adds as eager ops, the DPT heads NCHW
    "regvggt-unfused": ("RegVGGT() unfused", regvggt.RegVGGT, {"without": ("fused",)}),
    # the default less one of its fused pieces (``without``), to time each against the default in one call
    "regvggt-sdpa-frame": ("RegVGGT() SDPA frame attention", regvggt.RegVGGT, {"without": ("frame-kernel",)}),
    "regvggt-torch-upsample": ("RegVGGT() PyTorch upsampling", regvggt.RegVGGT, {"without": ("upsample-kernel",)}),
    "regvggt-no-handoff": ("RegVGGT() addcmul per block", regvggt.RegVGGT, {"without": ("residual-handoff",)}),
    "regvggt-heads-in-line": ("RegVGGT() DPT heads after the camera head", regvggt.RegVGGT,
                              {"without": ("heads-beside",)}),
    "regvggt-bf16-heads-float-embeddings": ("RegVGGT() bf16 heads, float32 uv embeddings", regvggt.RegVGGT,
                                            {"heads_dtype": torch.bfloat16, "without": ("autocast-embeddings",)}),
    "regvggt-cublas-rows": ("RegVGGT() camera products by cuBLAS", regvggt.RegVGGT, {"without": ("few-rows-kernel",)}),
    "regvggt-rows-tiles": ("RegVGGT() linear_rows' one-row tiles as at more rows", regvggt.RegVGGT,
                           {"without": ("one-row-tiles",)}),
    "regvggt-conv-bias-relu": ("RegVGGT() DPT convolution, bias and ReLU apart", regvggt.RegVGGT,
                               {"without": ("conv-relu",)}),
    "regvggt-torch-bias": ("RegVGGT() DPT biases by PyTorch's add", regvggt.RegVGGT, {"without": ("bias-kernel",)}),
    "regvggt-torch-conv-bias": ("RegVGGT() DPT convolutions as PyTorch runs them", regvggt.RegVGGT,
                                {"without": ("conv-relu", "bias-kernel")}),
    "regvggt-bias-apart": ("RegVGGT() DPT biases not folded into the adds after them", regvggt.RegVGGT,
                           {"without": ("bias-folds",)}),
    "regvggt-merge-by-split": ("RegVGGT() camera attention's merge split by split", regvggt.RegVGGT,
                               {"without": ("merge-chunks",)}),
}
# the paper's baselines at RegVGGT's total for the streamed length (the equal-budget protocol)
for _name, _label in (("xstream", "XStreamVGGT"), ("infinite", "InfiniteVGGT"), ("evict3r", "Evict3R")):
    POLICIES[_name] = (f"{_label} (equal budget)", _name, {})
DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16, "fp32": torch.float32}
FIELDS = ["policy", "frame", "latency_ms", "max_allocated_mib", "allocated_mib", "kv_mib", "kv_used_mib",
          "other_mib", "kv_tokens_max_layer", "memory_tflop", "camera_read_gb", "status"]
WINDOW = 10  # frames per latency median: at frame 10 on, and the last ones


def memory_work(config: StreamVGGTConfig, rep, batch: int, tokens_per_frame: int) -> tuple[float, float]:
    """The work a frame's memory adds, from what the stream holds -> (TFLOP, GB): the global
    layers' attention of the frame's queries over their memory (4 x B x N x H x D per memory
    token and layer: QK^T and PV), and the camera trunk's reads of its caches (each block's
    K and V once per refinement iteration)."""
    head_dim = config.embed_dim // config.num_heads
    flop = sum(4.0 * batch * tokens_per_frame * config.num_heads * head_dim * t for t in rep.tokens_per_layer)
    return flop / 1e12, rep.camera_used_bytes * config.camera_iterations / 1e9


def card_rates(device: torch.device) -> tuple[float, float] | None:
    """(bf16 matmul TFLOP/s at 8192^3, copy GB/s counting read and write over 1 GiB), measured on
    this card: the floor of the memory's work. None off a GPU."""
    if device.type != "cuda":
        return None
    import triton.testing

    a, b = (torch.randn(8192, 8192, device=device, dtype=torch.bfloat16) for _ in range(2))
    matmul_ms = triton.testing.do_bench(lambda: a @ b, warmup=25, rep=200)
    src = torch.empty(2**30, dtype=torch.uint8, device=device)
    dst = torch.empty_like(src)
    copy_ms = triton.testing.do_bench(lambda: dst.copy_(src), warmup=25, rep=200)
    return 2 * 8192**3 / matmul_ms / 1e9, 2 * 2**30 / copy_ms / 1e6


def bench_device(script: str, tiny: bool):
    """-> (device, (height, width)) to run on, or None (after saying why) when the full size has no GPU."""
    if not torch.cuda.is_available() and not tiny:
        print(f"{script}: the full-size model needs a CUDA GPU (--tiny checks the script on the CPU). Nothing to do.")
        return None
    return torch.device("cuda" if torch.cuda.is_available() else "cpu"), ((56, 70) if tiny else (392, 518))


def build_model(tiny: bool, device: torch.device) -> StreamVGGT:
    """The full-size model, or with ``tiny`` the small test config at 24 layers (the official DPT layers)."""
    with torch.device(device):  # allocate the ~1.2B parameters where they run
        return StreamVGGT.from_config(StreamVGGTConfig.tiny(depth=24) if tiny else None)


class Timer:
    """Per-frame wall time: CUDA events synchronized every frame, perf_counter on the CPU."""

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"

    def __enter__(self):
        if self.cuda:
            self.start, self.end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            self.start.record()
        else:
            self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        if self.cuda:
            self.end.record()
            torch.cuda.synchronize()
            self.ms = self.start.elapsed_time(self.end)
        else:
            self.ms = (time.perf_counter() - self.t0) * 1e3
        return False


def growth_against_floor(label, latencies, work, rates) -> None:
    """Print how much the frame's latency grew from frame 10 to the last frames, beside the
    roofline time of the work the memory added over the same frames (medians of WINDOW frames)."""
    if len(latencies) < 9 + 2 * WINDOW:
        return
    early, late = slice(9, 9 + WINDOW), slice(-WINDOW, None)

    def added(values):
        return statistics.median(values[late]) - statistics.median(values[early])

    grown, tflop, gb = added(latencies), added([w[0] for w in work]), added([w[1] for w in work])
    text = (f"  {label}: latency {grown:+.2f} ms from frames 10-{9 + WINDOW} to the last {WINDOW}; the memory "
            f"added {tflop:.4g} TFLOP of attention and {gb:.4g} GB of camera-cache reads per frame")
    if rates is not None and tflop + gb > 0:
        floor = (tflop / rates[0] + gb / rates[1]) * 1e3
        text += f": a floor of {floor:.2f} ms at the rates measured here, {grown / floor:.2f}x it"
    print(text)


def _post_attention_without_handoff(self, x, out, defer=False):
    return _POST_ATTENTION(self, x, out, False)


_POST_ATTENTION = layers.Block.post_attention
_CONV_BIAS, _SUM_RELU = dpt_head.conv_bias, dpt_head.sum_relu


def _conv_bias_then_add(conv, x, add=None):
    y = _CONV_BIAS(conv, x)
    return y if add is None else y + add


def _bias_then_sum_relu(x, y, z, bias=None):
    return _SUM_RELU(x, y if bias is None else dpt_head.bias_add_(y, bias), z)


# piece -> the (module, attribute, replacement) that takes it out of the default
PIECES = {
    # every fused kernel (blocks, DPT norm and upsampling) and the DPT heads NCHW: the default before them
    "fused": [(layers, "fused_kernels", lambda x: False), (dpt_head, "fused_kernels", lambda x: False),
              (dpt_head, "channels_last", lambda x: False)],
    "frame-kernel": [(layers, "sdpa", layers.torch_sdpa)],  # PyTorch's SDPA: cuDNN on Hopper
    "upsample-kernel": [(dpt_head, "upsample_bilinear_add",
                         functools.partial(dpt_head.upsample_bilinear_add, backend="reference"))],
    "residual-handoff": [(layers.Block, "post_attention", _post_attention_without_handoff)],
    "heads-beside": [(graphs.PieceGraphs, "beside", False)],  # one stream: the DPT heads in line
    # the uv embeddings in the tokens' dtype (float32 under bf16-heads autocast): the last upsampling on PyTorch's ops
    "autocast-embeddings": [(dpt_head, "embedding_dtype", lambda like: like.dtype)],
    # the DPT heads' convolutions followed by a ReLU as three kernels (convolution, bias add, ReLU)
    "conv-relu": [(dpt_head, "conv_relu", lambda conv, x: torch.nn.functional.relu(conv(x)))],
    # the DPT heads' other convolutions with PyTorch's broadcast add of their bias, the adds after them apart
    "bias-kernel": [(dpt_head, "conv_unbiased", lambda conv, x: (conv(x), None))],
    # the DPT biases by bias_add_ alone: the skip, embedding and fusion-block adds after it in passes of their own
    "bias-folds": [(dpt_head, "conv_bias", _conv_bias_then_add), (dpt_head, "sum_relu", _bias_then_sum_relu)],
    # the one-query launch's last split merging the partials one after another, not 16 a read
    "merge-chunks": [(tuning, "DECODE_MERGE_CHUNK", 1)],
    # the camera trunk's products over a few rows by cuBLAS (F.linear) instead of linear_rows
    "few-rows-kernel": [(layers, "few_rows_kernel", False)],
    # linear_rows' one-row products in 256-wide slices over 4 or 8 rows of W a program, as at more rows
    "one-row-tiles": [(linear_rows_kernel, "default_tiles",
                       lambda n_out, rows, gelu: linear_rows_kernel.row_tiles(n_out, rows))],
}


@contextlib.contextmanager
def without(pieces=()):
    """Within it the model runs without the fused ``pieces`` (keys of ``PIECES``), each as before it."""
    unknown = set(pieces) - set(PIECES)
    if unknown:
        raise ValueError(f"unknown pieces {sorted(unknown)}; known: {sorted(PIECES)}")
    patches = [patch for piece in pieces for patch in PIECES[piece]]
    saved = [(owner, name, getattr(owner, name)) for owner, name, _ in patches]
    for owner, name, replacement in patches:
        setattr(owner, name, replacement)
    if patches:  # the natively replayed programs recorded before (launch settings included) are not these pieces'
        clear_plans()
    try:
        yield
    finally:
        for owner, name, value in reversed(saved):
            setattr(owner, name, value)
        if patches:
            clear_plans()



def run_policy(key, model, args, device, writer, writer_file, marks, rates=None):
    """Stream one policy; -> {frame: row} at the marked frames, and the frame it ran out of memory at (or None)."""
    label, make, stream_kw = POLICIES[key]
    stream_kw = dict(stream_kw)
    with without(stream_kw.pop("without", ())):
        return _run_policy(key, label, make, stream_kw, model, args, device, writer, writer_file, marks, rates)


def _run_policy(key, label, make, stream_kw, model, args, device, writer, writer_file, marks, rates):
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    cfg = model.config
    tokens_per_frame = cfg.num_special_tokens + (args.height // cfg.patch_size) * (args.width // cfg.patch_size)
    if isinstance(make, str):  # a baseline: its knob from RegVGGT's total over this stream
        policy = policy_at_equal_budget(make, equal_budget(tokens_per_frame, args.frames, num_layers=cfg.depth))
    else:
        policy = make()
    session = model.stream(policy=policy, device=device, dtype=args.dtype_t, expected_frames=args.frames, **stream_kw)
    gen = torch.Generator(device=device).manual_seed(0)
    rows, oom_at, began, baseline_other, last = {}, None, time.perf_counter(), None, None
    latencies, work = [], []
    for frame in range(1, args.frames + 1):
        image = torch.rand(args.batch, 3, args.height, args.width, device=device, generator=gen)
        try:
            with Timer(device) as t:
                pred = session.step(image)
            del pred  # predictions are returned per frame, never kept
        except torch.OutOfMemoryError:
            oom_at = frame
            writer.writerow(dict(policy=label, frame=frame, status="out_of_memory"))
            print(f"  {label}: out of memory at frame {frame}")
            break
        rep = session.memory()
        allocated = torch.cuda.memory_allocated(device) / MIB if device.type == "cuda" else None
        work.append(memory_work(cfg, rep, args.batch, tokens_per_frame))
        latencies.append(t.ms)
        row = dict(
            policy=label,
            frame=frame,
            latency_ms=round(t.ms, 3),
            max_allocated_mib=round(torch.cuda.max_memory_allocated(device) / MIB, 1) if device.type == "cuda" else "",
            allocated_mib=round(allocated, 1) if allocated is not None else "",
            kv_mib=round(rep.bytes / MIB, 1),
            kv_used_mib=round(rep.used_bytes / MIB, 1),
            # leak check: everything allocated beyond the memory's own buffers (weights, graphs' pool, caches)
            other_mib=round(allocated - rep.bytes / MIB, 1) if allocated is not None else "",
            kv_tokens_max_layer=max(rep.tokens_per_layer),
            memory_tflop=round(work[-1][0], 6),
            camera_read_gb=round(work[-1][1], 6),
            status="ok",
        )
        if frame == min(10, args.frames):
            baseline_other = row["other_mib"]
        last = row
        writer.writerow(row)
        if frame in marks or frame % args.report == 0:
            writer_file.flush()  # a run cut short keeps its rows
            rows[frame] = row
            peak = f"{row['max_allocated_mib']} MiB" if row["max_allocated_mib"] != "" else "n/a"
            print(f"  {label}: frame {frame:5d}  {t.ms:8.1f} ms  peak {peak}  KV {row['kv_mib']} MiB")
        limit = args.max_seconds.get(key, args.max_seconds.get("*", 0.0))
        if limit and time.perf_counter() - began > limit:
            writer.writerow(dict(policy=label, frame=frame, status=f"stopped_after_{limit}s"))
            print(f"  {label}: stopped at frame {frame} (--max-seconds {limit})")
            break
    growth_against_floor(label, latencies, work, rates)
    if len(latencies) > WINDOW:
        steady = statistics.median(latencies[WINDOW:])
        print(f"  {label}: {steady:.2f} ms per step after frame {WINDOW}: {args.batch * 1e3 / steady:.1f} frames "
              f"per second over B = {args.batch} stream{'s' if args.batch > 1 else ''}")
    if device.type == "cuda" and baseline_other is not None:
        drift = last["other_mib"] - baseline_other
        print(f"  {label}: leak check: memory beyond the arenas {baseline_other} MiB at frame {min(10, args.frames)}, "
              f"{last['other_mib']} MiB at frame {last['frame']} ({drift:+.1f} MiB)")
    del session
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
    return rows, oom_at


def print_table(results, marks):
    labels = [POLICIES[k][0] for k in results]
    head = f"{'frame':>6} | " + " | ".join(f"{l + ' ms':>18} {l + ' peak MiB':>22}" for l in labels)
    print("\n" + head + "\n" + "-" * len(head))
    for frame in marks:
        cells = []
        for key in results:
            rows, oom_at = results[key]
            r = rows.get(frame)
            if r is not None:
                cells.append(f"{r['latency_ms']:>18.1f} {r['max_allocated_mib']!s:>22}")
            else:
                why = f"OOM @ {oom_at}" if oom_at and oom_at <= frame else "not reached"
                cells.append(f"{why:>18} {'':>22}")
        print(f"{frame:>6} | " + " | ".join(cells))


def _seconds(text: str) -> dict:
    """'60' -> {'*': 60.0}; 'full=60,regvggt=0' -> {'full': 60.0, 'regvggt': 0.0}."""
    if "=" not in text:
        return {"*": float(text)}
    pairs = (item.split("=", 1) for item in text.split(",") if item.strip())
    return {name.strip(): float(value) for name, value in pairs}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000, help="frames to stream per policy (default 1000)")
    ap.add_argument("--height", type=int, default=392)
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--policies", default="regvggt,full", help="comma list of: " + ", ".join(POLICIES))
    ap.add_argument("--dtype", default="bf16", choices=sorted(DTYPES), help="autocast dtype of the aggregator")
    ap.add_argument("--csv", default="benchmarks/out/stream.csv", help="per-frame CSV output")
    ap.add_argument("--report", type=int, default=100, help="also print every this many frames")
    ap.add_argument("--max-seconds", type=_seconds, default={}, metavar="S | POLICY=S,...",
                    help="stop a policy after this long: one number for all, or per policy, e.g. full=60 (0: no limit)")
    ap.add_argument("--tiny", action="store_true", help="tiny random model: a functional check on any device")
    ap.add_argument("--batch", type=int, default=1, help="independent streams per step, B (default 1)")
    args = ap.parse_args(argv)

    keys = [k.strip() for k in args.policies.split(",") if k.strip()]
    unknown = [k for k in keys if k not in POLICIES]
    if unknown:
        ap.error(f"--policies: unknown {unknown}; choose from {list(POLICIES)}")
    found = bench_device("bench_stream", args.tiny)
    if found is None:
        return 0
    device, tiny_hw = found
    if args.tiny:
        args.height, args.width = tiny_hw
    args.dtype_t = DTYPES[args.dtype] if device.type == "cuda" else torch.float32
    marks = sorted({m for m in (1, 2, 10, 100, 1000, 10000) if m <= args.frames} | {args.frames})

    model = build_model(args.tiny, device)
    params = sum(p.numel() for p in model.parameters())
    gpu = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    print(f"bench_stream: {gpu}, {params / 1e6:.0f}M parameters, {args.width}x{args.height}, "
          f"{args.frames} frames, B={args.batch}, dtype {args.dtype_t}, torch {torch.__version__}")

    rates = card_rates(device)
    if rates is not None:
        print(f"this card: bf16 matmul {rates[0]:.0f} TFLOP/s (8192^3), copy {rates[1]:.0f} GB/s (read + write)")
    out = Path(args.csv)
    out.parent.mkdir(parents=True, exist_ok=True)
    results = {}
    with out.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=FIELDS)
        writer.writeheader()
        for key in keys:
            print(f"{POLICIES[key][0]}:")
            results[key] = run_policy(key, model, args, device, writer, fh, marks, rates)
            fh.flush()
    print_table(results, marks)
    print(f"\nper-frame rows: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
