"""``regvggt eval run`` (the paper's evaluation over a dataset on disk), ``saliency-rank`` and ``make-replica``."""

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


def _index_list(value: str | None, flag: str, count: int) -> list[int] | None:
    """``--layers`` / ``--heads``: 0-based ``a,b,c-d``; None keeps the default."""
    if value is None:
        return None
    out = []
    for part in value.split(","):
        lo, _, hi = part.strip().partition("-")
        try:
            out += list(range(int(lo), int(hi or lo) + 1))
        except ValueError:
            raise InputError(f"{flag}: 0-based indices or ranges such as 10-16, got {value!r}") from None
    bad = [i for i in out if not 0 <= i < count]
    if not out or bad or len(set(out)) != len(out):
        raise InputError(f"{flag} must be distinct indices 0..{count - 1} (0-based), got {value!r}")
    return out


def _query_stride(value: str) -> int | None:
    """``--query-stride``: None for every query of the frame, else the sampled grid's stride."""
    if value == "all":
        return None
    try:
        stride = int(value)
    except ValueError:
        stride = 0
    if stride < 1:
        raise InputError(f"--query-stride: 'all' or a positive stride, got {value!r}")
    return stride


def _span(ids, base: int = 0) -> str:
    """``10–16`` for a run of indices, else ``1, 3, 7``; ``base`` 1 gives the paper's numbers."""
    ids = [i + base for i in ids]
    if len(ids) > 2 and ids == list(range(ids[0], ids[-1] + 1)):
        return f"{ids[0]}–{ids[-1]}"
    return ", ".join(map(str, ids))


def _table_offsets(offsets, requested) -> list[int]:
    """The Markdown table's offsets: those asked for, else 1, 2, 5, 10, 20, 50, ... frames later."""
    have = set(int(o) for o in offsets)
    steps = requested if requested is not None else [m * 10 ** e for e in range(6) for m in (1, 2, 5)]
    return [s for s in steps if s in have]


def cmd_eval_saliency_rank(args) -> int:
    from ...memory import FullCache
    from ..evaluation.saliency_trace import saliency_trace
    from ..plots import require_matplotlib
    from ..runtime import make_regvggt

    if args.reference_frame < 1:
        raise InputError(f"--reference-frame must be >= 1, got {args.reference_frame}")
    offsets = None if args.offsets == "all" else _int_list(args.offsets, "--offsets")
    if offsets is not None and "all" in offsets:
        raise InputError(f"--offsets: 'all' or a list of frame offsets, got {args.offsets!r}")
    offsets = offsets if offsets is None else sorted(set(offsets))
    stride = _query_stride(args.query_stride)
    src = discover(args.input)
    config = load_config_arg(args.config)
    device = resolve_device(args.device)
    dtype = resolve_dtype(args.dtype, device)
    model = load_model(args.checkpoint, config)
    cfg = model.config
    layers = _index_list(args.layers, "--layers", cfg.depth)
    heads = _index_list(args.heads, "--heads", cfg.num_heads)
    # the policy selects with its sampled grid (RegVGGT's 2 unless a stride is given); 'all' is the trace's
    policy = FullCache() if args.policy == "full" else make_regvggt(args.retention, cfg.depth, stride)
    pre = Preprocessor(args.image_size or cfg.img_size, cfg.patch_size)
    images = (pre(raw.image, raw.name) for raw in iter_frames(src, args.stride, args.max_frames)
              if raw.image is not None)
    try:
        trace = saliency_trace(model, images, layers, heads, args.reference_frame, stride, policy=policy,
                               device=device, dtype=dtype, offsets=offsets)
    except ValueError as e:
        raise InputError(str(e)) from None
    ref = args.reference_frame
    missing = [o for o in offsets or () if o not in set(trace.offsets.tolist())]
    if len(trace.frames) == 1:
        raise InputError(f"--offsets: the input ends at frame {trace.streamed}, before frame {ref}'s first offset "
                         f"(+{(offsets or [1])[0]}); give more frames, or smaller --offsets or --reference-frame")
    if missing:
        info(f"--offsets: the input ends at frame {trace.streamed}, before frame {ref} "
             f"+{', +'.join(map(str, missing))}")
    os.makedirs(args.out, exist_ok=True)
    rows = trace.rows()
    with open(os.path.join(args.out, "saliency_rank.csv"), "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    np.save(os.path.join(args.out, "saliency.npy"), trace.saliency)
    names = (f"layers {_span(trace.layers, 1)}, heads {_span(trace.heads, 1)} as the paper numbers them "
             f"(0-based here: layers {_span(trace.layers)}, heads {_span(trace.heads)}; layer i is the paper's "
             "layer i+1, head h its head h+1)")
    queries = "every query of the frame" if stride is None else f"the sampled queries of stride {stride}"
    shown = _table_offsets(trace.offsets[1:], offsets)
    col = {int(o): i for i, o in enumerate(trace.offsets)}
    per_layer = trace.layer_spearman()
    mean = trace.mean_spearman()
    lines = [f"# Saliency rank of frame {ref}'s tokens in later frames", "",
             f"Spearman correlation with frame {ref}'s ranking, {queries}, policy {args.policy}; {names}. "
             "A row is a layer's mean over the heads; the last, the mean over layers and heads.", "",
             "| paper layer (0-based) | " + " | ".join(f"+{o}" for o in shown) + " |", "|---|" + "---|" * len(shown)]
    lines += [f"| {layer + 1} ({layer}) | " + " | ".join(f"{per_layer[col[o], a]:.3f}" for o in shown) + " |"
              for a, layer in enumerate(trace.layers)]
    lines += ["| mean | " + " | ".join(f"{mean[col[o]]:.3f}" for o in shown) + " |", ""]
    with open(os.path.join(args.out, "saliency_rank.md"), "w", encoding="utf-8") as f:
        f.write("\n".join(lines))
    plt = require_matplotlib()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for a, layer in enumerate(trace.layers):
        ax.plot(trace.offsets, per_layer[:, a], marker="o", ms=2, lw=0.8, alpha=0.6, label=f"layer {layer + 1}")
    ax.plot(trace.offsets, mean, marker="o", ms=3, lw=2, color="k", label="mean")
    ax.set_xlabel(f"frames after frame {ref}")
    ax.set_ylabel(f"Spearman vs frame {ref}")
    ax.set_ylim(-1.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2, title="paper's numbering", title_fontsize=7)
    ax.set_title(f"paper layers {_span(trace.layers, 1)}, heads {_span(trace.heads, 1)}", fontsize=10)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "saliency_rank.png"), dpi=110)
    plt.close(fig)
    info(f"{names}: mean Spearman {mean[-1]:.3f} at frame {trace.frames[-1]} (+{trace.offsets[-1]}); "
         f"saliency_rank.csv/md/png and saliency.npy in {args.out}")
    return 0


def cmd_eval_make_replica(args) -> int:
    from ..evaluation.replica import make_replica

    if os.path.isdir(args.dir) and os.listdir(args.dir):
        raise InputError(f"DIR {args.dir} is not empty: a replica goes into a new or empty folder")
    try:
        make_replica(args.dataset, args.dir, args.frames)
    except ValueError as e:
        raise InputError(f"--frames: {e}") from None
    info(f"a synthetic {args.dataset} replica in {args.dir} (random images: the numbers mean nothing); try "
         f"regvggt eval run {args.dataset} {args.dir} --checkpoint random --lengths all --retention 0.2 "
         f"--out results/{args.dataset}-replica")
    return 0
