"""The argparse parser of ``regvggt``: every command, its options and its handler (``func``)."""

from __future__ import annotations

import argparse

from .bench import BENCHES, cmd_bench
from .demo import cmd_demo
from .evaluate import cmd_eval_depth, cmd_eval_points, cmd_eval_trajectory
from .evaluate_run import cmd_eval_make_replica, cmd_eval_run, cmd_eval_saliency_rank
from .info import cmd_info
from .model import POLICIES
from .reconstruct import cmd_reconstruct
from .view import cmd_view


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="regvggt",
        description="Streaming 3D reconstruction with regulated KV memory (RegVGGT on StreamVGGT).",
        epilog="Run 'regvggt COMMAND -h' for a command's options. Docs: docs/cli.md",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for add in (_add_demo, _add_reconstruct, _add_view, _add_eval, _add_bench, _add_info):
        add(sub)
    return p


def _add_demo(sub) -> None:
    d = sub.add_parser("demo", help="stream a synthetic sequence through FullCache and RegVGGT with random "
                                    "weights and compare memory and latency (no checkpoint, no download)")
    d.add_argument("--frames", type=int, default=None,
                   help="frames to stream (default: 200 on GPU, 30 on CPU)")
    d.add_argument("--out", default="regvggt_demo", help="folder for demo_memory.csv/png (default: %(default)s)")
    d.add_argument("--device", default="auto", help="auto (default), cpu, cuda, cuda:N")
    d.add_argument("--dtype", default="auto", help="auto (bfloat16 on GPU, float32 on CPU), float32, bfloat16, float16")
    d.add_argument("--retention", type=float, default=0.01, help="RegVGGT retention ratio γ (default: %(default)s)")
    d.add_argument("--size", choices=("auto", "full", "small"), default="auto",
                   help="model size: full = official StreamVGGT (1.2B params, 518x392 frames), small = a reduced "
                        "model on small frames; auto = full on GPU, small on CPU")
    d.add_argument("--width", type=int, default=None, help="frame width (default: 518 full, 252 small)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--config", default=None, metavar="JSON", help="model sizes (JSON file or object); overrides --size")
    d.add_argument("--save-frames", default=None, metavar="DIR",
                   help="also write the synthetic frames as PNGs (an input for 'regvggt reconstruct')")
    d.set_defaults(func=cmd_demo)


