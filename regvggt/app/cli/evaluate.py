"""``regvggt eval trajectory|depth|points``: a table of metrics, or one JSON object with ``--json``."""

from __future__ import annotations

import json
import os

import numpy as np

from ..errors import InputError
from ..metrics.depth import depth_metrics
from ..metrics.points import point_cloud_metrics
from ..metrics.trajectory import read_tum, trajectory_metrics
from ..ply import read_ply
from ..writers import load_depth_stack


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


def cmd_eval_trajectory(args) -> int:
    est, gt = _read_trajectory(args.est, "estimated"), _read_trajectory(args.gt, "ground-truth")
    try:
        r = trajectory_metrics(est, gt, align=args.align, match=args.match, max_diff=args.max_diff, delta=args.delta)
    except ValueError as e:
        raise InputError(str(e)) from None
    rows = [("ATE RMSE", _fmt(r["ate"])), ("RPE trans RMSE", _fmt(r["rpe_trans"])),
            ("RPE rot RMSE", _fmt(r["rpe_rot"], " deg")), ("alignment", f"{args.align}, scale {r['scale']:.4f}"),
            ("matched poses", f"{r['pairs']} (est {len(est)}, gt {len(gt)})")]
    return _emit(args, f"trajectory: {args.est} vs {args.gt}", r, rows)


def cmd_eval_depth(args) -> int:
    preds = load_depth_stack(args.pred)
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
    try:
        r = point_cloud_metrics(pred["points"], gt["points"], pred.get("normals"), gt.get("normals"),
                                k_normals=args.k)
    except ValueError as e:
        raise InputError(str(e)) from None
    rows = [("Accuracy mean / median", f"{r['acc']:.4f} / {r['acc_med']:.4f}"),
            ("Completion mean / median", f"{r['comp']:.4f} / {r['comp_med']:.4f}"),
            ("Normal consistency mean / median", f"{r['nc']:.4f} / {r['nc_med']:.4f}"),
            ("points pred / gt", f"{r['n_pred']} / {r['n_gt']}")]
    return _emit(args, f"point cloud: {args.pred} vs {args.gt}", r, rows)
