"""Accuracy of the fast streaming path against the float32 model.

    python benchmarks/check_precision.py [--frames 8] [--tiny]

Streams the same random frames through the full-size model (random weights,
518x392) twice: float32 without CUDA graphs (the accurate path), then bf16
with stored bf16 matmul weights and CUDA graphs (the benchmarked path). Prints
per output the relative error ||fast - fp32|| / ||fp32|| at the first and
last frame, for ``FullCache()`` and ``RegVGGT()``; ``--variants`` adds RegVGGT() rows of the
options (``compile``: torch.compile of the fixed-shape pieces; ``bf16-heads``: heads and camera cache
in bf16 too).
"""

from __future__ import annotations

import argparse

import torch

import regvggt
from bench_stream import bench_device, build_model  # beside this script


VARIANTS = {
    "compile": dict(compile=True),
    "bf16-heads": dict(heads_dtype=torch.bfloat16),
    "compile+bf16-heads": dict(compile=True, heads_dtype=torch.bfloat16),
}
OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


def stream(model, policy, frames, **kw):
    session = model.stream(policy=policy, **kw)
    return [{k: v.float() for k, v in session.step(f).items()} for f in frames]


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a - b).norm() / b.norm().clamp_min(1e-30)).item()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--tiny", action="store_true", help="tiny model on the CPU (checks the script)")
    ap.add_argument("--variants", default="", help="comma list of extra RegVGGT() variants: " + ", ".join(VARIANTS))
    args = ap.parse_args(argv)
    found = bench_device("check_precision", args.tiny)
    if found is None:
        return 0
    device, (height, width) = found
    cuda = device.type == "cuda"
    gen = torch.Generator(device=device).manual_seed(0)
    frames = [torch.rand(3, height, width, device=device, generator=gen) for _ in range(args.frames)]
    print(f"check_precision: {torch.cuda.get_device_name(device) if cuda else 'cpu'}, {args.frames} frames, "
          f"bf16 + stored bf16 matmul weights{' + CUDA graphs' if cuda else ''} vs float32 eager")
    print(f"{'policy':<12} {'output':<18} {'rel err frame 1':>16} {f'rel err frame {args.frames}':>18}")
    for name, make in (("FullCache", regvggt.FullCache), ("RegVGGT", regvggt.RegVGGT)):
        torch.manual_seed(0)
        model = build_model(args.tiny, device)
        ref = stream(model, make(), frames, dtype=torch.float32, cuda_graphs=False)
        variants = [("", {})] + [(v, VARIANTS[v]) for v in args.variants.split(",") if v and name == "RegVGGT"]
        for variant, kw in variants:
            fast = stream(model, make(), frames, dtype=torch.bfloat16, **kw)  # casts the matmul weights in place
            label = f"{name}+{variant}" if variant else name
            for out in OUTPUTS:
                print(f"{label:<12} {out:<18} {rel(fast[0][out], ref[0][out]):>16.2e} "
                      f"{rel(fast[-1][out], ref[-1][out]):>18.2e}")
        del model
        if cuda:
            torch.cuda.empty_cache()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
