"""``view/NNNNNN.npz``: what ``regvggt view`` shows of each frame, small and written as the frame finishes.

One compressed ``.npz`` per frame with

* ``xyz (n, 3)`` float32, ``rgb (n, 3)`` uint8, ``conf (n,)`` float32: a
  random subset of the frame's finite world points outside the background masks (at most
  :data:`VIEW_POINTS_PER_FRAME`, *before* any confidence filter, so the
  viewer's threshold slider can show the low-confidence ones too);
* ``extrinsic (3, 4)`` world-to-camera, ``intrinsic (3, 3)`` in pixels of the
  preprocessed frame of ``size = (W, H)``;
* ``thumbnail_jpeg``: the frame at most :data:`THUMBNAIL_WIDTH` wide, JPEG bytes as a uint8 array
  (:func:`load_view_data` decodes it to ``thumbnail (h, w, 3)`` uint8);
* ``index``, ``timestamp``, ``name``.
"""

from __future__ import annotations

import io
import os

import numpy as np

from ..errors import InputError, require_pil

VIEW_POINTS_PER_FRAME = 4096
THUMBNAIL_WIDTH = 160
VIEW_DIR = "view"


def thumbnail(image: np.ndarray, width: int = THUMBNAIL_WIDTH) -> np.ndarray:
    """``(H, W, 3)`` uint8 -> at most ``width`` pixels wide, same aspect (Pillow's box filter)."""
    h, w = image.shape[:2]
    if w <= width:
        return np.ascontiguousarray(image)
    Image = require_pil()
    size = (width, max(1, round(h * width / w)))
    return np.asarray(Image.fromarray(np.ascontiguousarray(image)).resize(size, Image.Resampling.BOX))


def view_record(frame, points_per_frame: int = VIEW_POINTS_PER_FRAME) -> dict:
    """What the viewer keeps of ``frame`` (an :class:`~regvggt.app.export.ExportFrame`): the arrays listed above."""
    p = np.asarray(frame.world_points, dtype=np.float32).reshape(-1, 3)
    c = np.asarray(frame.conf, dtype=np.float32).reshape(-1)
    rgb = np.asarray(frame.image).reshape(-1, 3)
    ok = np.isfinite(p).all(1) & np.isfinite(c)
    if frame.keep is not None:  # the background masks apply here too; the confidence filter does not
        ok &= np.asarray(frame.keep, bool).reshape(-1)
    idx = np.flatnonzero(ok)
    if len(idx) > points_per_frame:
        idx = np.sort(np.random.default_rng(frame.index).choice(idx, points_per_frame, replace=False))
    return {"xyz": p[idx], "rgb": rgb[idx], "conf": c[idx],
            "extrinsic": np.asarray(frame.extrinsic, np.float32), "intrinsic": np.asarray(frame.intrinsic, np.float32),
            "size": tuple(frame.size), "thumbnail": thumbnail(frame.image), "index": int(frame.index),
            "timestamp": float(frame.timestamp), "name": str(frame.name)}


class ViewDataWriter:
    """``out/view/NNNNNN.npz`` per :meth:`add` (each file written whole, then renamed into place)."""

    def __init__(self, out: str, points_per_frame: int = VIEW_POINTS_PER_FRAME):
        self.dir = os.path.join(out, VIEW_DIR)
        self.points_per_frame = points_per_frame
        os.makedirs(self.dir, exist_ok=True)

    def add(self, frame) -> None:
        """Frame ``frame`` (an :class:`~regvggt.app.export.ExportFrame`)."""
        d = view_record(frame, self.points_per_frame)
        Image = require_pil()
        buf = io.BytesIO()
        Image.fromarray(d.pop("thumbnail")).save(buf, format="JPEG", quality=85)
        path = os.path.join(self.dir, f"{frame.index:06d}.npz")
        tmp = path[:-4] + ".tmp.npz"
        np.savez_compressed(tmp, **(d | {"size": np.array(d["size"], np.int32), "index": np.int64(d["index"]),
                                         "timestamp": np.float64(d["timestamp"]), "name": np.str_(d["name"]),
                                         "thumbnail_jpeg": np.frombuffer(buf.getvalue(), np.uint8)}))
        os.replace(tmp, path)

    def close(self) -> None:
        pass


def load_view_data(out: str) -> list[dict]:
    """Every ``out/view/*.npz`` in frame order, as dicts of the arrays above (``index`` etc. as Python scalars).

    Raises :class:`InputError` when ``out`` has no ``view/`` frames.
    """
    folder = os.path.join(out, VIEW_DIR)
    if not os.path.isdir(out):
        raise InputError(f"not a folder: {out} (give the --out folder of 'regvggt reconstruct')")
    names = sorted(n for n in os.listdir(folder) if n.endswith(".npz") and ".tmp" not in n) \
        if os.path.isdir(folder) else []
    if not names:
        raise InputError(f"{out} has no {VIEW_DIR}/NNNNNN.npz frames; is it the --out folder of a "
                         "'regvggt reconstruct' run that finished at least one frame?")
    frames = []
    for n in names:
        try:
            with np.load(os.path.join(folder, n)) as z:
                d = {k: z[k] for k in z.files}
        except Exception as e:  # a damaged file: numpy and zipfile raise many types
            raise InputError(f"cannot read {os.path.join(folder, n)}: {type(e).__name__}: {e}") from None
        for k in ("index", "timestamp", "name"):
            d[k] = d[k].item()
        d["size"] = tuple(int(v) for v in d["size"])
        if "thumbnail_jpeg" in d:
            with require_pil().open(io.BytesIO(d.pop("thumbnail_jpeg").tobytes())) as im:
                d["thumbnail"] = np.asarray(im.convert("RGB"))
        frames.append(d)
    return frames
