"""Point clouds: Accuracy, Completion and Normal Consistency (mean and median), as in the
DUSt3R / Spann3R / CUT3R 7-Scenes and NRGBD evaluation, and the alignment before them
(the protocol's median shift and scale, then rigid point-to-point ICP).

``scipy`` is used when installed to speed up nearest-neighbour queries;
otherwise an exact, chunked ``torch.cdist``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "nearest_neighbors", "estimate_normals", "point_cloud_metrics", "scale_shift_align", "center_crop_mask", "icp",
    "voxel_downsample", "align_point_clouds", "reconstruction_metrics",
]


def _have_scipy() -> bool:
    try:
        import scipy.spatial  # noqa: F401
    except ImportError:
        return False
    return True


def nearest_neighbors(
    query: np.ndarray, ref: np.ndarray, k: int = 1, chunk: int = 4096
) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest points of ``ref`` to each point of ``query``.

    Uses ``scipy.spatial.cKDTree`` when installed; otherwise an exact,
    chunked ``torch.cdist`` (O(N·M), fine up to ~10⁵ points a side).

    Args:
        query: ``(N, 3)``; ref: ``(M, 3)``.
    Returns:
        ``(dist, idx)``: ``(N,)`` each for ``k == 1``, else ``(N, k)``.
    """
    query = np.ascontiguousarray(query, dtype=np.float64)
    ref = np.ascontiguousarray(ref, dtype=np.float64)
    if len(ref) == 0 or len(query) == 0:
        raise ValueError(f"nearest_neighbors: empty point set ({len(query)} query, {len(ref)} reference)")
    k = min(k, len(ref))
    if _have_scipy():
        from scipy.spatial import cKDTree

        dist, idx = cKDTree(ref).query(query, k=k, workers=-1)
        return np.asarray(dist), np.asarray(idx, dtype=np.int64)
    import torch

    r = torch.from_numpy(ref)
    ds, ix = [], []
    for start in range(0, len(query), chunk):
        q = torch.from_numpy(query[start : start + chunk])
        # the matmul form of cdist loses ~1e-9 to cancellation; exact differences keep identical points at 0
        d = torch.cdist(q, r, compute_mode="donot_use_mm_for_euclid_dist")
        v, i = d.topk(k, dim=1, largest=False)
        ds.append(v.numpy())
        ix.append(i.numpy())
    dist, idx = np.concatenate(ds), np.concatenate(ix).astype(np.int64)
    if k == 1:
        return dist[:, 0], idx[:, 0]
    return dist, idx


