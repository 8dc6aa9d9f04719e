"""Evaluation metrics of streaming 3D reconstruction, as the papers report them.

Everything here needs only numpy (and torch for the brute-force nearest
neighbour fallback); ``scipy`` is used when installed to speed up nearest
neighbour queries.

* Trajectory (camera pose) — ``ate``, ``rpe``: ATE RMSE and RPE (translation,
  rotation in degrees) between consecutive frames after one Sim(3) Umeyama
  alignment of the estimated camera centres to the ground truth, as in the
  CUT3R / TTT3R protocol (evo ``ape``/``rpe`` with ``align=True,
  correct_scale=True, delta=1 frame``).
* Video depth — ``depth_metrics``: Abs Rel and δ<1.25 after one scale per
  sequence (median ratio) or one scale and shift per sequence (least squares).
* Point clouds — ``point_cloud_metrics``: Accuracy, Completion and Normal
  Consistency (mean and median), as in the DUSt3R / Spann3R / CUT3R 7-Scenes
  and NRGBD evaluation.

Poses are camera-to-world ``(N, 4, 4)`` float64 arrays unless said otherwise.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Trajectory",
    "read_tum",
    "write_tum",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "poses_from_tum",
    "associate",
    "umeyama",
    "apply_sim3",
    "ate",
    "rpe",
    "trajectory_metrics",
    "align_depth",
    "depth_metrics",
    "nearest_neighbors",
    "estimate_normals",
    "point_cloud_metrics",
]


# --------------------------------------------------------------------------- #
# Rotations and TUM files
# --------------------------------------------------------------------------- #

def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` in XYZW order -> rotation matrices ``(..., 3, 3)``.

    Quaternions are normalized first, so slightly denormalized input is fine.
    """
    q = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0):
        raise ValueError("quat_to_rotmat: got a zero quaternion")
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def rotmat_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` XYZW with w >= 0.

    Shepperd's method: picks the largest of (w, x, y, z) as the pivot so it is
    stable for every rotation, including 180° ones.
    """
    r = np.asarray(r, dtype=np.float64)
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"rotmat_to_quat: expected (..., 3, 3), got shape {r.shape}")
    batch = r.shape[:-2]
    m = r.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    pivot = np.argmax(np.concatenate([tr[:, None], diag], axis=1), axis=1)
    for i in range(m.shape[0]):
        a = m[i]
        if pivot[i] == 0:
            s = 2.0 * math.sqrt(max(1.0 + tr[i], 1e-300))
            w = 0.25 * s
            x = (a[2, 1] - a[1, 2]) / s
            y = (a[0, 2] - a[2, 0]) / s
            z = (a[1, 0] - a[0, 1]) / s
        elif pivot[i] == 1:
            s = 2.0 * math.sqrt(max(1.0 + a[0, 0] - a[1, 1] - a[2, 2], 1e-300))
            w = (a[2, 1] - a[1, 2]) / s
            x = 0.25 * s
            y = (a[0, 1] + a[1, 0]) / s
            z = (a[0, 2] + a[2, 0]) / s
        elif pivot[i] == 2:
            s = 2.0 * math.sqrt(max(1.0 + a[1, 1] - a[0, 0] - a[2, 2], 1e-300))
            w = (a[0, 2] - a[2, 0]) / s
            x = (a[0, 1] + a[1, 0]) / s
            y = 0.25 * s
            z = (a[1, 2] + a[2, 1]) / s
        else:
            s = 2.0 * math.sqrt(max(1.0 + a[2, 2] - a[0, 0] - a[1, 1], 1e-300))
            w = (a[1, 0] - a[0, 1]) / s
            x = (a[0, 2] + a[2, 0]) / s
            y = (a[1, 2] + a[2, 1]) / s
            z = 0.25 * s
        q = np.array([x, y, z, w])
        q /= np.linalg.norm(q)
        out[i] = -q if q[3] < 0 else q
    return out.reshape(batch + (4,))


@dataclass
class Trajectory:
    """A timestamped camera-to-world trajectory.

    Attributes:
        timestamps: ``(N,)`` float64.
        poses: ``(N, 4, 4)`` float64 camera-to-world matrices.
    """

    timestamps: np.ndarray
    poses: np.ndarray

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def positions(self) -> np.ndarray:
        """Camera centres ``(N, 3)``."""
        return self.poses[:, :3, 3]


def poses_from_tum(rows: np.ndarray) -> Trajectory:
    """``(N, 8)`` rows ``timestamp tx ty tz qx qy qz qw`` -> :class:`Trajectory`."""
    rows = np.asarray(rows, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != 8:
        raise ValueError(f"TUM rows must have 8 columns, got shape {rows.shape}")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = quat_to_rotmat(rows[:, 4:8])
    poses[:, :3, 3] = rows[:, 1:4]
    return Trajectory(rows[:, 0].copy(), poses)


def read_tum(path: str | os.PathLike) -> Trajectory:
    """Read a TUM trajectory file (``timestamp tx ty tz qx qy qz qw`` per line).

    Lines starting with ``#`` and blank lines are skipped; commas are accepted
    as separators too. Raises ``ValueError`` naming the file and line on a
    malformed row.
    """
    rows = []
    with open(path, "r", encoding="utf-8") as f:
        for lineno, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.replace(",", " ").split()
            if len(parts) != 8:
                raise ValueError(
                    f"{path}:{lineno}: expected 8 values 'timestamp tx ty tz qx qy qz qw', "
                    f"got {len(parts)}"
                )
            try:
                rows.append([float(p) for p in parts])
            except ValueError:
                raise ValueError(f"{path}:{lineno}: not a number in {line!r}") from None
    if not rows:
        raise ValueError(f"{path}: no poses in file")
    return poses_from_tum(np.array(rows))


def write_tum(path: str | os.PathLike, traj: Trajectory) -> None:
    """Write a :class:`Trajectory` as a TUM file."""
    q = rotmat_to_quat(traj.poses[:, :3, :3])
    t = traj.positions
    with open(path, "w", encoding="utf-8") as f:
        for i in range(len(traj)):
            f.write(
                f"{traj.timestamps[i]:.6f} {t[i, 0]:.9f} {t[i, 1]:.9f} {t[i, 2]:.9f} "
                f"{q[i, 0]:.9f} {q[i, 1]:.9f} {q[i, 2]:.9f} {q[i, 3]:.9f}\n"
            )


def associate(
    t_est: np.ndarray, t_gt: np.ndarray, max_diff: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Match two timestamp lists one-to-one, nearest first, within ``max_diff``.

    The rule of TUM's ``associate.py``: all candidate pairs with
    ``|t_est - t_gt| <= max_diff`` are taken greedily in order of increasing
    difference, each timestamp used at most once.

    Args:
        t_est: ``(N,)`` estimated timestamps.
        t_gt: ``(M,)`` ground-truth timestamps.
    Returns:
        ``(idx_est, idx_gt)``: int64 ``(K,)`` each, sorted by estimated time.
    """
    t_est = np.asarray(t_est, dtype=np.float64)
    t_gt = np.asarray(t_gt, dtype=np.float64)
    order = np.argsort(t_gt, kind="stable")
    sorted_gt = t_gt[order]
    cand_e, cand_g, cand_d = [], [], []
    # Only gt stamps inside [t - max_diff, t + max_diff] can pair with t.
    lo = np.searchsorted(sorted_gt, t_est - max_diff, side="left")
    hi = np.searchsorted(sorted_gt, t_est + max_diff, side="right")
    for i in range(len(t_est)):
        for j in range(lo[i], hi[i]):
            cand_e.append(i)
            cand_g.append(order[j])
            cand_d.append(abs(t_est[i] - sorted_gt[j]))
    used_e, used_g, pairs = set(), set(), []
    for k in np.argsort(np.array(cand_d), kind="stable"):
        e, g = cand_e[k], cand_g[k]
        if e not in used_e and g not in used_g:
            used_e.add(e)
            used_g.add(g)
            pairs.append((e, g))
    pairs.sort()
    if not pairs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    idx = np.array(pairs, dtype=np.int64)
    return idx[:, 0], idx[:, 1]


# --------------------------------------------------------------------------- #
# Trajectory metrics
# --------------------------------------------------------------------------- #

def umeyama(
    src: np.ndarray, dst: np.ndarray, with_scale: bool = True
) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ≈ s · R · src + t`` (Umeyama 1991).

    Args:
        src: ``(N, 3)`` points to move (estimated camera centres).
        dst: ``(N, 3)`` target points (ground truth).
        with_scale: fit ``s`` (Sim(3)); otherwise ``s = 1`` (SE(3)).
    Returns:
        ``(s, R (3, 3), t (3,))``.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama: expected two (N, 3) arrays, got {src.shape} and {dst.shape}")
    n = len(src)
    if n < 3:
        raise ValueError(f"umeyama: need at least 3 corresponding points, got {n}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = (xs ** 2).sum() / n
    cov = xd.T @ xs / n
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    r = u @ sign @ vt
    if with_scale:
        if var_s <= 0:
            raise ValueError("umeyama: the estimated positions are all identical; cannot fit a scale")
        s = float(np.trace(np.diag(d) @ sign) / var_s)
    else:
        s = 1.0
    t = mu_d - s * r @ mu_s
    return s, r, t


def apply_sim3(poses: np.ndarray, s: float, r: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Left-multiply camera-to-world ``poses (N, 4, 4)`` by the similarity ``(s, R, t)``.

    Camera centres map to ``s R c + t``, orientations to ``R R_i`` (the scale
    acts on translation only, so rotations stay orthonormal), as evo's
    ``align(correct_scale=True)`` does.
    """
    out = np.array(poses, dtype=np.float64, copy=True)
    out[:, :3, :3] = r @ out[:, :3, :3]
    out[:, :3, 3] = s * out[:, :3, 3] @ r.T + t
    return out


def _rotation_angle_deg(r: np.ndarray) -> np.ndarray:
    """Geodesic angle of rotation matrices ``(..., 3, 3)`` in degrees."""
    cos = (np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _inv_se3(p: np.ndarray) -> np.ndarray:
    out = np.tile(np.eye(4), p.shape[:-2] + (1, 1))
    rt = np.swapaxes(p[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ p[..., :3, 3, None])[..., 0]
    return out


def ate(est: np.ndarray, gt: np.ndarray) -> float:
    """Absolute trajectory error: RMSE of camera-centre distances.

    Args:
        est, gt: ``(N, 4, 4)`` camera-to-world poses, already associated and aligned.
    """
    d = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    return float(np.sqrt(np.mean(d ** 2)))


def rpe(est: np.ndarray, gt: np.ndarray, delta: int = 1) -> tuple[float, float]:
    """Relative pose error between frames ``i`` and ``i + delta``: ``(trans RMSE, rot RMSE in degrees)``.

    Error of pair ``i`` is ``E_i = (G_i^-1 G_{i+δ})^-1 (P_i^-1 P_{i+δ})`` (evo's
    ``rpe`` with ``all_pairs=True``); translation is ``|t(E_i)|``, rotation is
    the angle of ``R(E_i)``.

    Args:
        est, gt: ``(N, 4, 4)`` camera-to-world poses, associated and aligned.
    """
    if len(est) <= delta:
        raise ValueError(f"rpe: need more than delta={delta} poses, got {len(est)}")
    rel_est = _inv_se3(est[:-delta]) @ est[delta:]
    rel_gt = _inv_se3(gt[:-delta]) @ gt[delta:]
    err = _inv_se3(rel_gt) @ rel_est
    trans = np.linalg.norm(err[:, :3, 3], axis=1)
    rot = _rotation_angle_deg(err[:, :3, :3])
    return float(np.sqrt(np.mean(trans ** 2))), float(np.sqrt(np.mean(rot ** 2)))


def trajectory_metrics(
    est: Trajectory,
    gt: Trajectory,
    align: str = "sim3",
    match: str = "timestamp",
    max_diff: float = 0.01,
    delta: int = 1,
) -> dict:
    """ATE and RPE of an estimated trajectory against ground truth.

    Args:
        est, gt: trajectories (camera-to-world).
        align: ``"sim3"`` (Umeyama with scale, the CUT3R / TTT3R protocol),
            ``"se3"`` (no scale) or ``"none"``.
        match: ``"timestamp"`` (one-to-one nearest within ``max_diff`` seconds)
            or ``"order"`` (row ``i`` with row ``i``; lengths must agree).
        delta: RPE frame distance.
    Returns:
        dict with ``ate``, ``rpe_trans``, ``rpe_rot`` (degrees), ``scale`` (of
        the alignment), ``pairs`` (matched poses) and ``gt_length`` (path
        length of the matched ground truth, for context).
    """
    if match == "timestamp":
        ie, ig = associate(est.timestamps, gt.timestamps, max_diff)
    elif match == "order":
        if len(est) != len(gt):
            raise ValueError(
                f"match='order' needs trajectories of equal length, got {len(est)} and {len(gt)}"
            )
        ie = ig = np.arange(len(est))
    else:
        raise ValueError(f"match must be 'timestamp' or 'order', got {match!r}")
    if len(ie) < 3:
        raise ValueError(
            f"only {len(ie)} poses matched between the trajectories (need >= 3); "
            f"timestamps differ by more than max_diff={max_diff}? "
            "Try a larger --max-diff, or --match order for per-frame files."
        )
    pe, pg = est.poses[ie], gt.poses[ig]
    if align in ("sim3", "se3"):
        s, r, t = umeyama(pe[:, :3, 3], pg[:, :3, 3], with_scale=(align == "sim3"))
        pe = apply_sim3(pe, s, r, t)
    elif align == "none":
        s = 1.0
    else:
        raise ValueError(f"align must be 'sim3', 'se3' or 'none', got {align!r}")
    rpe_t, rpe_r = rpe(pe, pg, delta)
    gt_len = float(np.linalg.norm(np.diff(pg[:, :3, 3], axis=0), axis=1).sum())
    return {
        "ate": ate(pe, pg),
        "rpe_trans": rpe_t,
        "rpe_rot": rpe_r,
        "scale": float(s),
        "pairs": int(len(ie)),
        "gt_length": gt_len,
    }


# --------------------------------------------------------------------------- #
# Depth metrics
# --------------------------------------------------------------------------- #

def align_depth(pred: np.ndarray, gt: np.ndarray, mode: str) -> tuple[float, float]:
    """One scale (and shift) mapping predicted to ground-truth depth over a whole sequence.

    Args:
        pred, gt: ``(P,)`` valid pixels of every frame of the sequence, concatenated.
        mode: ``"median"``: ``s = median(gt) / median(pred)``, shift 0;
            ``"scale_shift"``: least squares ``min |s·pred + b - gt|²``;
            ``"none"``: ``(1, 0)``.
    Returns:
        ``(scale, shift)``.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if mode == "none":
        return 1.0, 0.0
    if mode == "median":
        med = np.median(pred)
        if med == 0:
            raise ValueError("median of the predicted depth is 0; cannot fit a scale")
        return float(np.median(gt) / med), 0.0
    if mode == "scale_shift":
        a = np.stack([pred, np.ones_like(pred)], axis=1)
        (s, b), *_ = np.linalg.lstsq(a, gt, rcond=None)
        return float(s), float(b)
    raise ValueError(f"mode must be 'median', 'scale_shift' or 'none', got {mode!r}")


def _resize_to(pred: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of one depth map ``(h, w)`` to ``shape`` (the GT's)."""
    if pred.shape == tuple(shape):
        return pred
    import torch

    t = torch.from_numpy(np.ascontiguousarray(pred, dtype=np.float32))[None, None]
    t = torch.nn.functional.interpolate(t, size=tuple(shape), mode="bilinear", align_corners=False)
    return t[0, 0].numpy().astype(np.float64)


def depth_metrics(
    preds,
    gts,
    max_depth: float | None = None,
    min_depth: float = 1e-5,
) -> dict:
    """Video-depth Abs Rel and δ<1.25 of a sequence, with per-sequence alignment.

    One scale (median ratio) and, separately, one scale & shift (least
    squares) are fitted over all valid pixels of all frames together, then
    ``AbsRel = mean(|d - g| / g)`` and ``δ<1.25 = mean(max(d/g, g/d) < 1.25)``
    are computed over the same pixels. A pixel is valid where
    ``min_depth < gt`` (and ``gt < max_depth`` when given) and both are
    finite; predictions are resized to the GT's size (bilinear) when they
    differ and clipped to ``[min_depth, max_depth]`` after alignment.

    Args:
        preds: sequence of ``(h, w)`` predicted depth maps (or a ``(T, h, w)`` array).
        gts: sequence of ``(H, W)`` ground-truth depth maps, same length.
    Returns:
        dict with ``abs_rel``, ``delta_1.25`` (median scale), ``abs_rel_ss``,
        ``delta_1.25_ss`` (scale & shift), ``scale``, ``scale_ss``, ``shift_ss``,
        ``frames``, ``pixels``.
    """
    if len(preds) != len(gts):
        raise ValueError(f"{len(preds)} predicted depth maps but {len(gts)} ground-truth maps")
    if len(preds) == 0:
        raise ValueError("no depth maps to evaluate")
    pv, gv = [], []
    for i, (p, g) in enumerate(zip(preds, gts)):
        p = np.asarray(p, dtype=np.float64).squeeze()
        g = np.asarray(g, dtype=np.float64).squeeze()
        if p.ndim != 2 or g.ndim != 2:
            raise ValueError(f"frame {i}: depth maps must be 2-D, got {p.shape} and {g.shape}")
        p = _resize_to(p, g.shape)
        valid = np.isfinite(g) & np.isfinite(p) & (g > min_depth)
        if max_depth is not None:
            valid &= g < max_depth
        pv.append(p[valid])
        gv.append(g[valid])
    pred = np.concatenate(pv)
    gt = np.concatenate(gv)
    if pred.size == 0:
        raise ValueError("no valid ground-truth pixels (need GT > 0)")
    hi = np.inf if max_depth is None else max_depth

    def scores(d: np.ndarray) -> tuple[float, float]:
        d = np.clip(d, min_depth, hi)
        abs_rel = float(np.mean(np.abs(d - gt) / gt))
        delta = float(np.mean(np.maximum(d / gt, gt / d) < 1.25))
        return abs_rel, delta

    s, _ = align_depth(pred, gt, "median")
    s2, b2 = align_depth(pred, gt, "scale_shift")
    abs_rel, d1 = scores(s * pred)
    abs_rel_ss, d1_ss = scores(s2 * pred + b2)
    return {
        "abs_rel": abs_rel,
        "delta_1.25": d1,
        "abs_rel_ss": abs_rel_ss,
        "delta_1.25_ss": d1_ss,
        "scale": s,
        "scale_ss": s2,
        "shift_ss": b2,
        "frames": len(preds),
        "pixels": int(pred.size),
    }


# --------------------------------------------------------------------------- #
# Point-cloud metrics
# --------------------------------------------------------------------------- #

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