def _add_reconstruct(sub) -> None:
    r = sub.add_parser("reconstruct", help="cameras, depth and a point cloud from an image folder, glob or video")
    r.add_argument("input", metavar="INPUT", nargs="+",
                   help="image folder (natural sort), video file, single image, or glob (quote it: 'frames/*.jpg'); "
                        "several, or @FILE listing one a line: one folder each under --out, and split over the "
                        "ranks under torchrun (docs/cli.md, 'Many inputs, many GPUs')")
    r.add_argument("--checkpoint", required=True, metavar="PATH_OR_HUB_ID",
                   help="local .pth/.pt/.safetensors, a hub id such as lch01/StreamVGGT, or 'random' (random "
                        "weights, tiny sizes unless --config: tries the pipeline in seconds; predictions meaningless)")
    r.add_argument("--out", required=True, metavar="DIR",
                   help="output folder (must not exist unless --overwrite); with several inputs, the folder of "
                        "their folders and jobs.json")
    r.add_argument("--policy", choices=POLICIES, default="regvggt",
                   help="KV memory policy (default: %(default)s); xstream/infinite/evict3r get RegVGGT's token "
                        "budget for this sequence length")
    r.add_argument("--retention", type=float, default=0.01, help="retention ratio γ (default: %(default)s)")
    r.add_argument("--stride", type=int, default=1, help="use every N-th input frame (default: 1)")
    r.add_argument("--max-frames", type=int, default=None, help="stop after N frames")
    r.add_argument("--fps", type=float, default=None, metavar="F",
                   help="sample F frames per second of the input's timestamps (video, live source, or images "
                        "named by their time), e.g. --fps 1 as StreamVGGT's demo; not with --stride")
    r.add_argument("--export", default="ply", metavar="LIST",
                   help="comma-separated outputs for other tools: ply (points.ply), colmap (colmap/: images/ + "
                        "sparse/0/, for COLMAP and Gaussian splatting), glb (scene.glb), predictions "
                        "(predictions/*.npy: VGGT-named per-frame arrays) (default: %(default)s)")
    r.add_argument("--points", choices=("pointmap", "depth"), default=None,
                   help="the points of points.ply, scene.glb and the COLMAP model: the point-map head's "
                        "(pointmap; the default) or the depth map unprojected with the predicted cameras (depth; "
                        "the default with --intrinsics, which needs it)")
    r.add_argument("--colmap-resolution", choices=("original", "model"), default="original",
                   help="COLMAP images and cameras at the input frames' own size (original, default: the decoded "
                        "frames are written, intrinsics mapped exactly through the preprocessing) or at the "
                        "model's preprocessed size (model)")
    r.add_argument("--colmap-camera", choices=("per-frame", "shared"), default="per-frame",
                   help="one PINHOLE camera per frame (default), or one shared by all frames of a size (a video), "
                        "the median of their predicted intrinsics")
    r.add_argument("--mask-black-bg", action="store_true",
                   help="drop points on black background pixels (RGB sum < 16), as VGGT's demo; every export")
    r.add_argument("--mask-white-bg", action="store_true",
                   help="drop points on white background pixels (all channels > 240), as VGGT's demo; every export")
    r.add_argument("--live-view", type=int, default=None, metavar="PORT",
                   help="watch the reconstruction grow in the browser at http://HOST:PORT (needs viser: pip "
                        "install viser); after the last frame it keeps serving until Ctrl-C")
    r.add_argument("--view-host", default="127.0.0.1", metavar="HOST",
                   help="address the live viewer listens on (default: %(default)s; 0.0.0.0 for other machines)")
    r.add_argument("--device", default="auto", help="auto (default: GPU if any), cpu, cuda, cuda:N")
    r.add_argument("--dtype", default="auto", help="auto (bfloat16 on GPU, float32 on CPU), float32, bfloat16, float16")
    r.add_argument("--overwrite", action="store_true", help="replace the outputs of an earlier run in --out")
    r.add_argument("--on-bad-image", choices=("skip", "stop"), default="skip",
                   help="an unreadable image: skip it with a warning (default) or stop naming it")
    r.add_argument("--conf-percentile", type=float, default=50.0,
                   help="per frame, keep points above this confidence percentile (default: %(default)s)")
    r.add_argument("--points-per-frame", type=int, default=20000,
                   help="random subset of confident points per frame (default: %(default)s)")
    r.add_argument("--max-points", type=int, default=5_000_000, help="cap on points.ply (default: %(default)s)")
    r.add_argument("--no-depth-png", action="store_true", help="write depth .npy only, no colorized .png")
    r.add_argument("--no-cuda-graphs", action="store_true",
                   help="run every frame eagerly (default on a GPU: replay each frame's fixed-shape work as CUDA graphs)")
    r.add_argument("--compile", action="store_true",
                   help="torch.compile each frame's fixed-shape pieces (fewer, fused kernels: ~40%% faster frames on "
                        "an H100; the first frame compiles them, ~30 s, cached on disk afterwards)")
    r.add_argument("--half-heads", action="store_true",
                   help="run the camera, depth and point heads and the camera cache in --dtype's half precision "
                        "instead of float32 (faster, half the camera cache; accuracy in benchmarks/RESULTS.md)")
    r.add_argument("--image-size", type=int, default=None,
                   help="preprocessed width (default: the model's img_size, 518 for the official model)")
    r.add_argument("--query-stride", type=int, default=None, help="RegVGGT saliency query stride (ablation)")
    r.add_argument("--config", default=None, metavar="JSON",
                   help="model sizes (JSON file or object) for a checkpoint that is not the official size and "
                        "carries no 'config' of its own; unknown keys are refused")
    r.add_argument("--intrinsics", default=None, metavar="FX,FY,CX,CY|FILE",
                   help="calibrated pinhole camera in pixels of the input images (or a file with those 4 numbers "
                        "or a 3x3 matrix): written to intrinsics.txt and used to unproject depth for the points")
    r.set_defaults(func=cmd_reconstruct)