def estimate_normals(points: np.ndarray, k: int = 30) -> np.ndarray:
    """Unit normals ``(N, 3)`` of ``points (N, 3)`` from PCA of each point's ``k`` nearest neighbours.

    The normal is the eigenvector of the smallest eigenvalue of the
    neighbourhood covariance (Open3D's ``estimate_normals`` with a k-NN
    search, whose default is k = 30). Orientation is arbitrary, which is
    fine for the normal-consistency metric (it uses ``|n_a · n_b|``).
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 3:
        raise ValueError(f"estimate_normals: need at least 3 points, got {len(points)}")
    k = max(3, min(k, len(points)))
    _, idx = nearest_neighbors(points, points, k=k)
    normals = np.empty_like(points)
    for start in range(0, len(points), 65536):
        nb = points[idx[start : start + 65536]]  # (n, k, 3)
        nb = nb - nb.mean(axis=1, keepdims=True)
        cov = np.einsum("nki,nkj->nij", nb, nb)
        _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
        normals[start : start + 65536] = vecs[:, :, 0]
    return normals


def point_cloud_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    pred_normals: np.ndarray | None = None,
    gt_normals: np.ndarray | None = None,
    k_normals: int = 30,
) -> dict:
    """Accuracy, Completion and Normal Consistency of a reconstructed point cloud.

    * Accuracy: distance from each predicted point to its nearest GT point.
    * Completion: distance from each GT point to its nearest predicted point.
    * Normal consistency: ``|n_pred · n_gt|`` over both of those matchings;
      NC is the average of the two directions (as in DUSt3R / Spann3R / CUT3R).

    Both clouds must already be in the same frame and scale. Normals are
    estimated by k-NN PCA where not given.

    Args:
        pred: ``(N, 3)``; gt: ``(M, 3)``; normals ``(N, 3)`` / ``(M, 3)`` or None.
    Returns:
        dict with ``acc``, ``acc_med``, ``comp``, ``comp_med``, ``nc``,
        ``nc_med`` (and the per-direction ``nc_acc``, ``nc_comp``), ``n_pred``, ``n_gt``.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    for name, p in (("pred", pred), ("gt", gt)):
        if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
            raise ValueError(f"point_cloud_metrics: {name} must be a non-empty (N, 3) array, got {p.shape}")
    if pred_normals is None:
        pred_normals = estimate_normals(pred, k_normals)
    if gt_normals is None:
        gt_normals = estimate_normals(gt, k_normals)

    def unit(n):
        n = np.asarray(n, dtype=np.float64)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    pred_normals, gt_normals = unit(pred_normals), unit(gt_normals)
    d_acc, i_acc = nearest_neighbors(pred, gt)
    d_comp, i_comp = nearest_neighbors(gt, pred)
    nc_acc = np.abs(np.sum(pred_normals * gt_normals[i_acc], axis=1))
    nc_comp = np.abs(np.sum(gt_normals * pred_normals[i_comp], axis=1))
    return {
        "acc": float(d_acc.mean()),
        "acc_med": float(np.median(d_acc)),
        "comp": float(d_comp.mean()),
        "comp_med": float(np.median(d_comp)),
        "nc": float((nc_acc.mean() + nc_comp.mean()) / 2),
        "nc_med": float((np.median(nc_acc) + np.median(nc_comp)) / 2),
        "nc_acc": float(nc_acc.mean()),
        "nc_comp": float(nc_comp.mean()),
        "n_pred": int(len(pred)),
        "n_gt": int(len(gt)),
    }


# --------------------------------------------------------------------------- #
# Alignment: the CUT3R / StreamVGGT protocol, and ICP
# --------------------------------------------------------------------------- #

