"""Video depth: Abs Rel and δ<1.25 after one scale (median ratio), or one scale and shift
(least squares), per sequence; and the CUT3R / TTT3R video-depth protocol (:func:`video_depth_metrics`:
an L1 scale, or an L1 scale and shift, per sequence)."""

from __future__ import annotations

import numpy as np

__all__ = [
    "align_depth", "depth_metrics", "l1_scale", "l1_scale_shift", "video_depth_metrics", "aligned_depth_scores",
    "resize_bicubic", "VIDEO_ALIGNMENTS",
]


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
    pred, gt = _valid_pixels(preds, gts, _resize_to, min_depth, max_depth, finite=True)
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
# The CUT3R / TTT3R video-depth protocol
# --------------------------------------------------------------------------- #

VIDEO_ALIGNMENTS = ("scale", "scale&shift", "metric")


def l1_scale(pred: np.ndarray, gt: np.ndarray, iterations: int = 10) -> float:
    """CUT3R's per-sequence scale (``align_with_scale``): iteratively reweighted least squares for
    ``min_s sum |s·pred - gt|`` (weights ``1 / |s·pred - gt|``), 10 steps from ``mean(gt) / mean(pred)``,
    clipped to at least 1e-3."""
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    s = np.mean(gt) / np.mean(pred)
    for _ in range(iterations):
        w = 1.0 / (np.abs(s * pred - gt) + 1e-8)
        s = np.sum(w * pred * gt) / np.sum(w * pred ** 2)
    return float(max(s, 1e-3))


def l1_scale_shift(pred: np.ndarray, gt: np.ndarray, lr: float = 1e-4, max_iters: int = 1000,
                   tol: float = 1e-6) -> tuple[float, float]:
    """CUT3R's per-sequence scale and shift (``align_with_lad2``): Adam on ``sum |s·pred + t - gt|`` from
    ``s = median(gt) / median(pred)`` (lower medians, as torch), ``t = 0``, ``lr`` 1e-4, at most 1000 steps,
    stopping when the loss changes by less than ``tol``."""
    import torch

    p = torch.as_tensor(np.asarray(pred, dtype=np.float64))
    g = torch.as_tensor(np.asarray(gt, dtype=np.float64))
    s = torch.tensor([(g.median() / p.median()).item()], dtype=torch.float64, requires_grad=True)
    t = torch.zeros(1, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([s, t], lr=lr)
    prev = None
    with torch.enable_grad():
        for _ in range(max_iters):
            opt.zero_grad()
            loss = torch.sum(torch.abs(s * p + t - g))
            loss.backward()
            opt.step()
            if prev is not None and abs(prev - loss.item()) < tol:
                break
            prev = loss.item()
    return float(s.detach()), float(t.detach())


def _valid_pixels(preds, gts, resize, min_depth: float, max_depth, finite: bool) -> tuple[np.ndarray, np.ndarray]:
    """Every frame's prediction resized to its GT -> (pred, gt) 1-D over the pixels with
    ``min_depth < gt (< max_depth)`` (and both finite when ``finite``), all frames together."""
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
        p = resize(p, g.shape)
        valid = g > min_depth
        if finite:
            valid &= np.isfinite(g) & np.isfinite(p)
        if max_depth is not None:
            valid &= g < max_depth
        pv.append(p[valid])
        gv.append(g[valid])
    return np.concatenate(pv), np.concatenate(gv)


def resize_bicubic(pred: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bicubic resize of one map to ``shape`` (OpenCV's INTER_CUBIC kernel, a = -0.75, as torch's)."""
    if pred.shape == tuple(shape):
        return np.asarray(pred, dtype=np.float64)
    import torch

    t = torch.from_numpy(np.ascontiguousarray(pred, dtype=np.float32))[None, None]
    t = torch.nn.functional.interpolate(t, size=tuple(shape), mode="bicubic", align_corners=False)
    return t[0, 0].numpy().astype(np.float64)


def video_depth_metrics(preds, gts, max_depth: float | None = 70.0,
                        alignments=("scale", "scale&shift")) -> dict:
    """Video depth of one sequence as CUT3R / TTT3R evaluate it (``eval/video_depth``).

    Predictions are resized to the GT's size (bicubic); valid pixels are
    ``0 < gt < max_depth``; one alignment is fitted over all valid pixels of
    the sequence: ``"scale"`` (:func:`l1_scale`), ``"scale&shift"``
    (:func:`l1_scale_shift`) or ``"metric"`` (none). Then
    ``AbsRel = mean(|d - g| / g)`` and ``δ<1.25 = mean(max(d/g, g/d) < 1.25)``
    (d clamped to >= 1e-5 for δ). Datasets average sequences weighted by ``pixels``.

    Args:
        preds: ``(h, w)`` predicted maps (or ``(T, h, w)``); gts: ``(H, W)`` GT maps in metres, same count.
    Returns:
        ``{"pixels": int, "frames": int, "<align>": {"abs_rel", "delta_1.25", "scale", "shift"}, ...}``.
    """
    pred, gt = _valid_pixels(preds, gts, resize_bicubic, 0.0, max_depth, finite=False)
    if pred.size == 0:
        raise ValueError("no valid ground-truth pixels (need 0 < GT < max_depth)")
    return {"pixels": int(pred.size), "frames": len(preds), **aligned_depth_scores(pred, gt, alignments)}


def aligned_depth_scores(pred: np.ndarray, gt: np.ndarray, alignments=("scale", "scale&shift")) -> dict:
    """Abs Rel and δ<1.25 of valid pixels ``pred``, ``gt`` (P,) after each alignment of :data:`VIDEO_ALIGNMENTS`
    fitted over all of them -> ``{align: {"abs_rel", "delta_1.25", "scale", "shift"}}``."""
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    bad = [a for a in alignments if a not in VIDEO_ALIGNMENTS]
    if bad:
        raise ValueError(f"alignments {bad} unknown; choose from {VIDEO_ALIGNMENTS}")
    out: dict = {}
    for align in alignments:
        s, b = 1.0, 0.0
        if align == "scale":
            s = l1_scale(pred, gt)
        elif align == "scale&shift":
            s, b = l1_scale_shift(pred, gt)
        d = s * pred + b
        abs_rel = float(np.mean(np.abs(d - gt) / gt))
        d = np.maximum(d, 1e-5)
        delta = float(np.mean(np.maximum(d / gt, gt / d) < 1.25))
        out[align] = {"abs_rel": abs_rel, "delta_1.25": delta, "scale": s, "shift": b}
    return out