def _add_view(sub) -> None:
    v = sub.add_parser("view", help="browse a reconstruction in the browser: points, cameras, a frame slider and "
                                    "a confidence threshold (needs viser)")
    v.add_argument("out", metavar="OUT", help="the --out folder of 'regvggt reconstruct'")
    v.add_argument("--port", type=int, default=8080,
                   help="HTTP port (default: %(default)s; the next free one if taken)")
    v.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default: %(default)s; 0.0.0.0 to reach it from other machines)")
    v.add_argument("--max-points", type=int, default=2_000_000,
                   help="points drawn at most, a random subset beyond that (default: %(default)s)")
    v.set_defaults(func=cmd_view)


def _add_eval(sub) -> None:
    e = sub.add_parser("eval", help="trajectory, video-depth and point-cloud metrics")
    esub = e.add_subparsers(dest="what", metavar="WHAT")
    t = esub.add_parser("trajectory", help="ATE and RPE of an estimated TUM trajectory against a reference, "
                                           "with Sim(3) alignment (files in evo's order: REF EST)")
    t.add_argument("ref_pos", nargs="?", metavar="REF", help="reference (ground-truth) TUM file, as evo's first file")
    t.add_argument("est_pos", nargs="?", metavar="EST", help="estimated TUM file (e.g. OUT/poses_tum.txt)")
    t.add_argument("--ref", default=None, metavar="FILE", help="the reference TUM file, named explicitly")
    t.add_argument("--est", default=None, metavar="FILE", help="the estimated TUM file, named explicitly")
    t.add_argument("--align", choices=("sim3", "se3", "none"), default="sim3", help="default: %(default)s")
    t.add_argument("--match", choices=("timestamp", "order"), default="timestamp",
                   help="pair poses by nearest timestamp (default) or by row order")
    t.add_argument("--max-diff", type=float, default=0.01, help="timestamp tolerance in seconds (default: 0.01)")
    t.add_argument("--delta", type=int, default=1, help="RPE frame distance (default: 1)")
    t.add_argument("--all-pairs", action="store_true",
                   help="RPE over every pair (i, i+delta), evo's --all_pairs; default: pairs (0, delta), "
                        "(delta, 2 delta), ... as evo (the same for --delta 1)")
    t.add_argument("--json", action="store_true", help="print one JSON object")
    t.set_defaults(func=cmd_eval_trajectory)
    dp = esub.add_parser("depth", help="video depth Abs Rel and δ<1.25 with per-sequence scale (and shift)")
    dp.add_argument("pred", metavar="PRED", help="folder of .npy depth maps (e.g. OUT/depth) or a (T,H,W) .npy")
    dp.add_argument("gt", metavar="GT", help="folder of .npy (or 16-bit .png with --png-scale) or a (T,H,W) .npy")
    dp.add_argument("--max-depth", type=float, default=None, help="ignore GT at or beyond this depth")
    dp.add_argument("--png-scale", type=float, default=None, help="GT PNG units per metre (TUM: 5000)")
    dp.add_argument("--json", action="store_true", help="print one JSON object")
    dp.set_defaults(func=cmd_eval_depth)
    pt = esub.add_parser("points", help="Accuracy, Completion, Normal Consistency of two PLY point clouds")
    pt.add_argument("pred", metavar="PRED.ply")
    pt.add_argument("gt", metavar="GT.ply")
    pt.add_argument("--k", type=int, default=30, help="neighbours for normal estimation (default: 30)")
    pt.add_argument("--max-points", type=int, default=None, help="random subset of each cloud, for speed")
    pt.add_argument("--align", choices=("none", "icp", "median+icp"), default="none",
                    help="bring PRED onto GT first: rigid point-to-point ICP from the identity, or a median "
                         "centre/scale match then ICP (default: none, the clouds are already aligned)")
    pt.add_argument("--icp-threshold", type=float, default=0.1,
                    help="ICP correspondence distance, in GT units (default: %(default)s, the 7-Scenes/NRGBD protocol)")
    pt.add_argument("--json", action="store_true", help="print one JSON object")
    pt.set_defaults(func=cmd_eval_points)
    _add_eval_run(esub)
    _add_eval_saliency_rank(esub)
    _add_eval_make_replica(esub)


