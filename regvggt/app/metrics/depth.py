"""Video depth: Abs Rel and δ<1.25 after one scale (median ratio), or one scale and shift
(least squares), per sequence."""

from __future__ import annotations

import numpy as np

__all__ = ["align_depth", "depth_metrics"]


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
