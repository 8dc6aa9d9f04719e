"""``regvggt eval run`` (the paper's evaluation over a dataset on disk) and ``regvggt eval saliency-rank``."""

from __future__ import annotations

import csv
import os

import numpy as np

from ..errors import InputError, info
from ..evaluation.datasets import open_dataset
from ..evaluation.distributed import job
from ..evaluation.protocol import DEFAULT_POLICIES, ROBUST_STRIDE, ablation_policies
from ..evaluation.runner import describe, run_evaluation
from ..inputs import Preprocessor, discover, iter_frames
from ..runtime import load_config_arg, resolve_device, resolve_dtype
from .model import RANDOM, RANDOM_SEED, load_model


def _int_list(value: str, what: str) -> list:
    out = []
    for part in value.split(","):
        part = part.strip()
        if part == "all":
            out.append("all")
            continue
        try:
            n = int(part)
        except ValueError:
            raise InputError(f"{what}: not a number: {part!r}") from None
        if n < 1:
            raise InputError(f"{what}: must be >= 1, got {n}")
        out.append(n)
    return out


def cmd_eval_run(args) -> int:
    if not 0 < args.retention <= 1:
        raise InputError(f"--retention must be in (0, 1], got {args.retention}")
    with job(args.device) as (group, device_name):
        return _eval_run(args, group, device_name)


def _eval_run(args, group, device_name: str) -> int:
    stride = args.stride if args.stride is not None else (ROBUST_STRIDE if args.setting == "robust" else None)
    sequences = [s for s in args.sequences.split(",") if s] if args.sequences else None
    dataset = open_dataset(args.dataset, args.root, stride, sequences)
    lengths = _int_list(args.lengths, "--lengths") if args.lengths else (["all"] if args.setting == "robust" else None)
    config = load_config_arg(args.config)
    device = resolve_device(device_name)
    dtype = resolve_dtype(args.dtype, device)
    model = load_model(args.checkpoint, config)
    if args.policies:
        policies = [p for p in args.policies.split(";" if ":" in args.policies else ",") if p.strip()]
    else:
        policies = ablation_policies(model.config.depth) if args.setting == "ablation" else list(DEFAULT_POLICIES)
    ranks = f" over {group.size()} ranks" if group is not None else ""
    info(f"{dataset.title}: {len(dataset.sequence_names)} sequences at stride {dataset.stride}; "
         f"policies {', '.join(policies)}; results in {args.out}{ranks}")
    rows = run_evaluation(model, dataset, args.out, policies=policies, lengths=lengths, retention=args.retention,
                          device=device, dtype=dtype, image_size=args.image_size,
                          cuda_graphs=False if args.no_cuda_graphs else None, icp_threshold=args.icp_threshold,
                          voxel_size=args.voxel_size, checkpoint=_checkpoint_label(args.checkpoint), group=group)
    info(f"done: {describe(rows)}; tables.md, summary.csv, results.csv and plots in {args.out}")
    return 0


def _checkpoint_label(checkpoint: str) -> str:
    """How the rows name the weights (the weights' digest is what resuming compares)."""
    if checkpoint == RANDOM:
        return f"random (seed {RANDOM_SEED})"
    return os.path.abspath(checkpoint) if os.path.exists(checkpoint) else checkpoint


def _table_frames(frames: np.ndarray, reference: int) -> list[int]:
    """The frames of the Markdown table: the reference, then 1, 2, 5, 10, 20, 50, ... frames later."""
    steps = [0] + [m * 10 ** e for e in range(6) for m in (1, 2, 5)]
    have = set(int(f) for f in frames)
    return [reference + s for s in steps if reference + s in have]


def cmd_eval_saliency_rank(args) -> int:
    from ...memory import FullCache
    from ..evaluation.saliency_trace import saliency_trace
    from ..plots import require_matplotlib
    from ..runtime import make_regvggt

    if args.reference_frame < 1:
        raise InputError(f"--reference-frame must be >= 1, got {args.reference_frame}")
    src = discover(args.input)
    config = load_config_arg(args.config)
    device = resolve_device(args.device)
    dtype = resolve_dtype(args.dtype, device)
    model = load_model(args.checkpoint, config)
    cfg = model.config
    if not 0 <= args.layer < cfg.depth:
        raise InputError(f"--layer must be a global layer 0..{cfg.depth - 1}, got {args.layer}")
    if not 0 <= args.head < cfg.num_heads:
        raise InputError(f"--head must be 0..{cfg.num_heads - 1}, got {args.head}")
    policy = FullCache() if args.policy == "full" else make_regvggt(args.retention, cfg.depth, args.query_stride)
    pre = Preprocessor(args.image_size or cfg.img_size, cfg.patch_size)
    images = (pre(raw.image, raw.name) for raw in iter_frames(src, args.stride, args.max_frames)
              if raw.image is not None)
    try:
        trace = saliency_trace(model, images, args.layer, args.head, args.reference_frame, args.query_stride,
                               policy=policy, device=device, dtype=dtype)
    except ValueError as e:
        raise InputError(str(e)) from None
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "saliency_rank.csv"), "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=["frame", "spearman"])
        w.writeheader()
        w.writerows(trace.rows())
    np.save(os.path.join(args.out, "saliency.npy"), trace.saliency)
    rho = dict(zip(trace.frames.tolist(), trace.spearman.tolist()))
    shown = _table_frames(trace.frames, args.reference_frame)
    lines = [f"# Saliency rank of frame {args.reference_frame}'s tokens, layer {args.layer}, head {args.head}", "",
             f"Spearman correlation with frame {args.reference_frame}'s ranking (query stride {args.query_stride}, "
             f"policy {args.policy}).", "", "| frame | " + " | ".join(map(str, shown)) + " |",
             "|---|" + "---|" * len(shown), "| Spearman | " + " | ".join(f"{rho[f]:.3f}" for f in shown) + " |", ""]
    with open(os.path.join(args.out, "saliency_rank.md"), "w", encoding="utf-8") as f:
        f.write("\n".join(lines))
    plt = require_matplotlib()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(trace.frames, trace.spearman, marker="o", ms=2, lw=1.2)
    ax.set_xlabel("frame")
    ax.set_ylabel(f"Spearman vs frame {args.reference_frame}")
    ax.set_ylim(-1.05, 1.05)
    ax.grid(alpha=0.3)
    ax.set_title(f"layer {args.layer}, head {args.head}", fontsize=10)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "saliency_rank.png"), dpi=110)
    plt.close(fig)
    info(f"frames {trace.frames[0]}..{trace.frames[-1]}: Spearman {trace.spearman[-1]:.3f} at the last; "
         f"saliency_rank.csv/md/png and saliency.npy in {args.out}")
    return 0
