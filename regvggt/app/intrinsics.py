"""Calibrated pinhole intrinsics (``reconstruct --intrinsics``): parsing, scaling to the model input, unprojection.

Pixel coordinates follow OpenCV: pixel ``(u, v)`` (column, row) has its
centre at ``(u, v)``, so the top-left pixel's centre is ``(0, 0)``.
Intrinsics are given in the pixels of the original input image and are
carried through the same resize and centre crop as the frames
(:class:`regvggt.app.inputs.Preprocessor`, the official "crop" rule).
"""

from __future__ import annotations

import os
import re

import numpy as np

__all__ = ["parse_intrinsics", "preprocess_transform", "scale_intrinsics", "to_original", "unproject_depth",
           "as_vector"]

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def _matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _numbers(text: str, where: str) -> list[float]:
    """Every number of ``text``, separated by commas and/or whitespace; ``#`` starts a comment."""
    body = "\n".join(line.split("#", 1)[0] for line in text.splitlines())
    tokens = [t for t in re.split(r"[\s,;\[\]]+", body) if t]
    bad = [t for t in tokens if not re.fullmatch(_NUMBER, t)]
    if bad:
        raise ValueError(f"{where}: not a number: {bad[0]!r}")
    return [float(t) for t in tokens]


def parse_intrinsics(value: str) -> np.ndarray:
    """``fx,fy,cx,cy``, or a file holding those 4 numbers or a 3x3 matrix -> ``K (3, 3)`` float64.

    Raises ``ValueError`` naming the value or file: wrong count of numbers,
    non-positive focal length, non-finite values, skew, or a last row other
    than ``0 0 1``.
    """
    value = str(value).strip()
    if os.path.isfile(value):
        try:
            with open(value, encoding="utf-8") as f:
                text = f.read()
        except (OSError, UnicodeDecodeError) as e:
            raise ValueError(f"cannot read intrinsics file {value}: {e}") from None
        where = f"intrinsics file {value}"
    elif re.fullmatch(rf"\s*{_NUMBER}(\s*,\s*{_NUMBER}){{3}}\s*", value):
        text, where = value, f"intrinsics {value!r}"
    else:
        raise ValueError(f"{value!r} is neither 'fx,fy,cx,cy' (4 numbers) nor an existing file")
    nums = _numbers(text, where)
    if len(nums) == 4:
        k = _matrix(*nums)
    elif len(nums) == 9:
        k = np.array(nums).reshape(3, 3)
        if not np.allclose(k[2], [0, 0, 1]) or k[1, 0] != 0:
            raise ValueError(f"{where}: a 3x3 matrix must be [[fx 0 cx] [0 fy cy] [0 0 1]], got {k.tolist()}")
        if k[0, 1] != 0:
            raise ValueError(f"{where}: a skewed matrix (K[0,1] = {k[0, 1]}) is not supported")
        k = _matrix(k[0, 0], k[1, 1], k[0, 2], k[1, 2])
    else:
        raise ValueError(f"{where}: expected 4 numbers (fx fy cx cy) or 9 (a 3x3 matrix), got {len(nums)}")
    if not np.isfinite(k).all():
        raise ValueError(f"{where}: values must be finite, got {as_vector(k).tolist()}")
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise ValueError(f"{where}: focal lengths must be positive, got fx={k[0, 0]}, fy={k[1, 1]}")
    return k


def preprocess_transform(width: int, height: int, target: int = 518, patch: int = 14) -> tuple[float, float, int, tuple[int, int]]:
    """How a ``width x height`` frame becomes the model input: ``(sx, sy, top, (W, H))``.

    The frame is resized to ``target x Hr`` with ``Hr`` its aspect-ratio
    height rounded to a multiple of ``patch`` (at least ``patch``): scales
    ``sx = target / width``, ``sy = Hr / height``. A taller result is centre
    cropped to ``target``, removing ``top`` rows. ``(W, H)`` is the final size.
    """
    if width < 1 or height < 1:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    rounded = round(height * (target / width) / patch) * patch
    resized_h = max(rounded, patch)
    out_h = max(patch, min(rounded, target))
    top = (resized_h - out_h) // 2 if resized_h > out_h else 0
    return target / width, resized_h / height, top, (target, out_h)


def scale_intrinsics(k: np.ndarray, width: int, height: int, target: int = 518, patch: int = 14) -> np.ndarray:
    """``K`` of a ``width x height`` input image -> ``K`` of its preprocessed frame (:func:`preprocess_transform`).

    A resize by ``s`` maps a pixel centre ``c`` to ``(c + 0.5) * s - 0.5``
    (pixel edges scale, centres sit half a pixel in); focal lengths scale by ``s``.
    """
    k = np.asarray(k, dtype=np.float64)
    if k.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got shape {k.shape}")
    sx, sy, top, _ = preprocess_transform(width, height, target, patch)
    return _matrix(k[0, 0] * sx, k[1, 1] * sy, (k[0, 2] + 0.5) * sx - 0.5, (k[1, 2] + 0.5) * sy - 0.5 - top)


def to_original(k: np.ndarray, sx: float, sy: float, top: int) -> np.ndarray:
    """``K`` of a preprocessed frame -> ``K`` of its original image, the inverse of :func:`scale_intrinsics`.

    The frame was resized by ``(sx, sy)`` and then lost its ``top`` rows
    (:func:`preprocess_transform`): a preprocessed pixel centre ``u'`` sits
    at ``(u' + 0.5) / sx - 0.5`` in the original (OpenCV pixels), ``v'`` at
    ``(v' + top + 0.5) / sy - 0.5``; focal lengths divide by the scale.
    """
    k = np.asarray(k, dtype=np.float64)
    return _matrix(k[0, 0] / sx, k[1, 1] / sy, (k[0, 2] + 0.5) / sx - 0.5, (k[1, 2] + top + 0.5) / sy - 0.5)


def unproject_depth(depth: np.ndarray, k: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
    """World points of a depth map: pixel ``(u, v)`` at z-depth ``d`` -> ``R^T (d K^-1 [u v 1] - t)``.

    Args:
        depth: ``(H, W)`` z-depth along the camera's optical axis.
        k: ``(3, 3)`` pinhole intrinsics (no skew) in pixels of ``depth``.
        extrinsic: ``(3, 4)`` world-to-camera ``[R | t]``.
    Returns:
        ``(H, W, 3)`` float32 world points.
    """
    depth = np.asarray(depth, dtype=np.float64)
    e = np.asarray(extrinsic, dtype=np.float64)
    if depth.ndim != 2 or e.shape != (3, 4):
        raise ValueError(f"expected depth (H, W) and extrinsic (3, 4), got {depth.shape} and {e.shape}")
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    cam = np.stack([(u - k[0, 2]) / k[0, 0] * depth, (v - k[1, 2]) / k[1, 1] * depth, depth], -1)
    r, t = e[:, :3], e[:, 3]
    return ((cam - t) @ r).astype(np.float32)  # row vectors: (x - t) R = (R^T (x - t))^T


def as_vector(k: np.ndarray) -> np.ndarray:
    """``K (3, 3)`` -> ``[fx, fy, cx, cy]``."""
    k = np.asarray(k, dtype=np.float64)
    return np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]])