def _add_eval_run(esub) -> None:
    from ..evaluation.datasets import DATASETS
    from ..evaluation.protocol import SETTINGS

    r = esub.add_parser("run", help="the paper's evaluation over a dataset on disk: every policy at RegVGGT's "
                                    "memory budget, tables and plots (docs/evaluation.md)")
    r.add_argument("dataset", metavar="DATASET", choices=tuple(DATASETS),
                   help="one of: " + ", ".join(DATASETS))
    r.add_argument("root", metavar="ROOT", help="the dataset's folder, in its published layout (docs/evaluation.md)")
    r.add_argument("--checkpoint", required=True, metavar="PATH_OR_HUB_ID",
                   help="local .pth/.pt/.safetensors, a hub id such as lch01/StreamVGGT, or 'random'")
    r.add_argument("--out", required=True, metavar="DIR",
                   help="results folder; a result already there is not run again")
    r.add_argument("--setting", choices=SETTINGS, default="standard",
                   help="standard (default): the dataset's stride and lengths, the baselines; robust: one frame "
                        "in 100, whole sequences; ablation: RegVGGT's variants at the same total")
    r.add_argument("--policies", default=None, metavar="LIST",
                   help="comma-separated policy specs (default: regvggt,xstream,infinite,evict3r,full); with "
                        "settings, separate by ';', e.g. 'regvggt;regvggt:anchor=off;regvggt:stride=3'")
    r.add_argument("--lengths", default=None, metavar="LIST",
                   help="comma-separated frames per sequence, or 'all' (default: the paper's for the dataset)")
    r.add_argument("--stride", type=int, default=None, help="frame stride (default: the dataset's; robust: 100)")
    r.add_argument("--sequences", default=None, metavar="LIST", help="comma-separated sequences (default: all)")
    r.add_argument("--retention", type=float, default=0.01,
                   help="RegVGGT's γ, which sets every policy's total (default: %(default)s)")
    r.add_argument("--icp-threshold", type=float, default=0.1, help="3D reconstruction ICP distance (default: 0.1 m)")
    r.add_argument("--voxel-size", type=float, default=0.0,
                   help="voxel down-sampling of both clouds before ICP, for speed (default: 0, none)")
    r.add_argument("--device", default="auto", help="auto (default: GPU if any), cpu, cuda, cuda:N")
    r.add_argument("--dtype", default="auto", help="auto (bfloat16 on GPU, float32 on CPU), float32, bfloat16, float16")
    r.add_argument("--image-size", type=int, default=None, help="preprocessed width (default: the model's, 518)")
    r.add_argument("--no-cuda-graphs", action="store_true", help="run every frame eagerly")
    r.add_argument("--config", default=None, metavar="JSON", help="model sizes (JSON file or object)")
    r.set_defaults(func=cmd_eval_run)


