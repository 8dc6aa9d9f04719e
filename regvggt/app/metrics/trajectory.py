"""Camera trajectories: TUM files, timestamp association, Sim(3) alignment, ATE and RPE.

ATE RMSE and RPE (translation, rotation in degrees) between frames ``delta``
apart after one Sim(3) Umeyama alignment of the estimated camera centres to
the ground truth, as in the CUT3R / TTT3R protocol (evo ``ape``/``rpe`` with
``align=True, correct_scale=True, delta=1 frame``). RPE pairs follow evo:
``(0, δ), (δ, 2δ), ...`` by default, every ``(i, i + δ)`` with ``all_pairs``
(the two agree for ``δ = 1``). Only numpy is needed.

Poses are camera-to-world ``(N, 4, 4)`` float64 arrays unless said otherwise.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

__all__ = [
    "TUM_COLUMNS",
    "Trajectory",
    "read_tum",
    "write_tum",
    "format_tum_line",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "poses_from_tum",
    "associate",
    "umeyama",
    "apply_sim3",
    "ate",
    "rpe",
    "rpe_pairs",
    "trajectory_metrics",
]

TUM_COLUMNS = "timestamp tx ty tz qx qy qz qw"  # one pose per line; quaternion in XYZW order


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
    """Read a TUM trajectory file (:data:`TUM_COLUMNS` per line).

    Lines starting with ``#`` and blank lines are skipped; commas are accepted
    as separators too. Raises ``ValueError`` naming the file (and the line) on
    a file that is not text, a malformed row, a value that is not finite, a
    zero quaternion, or a file without poses.
    """
    rows = []
    try:
        with open(path, "r", encoding="utf-8") as f:
            lines = f.readlines()
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not a text file (byte {e.start} is not UTF-8); expected '{TUM_COLUMNS}' "
                         "per line") from None
    for lineno, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise ValueError(f"{path}:{lineno}: expected 8 values '{TUM_COLUMNS}', got {len(parts)}")
        try:
            row = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"{path}:{lineno}: not a number in {line!r}") from None
        if not all(math.isfinite(v) for v in row):
            raise ValueError(f"{path}:{lineno}: a value is not finite in {line!r}")
        if not any(row[4:8]):
            raise ValueError(f"{path}:{lineno}: zero quaternion (qx qy qz qw all 0) in {line!r}")
        rows.append(row)
    if not rows:
        raise ValueError(f"{path}: no poses in file (expected '{TUM_COLUMNS}' per line)")
    return poses_from_tum(np.array(rows))


def format_tum_line(timestamp: float, c2w: np.ndarray) -> str:
    """One line of a TUM file, ``timestamp tx ty tz qx qy qz qw``, for a camera-to-world ``(4, 4)`` pose.

    The only place the format is written: :func:`write_tum` and the
    streaming ``TumWriter`` of ``regvggt reconstruct`` both use it.
    """
    q = rotmat_to_quat(c2w[:3, :3])
    t = c2w[:3, 3]
    return (
        f"{timestamp:.6f} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} "
        f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n"
    )


def write_tum(path: str | os.PathLike, traj: Trajectory) -> None:
    """Write a :class:`Trajectory` as a TUM file."""
    with open(path, "w", encoding="utf-8") as f:
        for i in range(len(traj)):
            f.write(format_tum_line(traj.timestamps[i], traj.poses[i]))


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


def rpe_pairs(n: int, delta: int = 1, all_pairs: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(i, j)`` of the RPE over ``n`` poses, as evo's ``filter_pairs_by_index``.

    Default: consecutive poses of ``0, δ, 2δ, ...``, i.e. ``(0, δ), (δ, 2δ), ...``;
    ``all_pairs``: every ``(i, i + δ)``.
    Returns ``(i, j)``, int64 ``(K,)`` each.
    """
    if isinstance(delta, bool) or not isinstance(delta, (int, np.integer)) or delta < 1:
        raise ValueError(f"rpe: delta must be a positive int, got {delta!r}")
    if all_pairs:
        i = np.arange(max(n - delta, 0))
        return i, i + delta
    ids = np.arange(0, n, delta)
    return ids[:-1], ids[1:]


