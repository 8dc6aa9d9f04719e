"""The model inputs each reference harness feeds, per task, and the ground truth on the same grid.

* ``pose`` (TUM, ScanNet): VGGT's ``load_and_preprocess_images`` ("crop" mode), as the
  pose harnesses of the VGGT family call it (:class:`regvggt.app.inputs.Preprocessor`).
* ``depth`` (Bonn): DUSt3R's ``load_images_for_eval(crop=False)`` as the VGGT-family
  video-depth harnesses call it: the long side resized to the target (LANCZOS when
  shrinking, BICUBIC otherwise), then each side floored to a multiple of the patch
  by a second LANCZOS resize (640x480 -> 518x388 -> 518x378).
* ``recon`` (7-Scenes, NRGBD): the multi-view reconstruction loader (``_crop_resize_if_necessary``):
  a crop centred on the principal point, a uniform rescale so that both sides cover the
  resolution (LANCZOS; depth by OpenCV's nearest), then a centre crop; the intrinsics follow
  each step (640x480 at 518x392 -> 522x392, columns 2..519 kept).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PREPROCESSING", "dust3r_eval_sizes", "dust3r_eval_resize", "CropRescale", "crop_rescale", "nearest_cv2", "recon_grid"]


# what the rows record (a setting): the model inputs (and GT grids) of each task
PREPROCESSING = "reference: pose vggt-crop, depth dust3r-eval, recon crop-rescale"


def _pil():
    from ..errors import require_pil

    return require_pil()


def dust3r_eval_sizes(width: int, height: int, long_side: int, patch: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """``((W1, H1), (W2, H2))``: the size after the long-side resize, and the final (multiple of ``patch``) size."""
    s = max(width, height)
    w1, h1 = (int(round(x * long_side / s)) for x in (width, height))  # Python's round: half to even
    even = patch - patch % 2  # the reference halves the size: its sides are multiples of an even patch
    w2, h2 = ((2 * (x // 2)) // even * even for x in (w1, h1))
    return (w1, h1), (max(w2, even), max(h2, even))


def dust3r_eval_resize(rgb: np.ndarray, long_side: int, patch: int) -> np.ndarray:
    """``(H, W, 3) uint8`` -> the ``load_images_for_eval(crop=False)`` image, uint8."""
    Image = _pil()
    h, w = rgb.shape[:2]
    (w1, h1), (w2, h2) = dust3r_eval_sizes(w, h, long_side, patch)
    im = Image.fromarray(rgb)
    im = im.resize((w1, h1), Image.Resampling.LANCZOS if max(w, h) > long_side else Image.Resampling.BICUBIC)
    return np.asarray(im.resize((w2, h2), Image.Resampling.LANCZOS))


def nearest_cv2(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """OpenCV's ``INTER_NEAREST`` resize of ``(H, W, ...)`` to ``shape``: source index ``floor(x * src / dst)``."""
    h, w = a.shape[:2]
    rows = np.minimum(np.floor(np.arange(shape[0]) * (1.0 / (shape[0] / h))).astype(np.int64), h - 1)
    cols = np.minimum(np.floor(np.arange(shape[1]) * (1.0 / (shape[1] / w))).astype(np.int64), w - 1)
    return a[rows][:, cols]


def _crop_K(K: np.ndarray, in_size, out_size, scale: float = 1.0) -> np.ndarray:
    """Intrinsics after scaling by ``scale`` and cropping the margin evenly (pixel-corner convention)."""
    margins = np.asarray(in_size, dtype=np.float64) * scale - np.asarray(out_size, dtype=np.float64)
    K = K.astype(np.float64).copy()
    K[:2, 2] += 0.5
    K[:2, :] *= scale
    K[:2, 2] -= 0.5 * margins
    K[:2, 2] -= 0.5
    return K


@dataclass(frozen=True)
class CropRescale:
    """One frame's crop / rescale / crop: boxes ``(l, t, r, b)``, the rescaled size ``(W, H)``, the final K."""

    box1: tuple[int, int, int, int]
    size: tuple[int, int]
    box2: tuple[int, int, int, int]
    K: np.ndarray

    def image(self, rgb: np.ndarray) -> np.ndarray:
        """``(H, W, 3) uint8`` -> the model's input, uint8."""
        Image = _pil()
        l, t, r, b = self.box1
        im = Image.fromarray(np.ascontiguousarray(rgb[t:b, l:r]))
        shrink = self.size[0] < r - l or self.size[1] < b - t
        im = im.resize(self.size, Image.Resampling.LANCZOS if shrink else Image.Resampling.BICUBIC)
        l, t, r, b = self.box2
        return np.asarray(im)[t:b, l:r]

    def depth(self, d: np.ndarray) -> np.ndarray:
        """A depth map on the model's grid (nearest, so no depth is invented at an edge)."""
        l, t, r, b = self.box1
        d = nearest_cv2(d[t:b, l:r], (self.size[1], self.size[0]))
        l, t, r, b = self.box2
        return d[t:b, l:r]


def crop_rescale(width: int, height: int, K: np.ndarray, resolution: tuple[int, int]) -> CropRescale:
    """The reference's crop / rescale / crop of a ``width x height`` frame with intrinsics ``K`` to
    ``resolution = (W, H)`` (landscape; a portrait frame gets it transposed). ValueError when the principal
    point is within a fifth of the frame of a border (the reference asserts it)."""
    cx, cy = (int(v) for v in np.round(np.asarray(K, dtype=np.float64)[:2, 2]))
    mx, my = min(cx, width - cx), min(cy, height - cy)
    if not (mx > width / 5 and my > height / 5):
        raise ValueError(f"principal point ({cx}, {cy}) too close to the border of a {width}x{height} frame")
    box1 = (cx - mx, cy - my, cx + mx, cy + my)
    K1 = np.asarray(K, dtype=np.float64).copy()
    K1[:2, 2] -= box1[:2]
    w, h = 2 * mx, 2 * my
    res = tuple(resolution)
    if h > 1.1 * w:
        res = res[::-1]
    scale = max(res[0] / w, res[1] / h) + 1e-8
    size = (int(np.floor(w * scale)), int(np.floor(h * scale)))
    K2 = _crop_K(K1, (w, h), size, scale)
    l, t = (int(v) for v in np.round(0.5 * (np.asarray(size) - np.asarray(res))))  # half to even, as np.round
    K2[:2, 2] -= (l, t)
    return CropRescale(box1, size, (l, t, l + res[0], t + res[1]), K2)


def recon_grid(seq, target: int, patch: int) -> CropRescale:
    """The crop / rescale of a 3D-reconstruction sequence: its first depth map's size, its intrinsics, and
    the resolution VGGT's preprocessing gives that frame held landscape (640x480 at 518 -> 518x392)."""
    from ..inputs import preprocessed_size

    h, w = seq.depth(0).shape
    return crop_rescale(w, h, seq.intrinsics, preprocessed_size(max(w, h), min(w, h), target, patch))
