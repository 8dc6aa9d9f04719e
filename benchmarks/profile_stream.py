"""Where a streamed frame's time goes: host and GPU time and kernel launches per stage.

    python benchmarks/profile_stream.py [--warm 20] [--frames 5] [--tiny]

Streams ``--warm`` frames with ``RegVGGT()`` (full-size model, random weights,
518x392, bf16), then profiles ``--frames`` more with ``torch.profiler``. Each
stage (DINOv2 patch embed, the 24 frame blocks, the 24 global blocks, the
camera head, the depth and point DPT heads) is a ``record_function`` range set
by module hooks; the table gives per frame: host (CPU) time inside the stage,
GPU kernel time launched from it, and the number of kernel launches. When host
time exceeds GPU time the frame is launch-bound, and CUDA graphs or fewer,
fused kernels are the fix; otherwise the GPU work itself is. The stages are
profiled eagerly (``cuda_graphs=False``: replayed graphs have no module
hooks); the last line times the same frames eagerly and with the default
CUDA-graph replay, and counts host syncs in one graphed frame.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings
from collections import defaultdict

import torch
from torch.profiler import ProfilerActivity, profile, record_function

import regvggt
from bench_stream import bench_device, build_model  # beside this script


def stage_modules(model) -> dict[str, list[torch.nn.Module]]:
    agg = model.aggregator
    return {
        "patch_embed": [agg.patch_embed],
        "frame_blocks": list(agg.frame_blocks),
        "global_blocks": list(agg.global_blocks),
        "camera_head": [model.camera_head],
        "depth_head": [model.depth_head],
        "point_head": [model.point_head],
    }


# stages whose modules run as attention-step generators (their attention, run by the session, included)
STEP_STAGES = ("global_blocks", "camera_head")


def add_ranges(model) -> list:
    """Wrap every stage module's forward (or ``steps`` generator) in a record_function range named after its stage."""
    handles, open_ranges = [], []
    for stage, modules in stage_modules(model).items():
        for m in modules:
            if stage in STEP_STAGES:
                def steps(*args, _orig=m.steps, _stage=stage, **kw):
                    with record_function(f"stage::{_stage}"):
                        return (yield from _orig(*args, **kw))

                m.steps = steps
                handles.append(_Restore(m, "steps"))
                continue

            def pre(_m, _args, stage=stage):
                r = record_function(f"stage::{stage}")
                r.__enter__()
                open_ranges.append(r)

            def post(_m, _args, _out):
                open_ranges.pop().__exit__(None, None, None)

            handles += [m.register_forward_pre_hook(pre), m.register_forward_hook(post)]
    return handles


class _Restore:
    """Undo an instance-attribute override (same interface as a hook handle)."""

    def __init__(self, obj, name):
        self.obj, self.name = obj, name

    def remove(self):
        delattr(self.obj, self.name)


def frame_ms(session, frames, n: int) -> float:
    """Median wall time of ``n`` frames (synchronized per frame)."""
    times = []
    for _ in range(n):
        image = next(frames)
        if session.device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        session.step(image)
        if session.device.type == "cuda":
            torch.cuda.synchronize()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--warm", type=int, default=20)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--timed", type=int, default=20, help="frames timed end to end, eager and with CUDA graphs")
    ap.add_argument("--tiny", action="store_true", help="tiny model on small frames (checks the script anywhere)")
    args = ap.parse_args(argv)
    found = bench_device("profile_stream", args.tiny)
    if found is None:
        return 0
    device, (height, width) = found
    cuda = device.type == "cuda"
    model = build_model(args.tiny, device)
    dtype = torch.bfloat16 if cuda else torch.float32
    policy = regvggt.RegVGGT(regulated_layers=range(10, 17))
    session = model.stream(policy=policy, device=device, dtype=dtype, cuda_graphs=False)  # stage hooks need eager
    frames = (torch.rand(3, height, width, device=device) for _ in iter(int, 1))
    for _ in range(args.warm):
        session.step(next(frames))
    handles = add_ranges(model)
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with profile(activities=activities) as prof:
        for _ in range(args.frames):
            with record_function("stage::frame"):
                session.step(next(frames))
        if cuda:
            torch.cuda.synchronize()
    for h in handles:
        h.remove()

    # per stage occurrence: host time of the range, device time and count of the kernels launched under it
    host, gpu, launches = defaultdict(float), defaultdict(float), defaultdict(int)

    def kernels_under(evt) -> int:
        return len(getattr(evt, "kernels", [])) + sum(kernels_under(c) for c in evt.cpu_children)

    for evt in prof.events():
        if not evt.name.startswith("stage::"):
            continue
        stage = evt.name[7:]
        host[stage] += evt.cpu_time_total / args.frames / 1e3
        gpu[stage] += evt.device_time_total / args.frames / 1e3
        launches[stage] += kernels_under(evt)
    print(f"profile_stream: {torch.cuda.get_device_name(device) if cuda else 'cpu'}, {args.warm} warm frames, "
          f"{args.frames} profiled, {dtype}, torch {torch.__version__}")
    print(f"{'stage':<15} {'host ms/frame':>14} {'GPU ms/frame':>13} {'kernels/frame':>14}")
    for stage in ["patch_embed", "frame_blocks", "global_blocks", "camera_head", "depth_head", "point_head"]:
        print(f"{stage:<15} {host.get(stage, 0.0):>14.2f} {gpu.get(stage, 0.0):>13.2f} "
              f"{launches.get(stage, 0) / args.frames:>14.0f}")
    print(f"{'whole frame':<15} {host['frame']:>14.2f} {gpu['frame']:>13.2f} {launches['frame'] / args.frames:>14.0f}")

    # the same frames end to end: eager vs the default CUDA-graph replay, and host syncs per frame
    eager_ms = frame_ms(session, frames, args.timed)
    line = f"frame wall time, median of {args.timed} (RegVGGT, after {args.warm + args.frames} frames): eager {eager_ms:.1f} ms"
    if cuda:
        graphed = model.stream(policy=policy, device=device, dtype=dtype)
        for _ in range(args.warm):
            graphed.step(next(frames))
        line += f", CUDA graphs {frame_ms(graphed, frames, args.timed):.1f} ms"
        torch.cuda.set_sync_debug_mode("warn")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            graphed.step(next(frames))
            torch.cuda.set_sync_debug_mode(0)
        syncs = [w for w in caught if "synchroniz" in str(w.message)]
        line += f"; host syncs in one graphed frame: {len(syncs)}"
        for w in syncs[:5]:
            line += f"\n  sync at {w.filename}:{w.lineno}"
    print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