def rpe(est: np.ndarray, gt: np.ndarray, delta: int = 1, all_pairs: bool = False) -> tuple[float, float]:
    """Relative pose error over the pairs of :func:`rpe_pairs`: ``(trans RMSE, rot RMSE in degrees)``.

    Error of pair ``(i, j)`` is ``E = (G_i^-1 G_j)^-1 (P_i^-1 P_j)`` (evo's
    ``rpe``, default pairs or ``all_pairs``); translation is ``|t(E)|``,
    rotation is the angle of ``R(E)``.

    Args:
        est, gt: ``(N, 4, 4)`` camera-to-world poses, associated and aligned.
    """
    if len(est) <= delta:
        raise ValueError(f"rpe: need more than delta={delta} poses, got {len(est)}")
    i, j = rpe_pairs(len(est), delta, all_pairs)
    rel_est = _inv_se3(est[i]) @ est[j]
    rel_gt = _inv_se3(gt[i]) @ gt[j]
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
    all_pairs: bool = False,
) -> dict:
    """ATE and RPE of an estimated trajectory against ground truth.

    Args:
        est, gt: trajectories (camera-to-world).
        align: ``"sim3"`` (Umeyama with scale, the CUT3R / TTT3R protocol),
            ``"se3"`` (no scale) or ``"none"``.
        match: ``"timestamp"`` (one-to-one nearest within ``max_diff`` seconds)
            or ``"order"`` (row ``i`` with row ``i``; lengths must agree).
        delta: RPE frame distance.
        all_pairs: RPE over every pair ``(i, i + delta)`` instead of evo's
            default ``(0, δ), (δ, 2δ), ...`` (see :func:`rpe_pairs`).
    Returns:
        dict with ``ate``, ``rpe_trans``, ``rpe_rot`` (degrees), ``scale`` (of
        the alignment), ``pairs`` (matched poses), ``rpe_pairs`` (pose pairs
        of the RPE) and ``gt_length`` (path length of the matched ground
        truth, for context).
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
    if align not in ("sim3", "se3", "none"):
        raise ValueError(f"align must be 'sim3', 'se3' or 'none', got {align!r}")
    _check_matched(len(ie), len(est), len(gt), align, match, max_diff, delta)
    pe, pg = est.poses[ie], gt.poses[ig]
    if align in ("sim3", "se3"):
        s, r, t = umeyama(pe[:, :3, 3], pg[:, :3, 3], with_scale=(align == "sim3"))
        pe = apply_sim3(pe, s, r, t)
    else:
        s = 1.0
    rpe_t, rpe_r = rpe(pe, pg, delta, all_pairs)
    gt_len = float(np.linalg.norm(np.diff(pg[:, :3, 3], axis=0), axis=1).sum())
    return {
        "ate": ate(pe, pg),
        "rpe_trans": rpe_t,
        "rpe_rot": rpe_r,
        "scale": float(s),
        "pairs": int(len(ie)),
        "rpe_pairs": int(len(rpe_pairs(len(ie), delta, all_pairs)[0])),
        "gt_length": gt_len,
    }


def _check_matched(matched: int, n_est: int, n_gt: int, align: str, match: str, max_diff: float, delta: int) -> None:
    """Enough matched poses for the alignment (Umeyama: 3 points fix a rotation) and for one RPE pair."""
    need_align = 3 if align in ("sim3", "se3") else 1
    need = max(need_align, delta + 1)
    if matched >= need:
        return
    shorter = min(n_est, n_gt)
    if match == "timestamp" and matched < min(shorter, need):
        raise ValueError(
            f"only {matched} of {shorter} poses matched by timestamp (need {need}): the timestamps differ by "
            f"more than max_diff={max_diff} s; try a larger --max-diff, or --match order for per-frame files"
        )
    why = []
    if matched < need_align:
        why.append(f"{align} alignment needs at least 3 poses (fewer points do not fix a rotation)")
    if matched <= delta:
        why.append(f"RPE with delta={delta} needs at least {delta + 1}")
    raise ValueError(f"{matched} matched poses (est {n_est}, gt {n_gt}): " + " and ".join(why))
