"""Point clouds: Accuracy, Completion and Normal Consistency (mean and median), as in the
DUSt3R / Spann3R / CUT3R 7-Scenes and NRGBD evaluation.

``scipy`` is used when installed to speed up nearest-neighbour queries;
otherwise an exact, chunked ``torch.cdist``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["nearest_neighbors", "estimate_normals", "point_cloud_metrics"]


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

        dist, idx = cKDTree(ref).query(query, k=k)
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