def _add_eval_saliency_rank(esub) -> None:
    from ..evaluation.saliency_trace import PAPER_OFFSETS, PAPER_REFERENCE_FRAME

    s = esub.add_parser("saliency-rank", help="trace a frame's token saliency through later frames; Spearman rank "
                                              "correlation with that frame's ranking (the paper's Observation 1)")
    s.add_argument("input", metavar="INPUT", help="image folder, video file or glob, as for reconstruct")
    s.add_argument("--checkpoint", required=True, metavar="PATH_OR_HUB_ID",
                   help="local .pth/.pt/.safetensors, a hub id such as lch01/StreamVGGT, or 'random'")
    s.add_argument("--out", required=True, metavar="DIR", help="folder for saliency_rank.csv/md/png, saliency.npy")
    s.add_argument("--layers", "--layer", default=None, metavar="LIST",
                   help="0-based global layers, e.g. 10-16 or 12 (layer i is the paper's layer i+1; default: the "
                        "paper's L_qs, its layers 11-17 of 24 = 10-16 here; another depth: the same fraction)")
    s.add_argument("--heads", "--head", default=None, metavar="LIST",
                   help="0-based heads, e.g. 0-15 or 3 (head h is the paper's head h+1; default: all, the "
                        "paper's 1-16)")
    s.add_argument("--offsets", default=",".join(map(str, PAPER_OFFSETS)), metavar="LIST",
                   help="frames after the reference frame to score at, or 'all' for every later frame "
                        "(default: %(default)s, the paper's table; the stream stops after the last)")
    s.add_argument("--reference-frame", type=int, default=PAPER_REFERENCE_FRAME,
                   help="1-based frame whose tokens are traced (default: %(default)s, the paper's)")
    s.add_argument("--query-stride", default="all", metavar="all|S",
                   help="queries that score: all (default, every token of the frame, as the paper's table) or "
                        "the patch grid of stride S (RegVGGT's own: 2)")
    s.add_argument("--policy", choices=("full", "regvggt"), default="full",
                   help="memory the stream runs with (default: full, StreamVGGT's own context)")
    s.add_argument("--retention", type=float, default=0.01, help="γ of --policy regvggt (default: %(default)s)")
    s.add_argument("--stride", type=int, default=1, help="use every N-th input frame (default: 1)")
    s.add_argument("--max-frames", type=int, default=None, help="stop after N frames")
    s.add_argument("--device", default="auto", help="auto (default: GPU if any), cpu, cuda, cuda:N")
    s.add_argument("--dtype", default="auto", help="auto (bfloat16 on GPU, float32 on CPU), float32, bfloat16, float16")
    s.add_argument("--image-size", type=int, default=None, help="preprocessed width (default: the model's, 518)")
    s.add_argument("--config", default=None, metavar="JSON", help="model sizes (JSON file or object)")
    s.set_defaults(func=cmd_eval_saliency_rank)


def _add_eval_make_replica(esub) -> None:
    from ..evaluation.replica import REPLICAS

    m = esub.add_parser("make-replica", help="write a tiny synthetic dataset in a dataset's on-disk layout, to try "
                                             "'regvggt eval run' without the data (docs/evaluation.md)")
    m.add_argument("dataset", metavar="DATASET", choices=tuple(REPLICAS), help="one of: " + ", ".join(REPLICAS))
    m.add_argument("dir", metavar="DIR", help="a new or empty folder")
    m.add_argument("--frames", type=int, default=None,
                   help="frames a sequence (default: " + ", ".join(f"{d} {n}" for d, (_, n, _) in REPLICAS.items())
                        + ")")
    m.set_defaults(func=cmd_eval_make_replica)


def _add_bench(sub) -> None:
    b = sub.add_parser("bench", help="kernel microbenchmarks (needs a GPU)")
    b.add_argument("--only", choices=tuple(BENCHES), default=None,
                   help="one benchmark; 'stream' (whole model over many frames) runs only when named")
    b.add_argument("--csv-dir", default=None, help="write each benchmark's CSV here")
    b.add_argument("--cpu", action="store_true", help="run even without a GPU")
    b.add_argument("--dir", default=None, metavar="DIR",
                   help="folder holding the bench_*.py scripts (default: benchmarks/ of the source checkout, "
                        "or of the current folder)")
    b.add_argument("extra", nargs=argparse.REMAINDER, help="after --: arguments passed to the scripts")
    b.set_defaults(func=cmd_bench)


def _add_info(sub) -> None:
    i = sub.add_parser("info", help="versions, backends, GPU")
    i.set_defaults(func=cmd_info)
