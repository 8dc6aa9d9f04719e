"""``regvggt eval trajectory|depth|points``: a table of metrics, or one JSON object with ``--json``."""

from __future__ import annotations

import json
import os

import numpy as np

from ..errors import InputError, info
from ..metrics.depth import depth_metrics
from ..metrics.points import align_point_clouds, point_cloud_metrics
from ..metrics.trajectory import read_tum, trajectory_metrics
from ..ply import read_ply
from ..writers import TumWriter, load_depth_stack, read_json


def _print_table(title: str, rows: list[tuple[str, str]]) -> None:
    width = max(len(k) for k, _ in rows)
    print(title)
    print("-" * max(len(title), width + 16))
    for k, v in rows:
        print(f"{k:<{width}}  {v}")


def _fmt(x, unit: str = "", digits: int = 4) -> str:
    if isinstance(x, float):
        return f"{x:.{digits}f}{unit}"
    return f"{x}{unit}"


def _emit(args, title: str, result: dict, rows: list[tuple[str, str]]) -> int:
    if args.json:
        print(json.dumps(result, sort_keys=False))
    else:
        _print_table(title, rows)
    return 0


def _read_trajectory(path: str, what: str):
    if not os.path.isfile(path):
        raise InputError(f"{what} trajectory not found: {path}")
    try:
        return read_tum(path)
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(str(e)) from None


def _written_by_reconstruct(path: str) -> bool:
    """A ``poses_tum.txt`` of ``regvggt reconstruct`` (its name or its header line): an estimate."""
    if os.path.basename(path) == "poses_tum.txt":
        return True
    try:
        with open(path, encoding="utf-8") as f:
            return f.readline() == TumWriter.HEADER
    except (OSError, UnicodeDecodeError):
        return False


def trajectory_files(args) -> tuple[str, str]:
    """``(reference, estimate)`` from ``--ref``/``--est`` and the positional files (evo's order: REF EST).

    Positional files are noted on stderr with the role each got; an estimate
    written by ``reconstruct`` given first, where the reference goes, is
    refused (the order was EST GT before), asking for ``--ref``/``--est``.
    """
    pos = [p for p in (args.ref_pos, args.est_pos) if p is not None]
    ref, est = args.ref, args.est
    if ref is not None and est is not None:
        if pos:
            raise InputError(f"eval trajectory: --ref and --est name both files; drop the positional {' '.join(pos)}")
        return ref, est
    if ref is not None or est is not None:
        if len(pos) != 1:
            given, other = ("--ref", "--est") if ref is not None else ("--est", "--ref")
            raise InputError(f"eval trajectory: {given} needs the other file too, as {other} FILE or one positional "
                             f"file (got {len(pos)})")
        return (ref, pos[0]) if ref is not None else (pos[0], est)
    if len(pos) != 2:
        raise InputError("eval trajectory needs two TUM files: REF EST (evo's order, reference first) "
                         "or --ref FILE --est FILE")
    ref, est = pos
    if _written_by_reconstruct(ref) and not _written_by_reconstruct(est):
        raise InputError(
            f"{ref} looks like the estimate 'regvggt reconstruct' writes, but it came first, where the reference "
            f"goes (positional files are REF EST, as in evo; before they were EST GT). Name the roles: "
            f"--ref {est} --est {ref}"
        )
    info(f"reference: {ref}; estimate: {est} (positional files are taken as REF EST, evo's order; "
         "--ref/--est name them)")
    return ref, est


def cmd_eval_trajectory(args) -> int:
    ref_path, est_path = trajectory_files(args)
    gt, est = _read_trajectory(ref_path, "reference"), _read_trajectory(est_path, "estimated")
    try:
        r = trajectory_metrics(est, gt, align=args.align, match=args.match, max_diff=args.max_diff, delta=args.delta,
                               all_pairs=args.all_pairs)
    except ValueError as e:
        raise InputError(f"eval trajectory --ref {ref_path} --est {est_path}: {e}") from None
    r = {**r, "ref": ref_path, "est": est_path}
    pairs = "all pairs (i, i+delta)" if args.all_pairs else f"pairs (0, {args.delta}), ({args.delta}, {2 * args.delta}), ..."
    rows = [("ATE RMSE", _fmt(r["ate"])), ("RPE trans RMSE", _fmt(r["rpe_trans"])),
            ("RPE rot RMSE", _fmt(r["rpe_rot"], " deg")),
            ("RPE pairs", f"{r['rpe_pairs']}, delta {args.delta}, {pairs}" if args.delta > 1 else str(r["rpe_pairs"])),
            ("alignment", f"{args.align}, scale {r['scale']:.4f}"),
            ("matched poses", f"{r['pairs']} (est {len(est)}, ref {len(gt)})")]
    return _emit(args, f"trajectory: {est_path} against reference {ref_path}", r, rows)


