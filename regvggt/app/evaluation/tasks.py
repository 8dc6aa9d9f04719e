"""The three evaluation tasks: what each keeps of a streamed frame, and its metrics over a prefix of the stream.

* ``pose``  -- ATE, RPE trans, RPE rot: one Sim(3) Umeyama alignment of the camera
  centres, RPE between consecutive frames (evo ``ape``/``rpe`` as CUT3R / TTT3R run it).
* ``recon`` -- Accuracy, Completion, Normal Consistency (mean, median) after the
  CUT3R / StreamVGGT alignment (:func:`~regvggt.app.metrics.points.reconstruction_metrics`).
* ``depth`` -- Abs Rel and δ<1.25 with a per-sequence L1 scale, and with an L1
  scale and shift (:func:`~regvggt.app.metrics.depth.video_depth_metrics`).

A collector is fed every frame's predictions as they stream, so that one run
of a length-independent policy serves every sequence length (its prefixes).
"""

from __future__ import annotations

import numpy as np

from ..metrics.depth import resize_bicubic, aligned_depth_scores
from ..metrics.points import reconstruction_metrics
from ..metrics.trajectory import Trajectory, trajectory_metrics
from .datasets import Sequence
from .preprocess import recon_grid

__all__ = ["METRICS", "Collector", "PoseCollector", "ReconCollector", "DepthCollector", "collector_for"]

# task -> (result key, column title, lower is better)
METRICS = {
    "pose": [("ate", "ATE", True), ("rpe_trans", "RPE trans", True), ("rpe_rot", "RPE rot (deg)", True)],
    "recon": [("acc", "Acc", True), ("acc_med", "Acc med", True), ("comp", "Comp", True),
              ("comp_med", "Comp med", True), ("nc", "NC", False), ("nc_med", "NC med", False)],
    "depth": [("abs_rel", "Abs Rel (scale)", True), ("delta_1.25", "δ<1.25 (scale)", False),
              ("abs_rel_ss", "Abs Rel (scale&shift)", True), ("delta_1.25_ss", "δ<1.25 (scale&shift)", False)],
}


def _c2w(extrinsic: np.ndarray) -> np.ndarray:
    """World-to-camera (3, 4) -> camera-to-world (4, 4)."""
    w2c = np.eye(4)
    w2c[:3] = np.asarray(extrinsic, dtype=np.float64).reshape(3, 4)
    return np.linalg.inv(w2c)


class Collector:
    """What a task keeps of each frame of one sequence; ``metrics(n)`` scores the first ``n`` frames."""

    def __init__(self, seq: Sequence, **options):
        self.seq, self.options = seq, options
        self.count = 0

    def add(self, i: int, pred: dict) -> None:
        """Frame ``i`` (stream order) with its predictions (numpy, batch item 0)."""
        raise NotImplementedError

    def metrics(self, n: int) -> dict:
        raise NotImplementedError


class PoseCollector(Collector):
    def __init__(self, seq, **options):
        super().__init__(seq, **options)
        self.est: list[np.ndarray] = []

    def add(self, i, pred):
        self.est.append(_c2w(pred["extrinsic"]))
        self.count += 1

    def metrics(self, n):
        est = np.stack(self.est[:n])
        gt = np.stack([self.seq.c2w(i) for i in range(n)])
        ok = np.isfinite(gt).all(axis=(1, 2))  # ScanNet marks lost tracking with -inf poses
        t = np.arange(n, dtype=np.float64)[ok]
        r = trajectory_metrics(Trajectory(t, est[ok]), Trajectory(t, gt[ok]), align="sim3", match="order")
        return {"ate": r["ate"], "rpe_trans": r["rpe_trans"], "rpe_rot": r["rpe_rot"], "pairs": r["pairs"]}


class ReconCollector(Collector):
    """Keeps, per frame, the GT points on the model's grid (depth by nearest, the adjusted intrinsics)."""

    def __init__(self, seq, **options):
        super().__init__(seq, **options)
        self.grid = recon_grid(seq, options["target"], options["patch"])
        self.pred, self.gt, self.valid = [], [], []

    def add(self, i, pred):
        pts, valid = self.seq.world_points(i, self.grid)
        self.gt.append(pts.astype(np.float32))
        self.valid.append(valid)
        self.pred.append(np.asarray(pred["world_points"], dtype=np.float32))
        self.count += 1

    def metrics(self, n):
        c2w0 = self.seq.c2w(0)
        if not np.isfinite(c2w0).all():
            raise ValueError(f"{self.seq.name}: the first frame has no GT pose")
        w2c0 = np.linalg.inv(c2w0)
        gt = np.stack(self.gt[:n]).astype(np.float64) @ w2c0[:3, :3].T + w2c0[:3, 3]
        o = self.options
        r = reconstruction_metrics(np.stack(self.pred[:n]), gt, np.stack(self.valid[:n]), crop=o.get("crop", 224),
                                   icp_threshold=o.get("icp_threshold", 0.1), voxel_size=o.get("voxel_size", 0.0),
                                   c2w0=c2w0)  # the reference down-samples in the world frame
        return {k: r[k] for k in ("acc", "acc_med", "comp", "comp_med", "nc", "nc_med", "nc_acc", "nc_comp",
                                  "n_pred", "n_gt", "icp_fitness")}


class DepthCollector(Collector):
    """Keeps, per frame, the prediction resized to the GT (bicubic) at the valid GT pixels (0 < GT < 70 m)."""

    max_depth = 70.0

    def __init__(self, seq, **options):
        super().__init__(seq, **options)
        self.pred, self.gt = [], []

    def add(self, i, pred):
        g = self.seq.depth(i)  # the model saw the whole frame (resized, not cropped)
        p = resize_bicubic(np.asarray(pred["depth"], dtype=np.float64).squeeze(), g.shape)
        valid = (g > 0) & (g < self.max_depth)
        self.pred.append(p[valid].astype(np.float32))
        self.gt.append(g[valid].astype(np.float32))
        self.count += 1

    def metrics(self, n):
        p = np.concatenate(self.pred[:n]).astype(np.float64)
        g = np.concatenate(self.gt[:n]).astype(np.float64)
        if p.size == 0:
            raise ValueError(f"{self.seq.name}: no valid GT depth in the first {n} frames")
        scores = aligned_depth_scores(p, g, ("scale", "scale&shift"))
        return {"pixels": int(p.size), "abs_rel": scores["scale"]["abs_rel"],
                "delta_1.25": scores["scale"]["delta_1.25"], "abs_rel_ss": scores["scale&shift"]["abs_rel"],
                "delta_1.25_ss": scores["scale&shift"]["delta_1.25"]}


def collector_for(task: str, seq: Sequence, **options) -> Collector:
    """The collector of ``task`` for one sequence; options: ``target``/``patch`` (the preprocessing),
    recon's ``crop``, ``icp_threshold``, ``voxel_size``."""
    kinds = {"pose": PoseCollector, "recon": ReconCollector, "depth": DepthCollector}
    if task not in kinds:
        raise ValueError(f"unknown task {task!r}")
    return kinds[task](seq, **options)