def _lower_median(x: np.ndarray, axis=0) -> np.ndarray:
    """The lower of the two middle values for an even count, as ``torch.median``/``nanmedian`` (the protocol's)."""
    x = np.asarray(x)
    n = x.shape[axis]
    if n == 0:
        raise ValueError("median of an empty set")
    return np.take(np.partition(x, (n - 1) // 2, axis=axis), (n - 1) // 2, axis=axis)


def scale_shift_align(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """CUT3R's ``Regr3D_t_ScaleShiftInv(norm_mode=False, gt_scale=True)`` alignment of predicted to GT points.

    Each cloud's median depth (z, over the valid pixels of all frames) is
    subtracted from its z; then the prediction is scaled about the origin by
    ``gt_scale / pred_scale``, a scale being the median distance of the
    valid points to their per-axis median (the prediction's clipped to
    [1e-3, 1e3]). Medians are the lower median, as ``torch.nanmedian``.

    Args:
        pred, gt: ``(..., 3)`` points in the first camera's frame; valid: ``(...)`` bool (GT validity).
    Returns:
        ``(pred_aligned, gt_shifted, info)`` with info ``scale``, ``pred_shift_z``, ``gt_shift_z``.
    """
    pred = np.array(pred, dtype=np.float64)
    gt = np.array(gt, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if pred.shape != gt.shape or pred.shape[-1] != 3 or valid.shape != pred.shape[:-1]:
        raise ValueError(f"scale_shift_align: pred {pred.shape}, gt {gt.shape} must be (..., 3) with valid "
                         f"(...), got valid {valid.shape}")
    if not valid.any():
        raise ValueError("scale_shift_align: no valid ground-truth point")
    shifts = []
    for p in (pred, gt):
        z = _lower_median(p[valid][:, 2])
        p[..., 2] -= z
        shifts.append(float(z))

    def scale(p):
        pts = p[valid]
        return float(_lower_median(np.linalg.norm(pts - _lower_median(pts, axis=0), axis=1)))

    s = scale(gt) / float(np.clip(scale(pred), 1e-3, 1e3))
    pred *= s
    return pred, gt, {"scale": s, "pred_shift_z": shifts[0], "gt_shift_z": shifts[1]}


def center_crop_mask(height: int, width: int, size: int | None = 224) -> np.ndarray:
    """``(H, W)`` bool: the ``size x size`` window centred on ``(W // 2, H // 2)`` (clipped), as the protocol crops."""
    mask = np.zeros((height, width), dtype=bool)
    if size is None:
        mask[:] = True
        return mask
    cy, cx, half = height // 2, width // 2, size // 2
    mask[max(0, cy - half): cy + half, max(0, cx - half): cx + half] = True
    return mask


class _Index:
    """Nearest neighbours in a fixed reference cloud: one k-d tree (scipy), else :func:`nearest_neighbors`."""

    def __init__(self, ref: np.ndarray):
        self.ref = np.ascontiguousarray(ref, dtype=np.float64)
        self.tree = None
        if _have_scipy():
            from scipy.spatial import cKDTree

            self.tree = cKDTree(self.ref)

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.tree is None:
            return nearest_neighbors(points, self.ref)
        dist, idx = self.tree.query(points, k=1, workers=-1)
        return np.asarray(dist), np.asarray(idx, dtype=np.int64)


def _apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ transform[:3, :3].T + transform[:3, 3]


def icp(
    source: np.ndarray,
    target: np.ndarray,
    threshold: float,
    init: np.ndarray | None = None,
    max_iterations: int = 30,
    relative_fitness: float = 1e-6,
    relative_rmse: float = 1e-6,
) -> dict:
    """Rigid point-to-point ICP of ``source (N, 3)`` onto ``target (M, 3)``, as Open3D's ``registration_icp``.

    Correspondences: each source point's nearest target point within
    ``threshold``; each iteration fits the rigid transform of those pairs
    (Kabsch, no scale) and stops when fitness and inlier RMSE both change by
    less than the relative criteria, or after ``max_iterations`` (Open3D's
    defaults: 30, 1e-6, 1e-6).

    Returns:
        dict with ``transformation`` (4, 4) mapping source to target, ``fitness``
        (share of source points with a correspondence), ``inlier_rmse``, ``iterations``.
    """
    from .trajectory import umeyama

    source = np.asarray(source, dtype=np.float64)
    if threshold <= 0:
        raise ValueError(f"icp: threshold must be > 0, got {threshold}")
    index = _Index(target)
    transform = np.eye(4) if init is None else np.array(init, dtype=np.float64)
    moved = _apply(transform, source)

    def evaluate(points):
        d, i = index.query(points)
        ok = d <= threshold
        n = int(ok.sum())
        rmse = float(np.sqrt(np.mean(d[ok] ** 2))) if n else 0.0
        return ok, i, n / max(len(points), 1), rmse

    ok, idx, fitness, rmse = evaluate(moved)
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        if ok.sum() < 3:
            break
        _, r, t = umeyama(moved[ok], index.ref[idx[ok]], with_scale=False)
        update = np.eye(4)
        update[:3, :3], update[:3, 3] = r, t
        transform = update @ transform
        moved = _apply(update, moved)
        previous = (fitness, rmse)
        ok, idx, fitness, rmse = evaluate(moved)
        if abs(previous[0] - fitness) < relative_fitness and abs(previous[1] - rmse) < relative_rmse:
            break
    return {"transformation": transform, "fitness": fitness, "inlier_rmse": rmse, "iterations": iterations}


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """The mean of the points in each occupied ``voxel_size`` cube (Open3D's ``voxel_down_sample``), ``(n, 3)``.

    The grid starts half a voxel below the cloud's minimum, as Open3D's does (a grid laid at the minimum
    groups the points differently)."""
    points = np.asarray(points, dtype=np.float64)
    if voxel_size <= 0 or len(points) == 0:
        return points
    keys = np.floor((points - (points.min(axis=0) - 0.5 * voxel_size)) / voxel_size).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse, points)
    return sums / counts[:, None]


def align_point_clouds(pred: np.ndarray, gt: np.ndarray, method: str = "icp", threshold: float = 0.1) -> tuple:
    """Bring a predicted cloud onto the GT one without correspondences: ``(pred_aligned (N, 3), info)``.

    method: ``"none"``; ``"icp"``: rigid point-to-point ICP from the identity
    within ``threshold``; ``"median+icp"``: first a similarity matching the
    clouds' per-axis median and median distance to it (the protocol's
    median statistics), then ICP.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    info: dict = {"align": method}
    if method == "none":
        return pred, info
    if method not in ("icp", "median+icp"):
        raise ValueError(f"align must be 'none', 'icp' or 'median+icp', got {method!r}")
    if method == "median+icp":
        cp, cg = _lower_median(pred, axis=0), _lower_median(gt, axis=0)
        sp = float(_lower_median(np.linalg.norm(pred - cp, axis=1)))
        sg = float(_lower_median(np.linalg.norm(gt - cg, axis=1)))
        s = sg / max(sp, 1e-12)
        pred = (pred - cp) * s + cg
        info["scale"] = s
    res = icp(pred, gt, threshold)
    info.update(icp_fitness=res["fitness"], icp_rmse=res["inlier_rmse"], icp_iterations=res["iterations"])
    return _apply(res["transformation"], pred), info


def reconstruction_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    valid: np.ndarray,
    crop: int | None = 224,
    icp_threshold: float = 0.1,
    k_normals: int = 30,
    voxel_size: float = 0.0,
    c2w0: np.ndarray | None = None,
) -> dict:
    """Accuracy, Completion, Normal Consistency of a streamed reconstruction, the CUT3R / StreamVGGT protocol.

    1. :func:`scale_shift_align` over every valid pixel of every frame;
    2. keep the centre ``crop x crop`` window of each frame, GT-valid and finite pixels;
    3. (optional) voxel down-sampling of both clouds, in the GT's world frame (``c2w0``, the first camera's
       camera-to-world pose; the identity if not given) with the GT's median depth restored, as the protocol
       does: the voxel grid is the one thing that depends on the frame;
    4. rigid ICP of the prediction onto the GT (``icp_threshold``: 0.1 m on 7-Scenes and NRGBD);
    5. k-NN normals (k = 30, Open3D's default) and :func:`point_cloud_metrics`.

    Args:
        pred: ``(F, H, W, 3)`` predicted points (the model's world = first camera frame).
        gt: ``(F, H, W, 3)`` GT points in the first camera's frame; valid: ``(F, H, W)`` bool;
        c2w0: ``(4, 4)`` or None.
    Returns:
        :func:`point_cloud_metrics`'s dict plus ``scale``, ``icp_fitness``, ``icp_rmse``.
    """
    pred = np.asarray(pred)
    if pred.ndim != 4 or pred.shape[-1] != 3:
        raise ValueError(f"reconstruction_metrics: pred must be (F, H, W, 3), got {pred.shape}")
    pred_a, gt_s, info = scale_shift_align(pred, gt, valid)
    window = center_crop_mask(pred.shape[1], pred.shape[2], crop)[None]
    keep = np.asarray(valid, dtype=bool) & window & np.isfinite(pred_a).all(-1) & np.isfinite(gt_s).all(-1)
    p, g = pred_a[keep], gt_s[keep]
    if len(p) < 3:
        raise ValueError(f"reconstruction_metrics: only {len(p)} valid points in the evaluated window")
    if voxel_size:
        world = np.eye(4) if c2w0 is None else np.asarray(c2w0, dtype=np.float64)
        p, g = (_apply(world, x + [0.0, 0.0, info["gt_shift_z"]]) for x in (p, g))
        p, g = voxel_downsample(p, voxel_size), voxel_downsample(g, voxel_size)
    res = icp(p, g, icp_threshold)
    p = _apply(res["transformation"], p)
    out = point_cloud_metrics(p, g, k_normals=k_normals)
    out.update(scale=info["scale"], icp_fitness=res["fitness"], icp_rmse=res["inlier_rmse"])
    return out