def _complete_frames(depth_dir: str) -> int | None:
    """Frames a ``reconstruct`` run finished, from the ``run.json`` beside its ``depth/`` folder (None: no such run).

    A run that was killed may have written files of a frame it never
    finished; ``run.json``'s ``frames_done`` is counted only after a frame's
    files are all in place.
    """
    path = os.path.join(os.path.dirname(os.path.abspath(depth_dir)), "run.json")
    if os.path.basename(os.path.normpath(depth_dir)) != "depth" or not os.path.isfile(path):
        return None
    run = read_json(path)
    if not (run and run.get("command") == "reconstruct" and isinstance(run.get("frames_done"), int)):
        return None
    return run["frames_done"]


def cmd_eval_depth(args) -> int:
    frames = _complete_frames(args.pred) if os.path.isdir(args.pred) else None
    if frames is not None:
        extra = sum(1 for n in os.listdir(args.pred) if n.endswith(".npy")) - frames
        if extra > 0:
            info(f"{args.pred}: run.json says {frames} frames are complete; {extra} later .npy file(s) are left out")
    preds = load_depth_stack(args.pred, frames=frames)
    gts = load_depth_stack(args.gt, png_scale=args.png_scale)
    if len(preds) != len(gts):
        raise InputError(f"{len(preds)} predicted depth maps in {args.pred} but {len(gts)} in {args.gt}")
    try:
        r = depth_metrics(preds, gts, max_depth=args.max_depth)
    except ValueError as e:
        raise InputError(str(e)) from None
    rows = [("Abs Rel (median scale)", _fmt(r["abs_rel"])), ("δ<1.25 (median scale)", _fmt(r["delta_1.25"])),
            ("Abs Rel (scale & shift)", _fmt(r["abs_rel_ss"])),
            ("δ<1.25 (scale & shift)", _fmt(r["delta_1.25_ss"])),
            ("frames / valid pixels", f"{r['frames']} / {r['pixels']}")]
    return _emit(args, f"video depth: {args.pred} vs {args.gt}", r, rows)


def _subsample(cloud: dict, max_points: int | None, rng: np.random.Generator) -> dict:
    """A random subset of at most ``max_points`` (keeps the nearest-neighbour cost bounded on huge clouds)."""
    n = len(cloud["points"])
    if max_points and n > max_points:
        idx = rng.choice(n, max_points, replace=False)
        return {k: v[idx] for k, v in cloud.items()}
    return cloud


def cmd_eval_points(args) -> int:
    rng = np.random.default_rng(0)
    pred, gt = read_ply(args.pred), read_ply(args.gt)
    pred, gt = _subsample(pred, args.max_points, rng), _subsample(gt, args.max_points, rng)
    align = getattr(args, "align", "none")
    try:
        points, info = align_point_clouds(pred["points"], gt["points"], align, getattr(args, "icp_threshold", 0.1))
        normals = pred.get("normals") if align == "none" else None  # moved points: their normals are re-estimated
        r = point_cloud_metrics(points, gt["points"], normals, gt.get("normals"), k_normals=args.k)
    except ValueError as e:
        raise InputError(str(e)) from None
    r.update({k: v for k, v in info.items() if k != "align"}, align=align)
    rows = [("Accuracy mean / median", f"{r['acc']:.4f} / {r['acc_med']:.4f}"),
            ("Completion mean / median", f"{r['comp']:.4f} / {r['comp_med']:.4f}"),
            ("Normal consistency mean / median", f"{r['nc']:.4f} / {r['nc_med']:.4f}"),
            ("points pred / gt", f"{r['n_pred']} / {r['n_gt']}")]
    if align != "none":
        rows.append(("alignment", f"{align}, ICP fitness {r['icp_fitness']:.3f}"))
    return _emit(args, f"point cloud: {args.pred} vs {args.gt}", r, rows)
