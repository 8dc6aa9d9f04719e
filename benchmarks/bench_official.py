"""The official StreamVGGT, timed frame by frame the way its own ``inference`` streams (random weights).

The official code is not a dependency: point ``--src`` at the ``src/`` folder of a checkout of
wzzheng/StreamVGGT. Imports it needs only for things it does not do here (the hub mixin, the output
dataclass base, image transforms, OpenCV) are given minimal stand-ins when they are not installed.
The aggregator runs under bf16 autocast and the heads in float32, as the official demo does; the track
head is not run (the official ``inference`` runs it only with query points).

    python benchmarks/bench_official.py --src /path/to/StreamVGGT/src --frames 40 [--csv out.csv]
"""

from __future__ import annotations

import argparse
import csv
import sys
import types
from pathlib import Path

import torch


def _stand_ins() -> None:
    """Modules the official package imports at load time, replaced only where missing."""
    def missing(name):
        try:
            __import__(name)
            return False
        except ImportError:
            return True

    if missing("huggingface_hub"):
        hub = types.ModuleType("huggingface_hub")
        hub.PyTorchModelHubMixin = type("PyTorchModelHubMixin", (), {})
        sys.modules["huggingface_hub"] = hub
    if missing("transformers"):
        tf = types.ModuleType("transformers")
        fu = types.ModuleType("transformers.file_utils")
        fu.ModelOutput = type("ModelOutput", (), {})
        tf.file_utils = fu
        sys.modules.update({"transformers": tf, "transformers.file_utils": fu})
    if missing("torchvision"):
        tv = types.ModuleType("torchvision")
        tv.transforms = types.ModuleType("torchvision.transforms")
        sys.modules.update({"torchvision": tv, "torchvision.transforms": tv.transforms})
    if missing("cv2"):
        sys.modules["cv2"] = types.ModuleType("cv2")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--src", required=True, help="the official checkout's src/ folder")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--height", type=int, default=392)
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--csv", default=None)
    args = ap.parse_args(argv)
    if not torch.cuda.is_available():
        print("bench_official: needs a CUDA GPU. Nothing to do.")
        return 0
    _stand_ins()
    sys.path.insert(0, str(Path(args.src).resolve()))
    from streamvggt.models.streamvggt import StreamVGGT  # noqa: E402  (the official package)

    device = torch.device("cuda")
    with torch.device(device):
        model = StreamVGGT().eval()
    gen = torch.Generator(device=device).manual_seed(0)
    past, past_camera = [None] * model.aggregator.depth, [None] * model.camera_head.trunk_depth
    rows = []
    torch.cuda.reset_peak_memory_stats(device)
    print(f"bench_official: {torch.cuda.get_device_name(device)}, official StreamVGGT, {args.width}x{args.height}, "
          f"bf16 autocast aggregator, float32 heads, torch {torch.__version__}")
    with torch.no_grad():
        for i in range(args.frames):
            images = torch.rand(1, 1, 3, args.height, args.width, device=device, generator=gen)
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            with torch.autocast("cuda", dtype=torch.bfloat16):
                tokens, patch_start_idx, past = model.aggregator(images, past_key_values=past, use_cache=True,
                                                                 past_frame_idx=i)
            with torch.autocast("cuda", enabled=False):
                pose, past_camera = model.camera_head(tokens, past_key_values_camera=past_camera, use_cache=True)
                model.depth_head(tokens, images=images, patch_start_idx=patch_start_idx)
                model.point_head(tokens, images=images, patch_start_idx=patch_start_idx)
            end.record()
            torch.cuda.synchronize()
            ms = start.elapsed_time(end)
            peak = torch.cuda.max_memory_allocated(device) / 2**20
            rows.append(dict(frame=i + 1, latency_ms=round(ms, 2), peak_mib=round(peak, 1)))
            if i + 1 in (1, 2, 10, 20, 40, 100) or i + 1 == args.frames:
                print(f"  official: frame {i + 1:4d}  {ms:8.1f} ms  peak {peak:.0f} MiB")
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]), lineterminator="\n")
            w.writeheader()
            w.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
