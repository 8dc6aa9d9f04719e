"""The per-frame files of ``regvggt reconstruct`` (and the readers the tests and ``eval`` use).

Writers flush after every frame so that whatever was written before a crash
or Ctrl-C is a valid file:

* :class:`TumWriter`         ``poses_tum.txt``   ``timestamp tx ty tz qx qy qz qw`` (camera-to-world)
* :class:`IntrinsicsWriter`  ``intrinsics.txt``  ``frame timestamp width height fx fy cx cy``
* :func:`save_depth`         ``depth/NNNNNN.npy`` (float32) + ``depth/NNNNNN.png`` (turbo colormap)
* :class:`CsvWriter`         ``memory.csv``
* :func:`write_json_atomic`  ``run.json``

Whole-file outputs (depth maps, ``run.json``) are written through
:func:`atomic_open`: a kill mid-write leaves the old file or none, never
half of one.

The point cloud is written by :mod:`regvggt.app.ply`, the plot by :mod:`regvggt.app.plots`.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import zipfile

import numpy as np

from .errors import InputError, require_pil, warn
from .inputs import natural_key
from .metrics.trajectory import TUM_COLUMNS, format_tum_line


def w2c_to_c2w(extrinsic: np.ndarray) -> np.ndarray:
    """``(3, 4)`` world-to-camera ``[R | t]`` -> ``(4, 4)`` camera-to-world."""
    e = np.asarray(extrinsic, dtype=np.float64)
    r, t = e[:3, :3], e[:3, 3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t
    return out


class TumWriter:
    """``poses_tum.txt``: one camera-to-world pose per line (:func:`format_tum_line`), flushed per frame."""

    HEADER = f"# {TUM_COLUMNS}  (camera-to-world, OpenCV camera axes)\n"

    def __init__(self, path: str):
        self.f = open(path, "w", encoding="utf-8")
        self.f.write(self.HEADER)
        self.f.flush()

    def write(self, timestamp: float, c2w: np.ndarray) -> None:
        self.f.write(format_tum_line(timestamp, c2w))
        self.f.flush()

    def close(self) -> None:
        self.f.close()


class IntrinsicsWriter:
    """``intrinsics.txt``: pinhole intrinsics of every frame, in pixels of the model input.

    A field of view under :attr:`MIN_FOV_DEG` (a focal length that is
    infinite or huge: a degenerate camera prediction) is warned about once;
    a value that is not finite is written as ``nan``, so that no reader
    mistakes it for a measurement.
    """

    HEADER = "# frame timestamp width height fx fy cx cy  (pixels of the preprocessed image)\n"
    MIN_FOV_DEG = 1.0

    def __init__(self, path: str):
        self.f = open(path, "w", encoding="utf-8")
        self.f.write(self.HEADER)
        self.f.flush()
        self.degenerate_warned = False

    def write(self, frame: int, timestamp: float, width: int, height: int, k: np.ndarray) -> None:
        vals = [float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])]
        self._check_fov(frame, width, height, vals[0], vals[1])
        nums = " ".join(f"{v:.6f}" if math.isfinite(v) else "nan" for v in vals)
        self.f.write(f"{frame} {timestamp:.6f} {width} {height} {nums}\n")
        self.f.flush()

    def _check_fov(self, frame: int, width: int, height: int, fx: float, fy: float) -> None:
        if self.degenerate_warned:
            return
        fovs = [_fov_deg(size, f) for size, f in ((width, fx), (height, fy))]
        if all(math.isfinite(a) and a >= self.MIN_FOV_DEG for a in fovs):
            return
        warn(f"frame {frame}: the predicted field of view is {fovs[0]:.3g} x {fovs[1]:.3g} degrees "
             f"(fx = {fx:.4g}, fy = {fy:.4g} px for {width}x{height}): a degenerate camera prediction; "
             "intrinsics.txt writes values that are not finite as nan (said once)")
        self.degenerate_warned = True

    def close(self) -> None:
        self.f.close()


def _fov_deg(size: int, focal: float) -> float:
    """Full field of view in degrees of ``size`` pixels at focal length ``focal`` (0 for an infinite focal, nan for none)."""
    if math.isnan(focal) or focal <= 0:
        return float("nan")
    return math.degrees(2 * math.atan(size / (2 * focal))) if math.isfinite(focal) else 0.0


def read_intrinsics(path: str) -> np.ndarray:
    """``intrinsics.txt`` -> ``(N, 8)`` array ``frame timestamp width height fx fy cx cy``."""
    return np.loadtxt(path, comments="#", ndmin=2)


# --------------------------------------------------------------------------- #
# Depth maps
# --------------------------------------------------------------------------- #

def turbo(x: np.ndarray) -> np.ndarray:
    """Turbo colormap of ``x (...)`` in [0, 1] -> ``(..., 3)`` uint8 (Mikhailov's polynomial fit)."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    r = 0.13572138 + x * (4.61539260 + x * (-42.66032258 + x * (132.13108234 + x * (-152.94239396 + x * 59.28637943))))
    g = 0.09140261 + x * (2.19418839 + x * (4.84296658 + x * (-14.18503333 + x * (4.27729857 + x * 2.82956604))))
    b = 0.10667330 + x * (12.64194608 + x * (-60.58204836 + x * (110.36276771 + x * (-89.90310912 + x * 27.34824973))))
    return (np.clip(np.stack([r, g, b], -1), 0, 1) * 255 + 0.5).astype(np.uint8)


def colorize_depth(depth: np.ndarray) -> np.ndarray:
    """``(H, W)`` depth -> ``(H, W, 3)`` uint8, near = red, far = blue (2-98 percentile range)."""
    d = np.asarray(depth, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0)
    if not ok.any():
        return np.zeros(d.shape + (3,), np.uint8)
    lo, hi = np.percentile(d[ok], [2, 98])
    x = 1.0 - (d - lo) / max(hi - lo, 1e-12)
    rgb = turbo(x)
    rgb[~ok] = 0
    return rgb


TMP_SUFFIX = ".tmp"  # atomic_open's temporary name: the final name + this


@contextlib.contextmanager
def atomic_open(path: str, mode: str = "wb", fsync: bool = False, **kw):
    """Open ``path + ".tmp"`` for writing; on success it replaces ``path`` in one step (``os.replace``).

    On an error the temporary file is removed and the error raised, so
    ``path`` is never left half-written.
    """
    tmp = path + TMP_SUFFIX
    try:
        with open(tmp, mode, **kw) as f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        if isinstance(e, OSError) and e.filename is None:  # a failed write() names no file: name ours
            raise OSError(e.errno, e.strerror or str(e), path) from e
        raise


def save_depth(folder: str, frame: int, depth: np.ndarray, png: bool = True) -> str:
    """Write ``folder/NNNNNN.npy`` (float32 ``(H, W)``) and the colorized ``NNNNNN.png``, each atomically."""
    path = os.path.join(folder, f"{frame:06d}.npy")
    with atomic_open(path) as f:
        np.save(f, np.asarray(depth, dtype=np.float32))
    if png:
        Image = require_pil()
        with atomic_open(os.path.join(folder, f"{frame:06d}.png")) as f:
            Image.fromarray(colorize_depth(depth)).save(f, format="PNG")
    return path


def _load_npy(path: str) -> np.ndarray:
    """One depth ``.npy``; a truncated or unreadable file is an :class:`InputError` naming it."""
    try:
        return np.load(path)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:  # numpy's errors for a cut or foreign file
        raise InputError(f"cannot read depth file {path}: {' '.join(str(e).split()) or type(e).__name__} "
                         "(truncated or not a .npy file)") from None


def load_depth_stack(path: str, png_scale: float | None = None, frames: int | None = None) -> list:
    """Depth maps from a folder of ``.npy`` (or 16-bit ``.png`` with ``png_scale``) files or one ``.npy`` stack.

    Returns a list of ``(H, W)`` float arrays, in natural file order. With
    ``frames`` (a ``reconstruct`` run's complete frames), a folder gives
    exactly ``000000.npy`` .. of those frames. Raises :class:`InputError`
    when nothing is found or a file cannot be read.
    """
    if os.path.isdir(path) and frames is not None:
        names = [f"{k:06d}.npy" for k in range(frames)]
        missing = [n for n in names if not os.path.isfile(os.path.join(path, n))]
        if missing:
            raise InputError(f"{path}: run.json says {frames} frames are complete, but {missing[0]} is missing")
        return [_load_npy(os.path.join(path, n)).astype(np.float64).squeeze() for n in names]
    if os.path.isdir(path):
        names = sorted((n for n in os.listdir(path) if n.lower().endswith(".npy")), key=natural_key)
        if names:
            return [_load_npy(os.path.join(path, n)).astype(np.float64).squeeze() for n in names]
        pngs = sorted((n for n in os.listdir(path) if n.lower().endswith(".png")), key=natural_key)
        if pngs and png_scale:
            Image = require_pil()
            return [np.asarray(Image.open(os.path.join(path, n)), dtype=np.float64) / png_scale for n in pngs]
        if pngs:
            raise InputError(
                f"{path} holds .png files but no .npy; for 16-bit depth PNGs pass --png-scale "
                "(e.g. 5000 for TUM, 1000 for millimetres)"
            )
        raise InputError(f"no .npy depth files in {path}")
    if os.path.isfile(path) and path.lower().endswith((".npy", ".npz")):
        a = _load_npy(path)
        if isinstance(a, np.lib.npyio.NpzFile):
            a = a[a.files[0]]
        a = np.asarray(a, dtype=np.float64)
        if a.ndim == 4 and a.shape[-1] == 1:
            a = a[..., 0]
        if a.ndim == 2:
            a = a[None]
        if a.ndim != 3:
            raise InputError(f"{path}: expected a (T, H, W) depth stack, got shape {a.shape}")
        return list(a)
    if not os.path.exists(path):
        raise InputError(f"not found: {path}")
    raise InputError(f"{path}: expected a folder of .npy files or a .npy stack")


# --------------------------------------------------------------------------- #
# CSV and JSON
# --------------------------------------------------------------------------- #

class CsvWriter:
    """A CSV file with a fixed header, flushed after every row."""

    def __init__(self, path: str, columns: list):
        self.columns = list(columns)
        self.f = open(path, "w", newline="", encoding="utf-8")
        self.w = csv.DictWriter(self.f, fieldnames=self.columns, lineterminator="\n")  # csv's default is \r\n
        self.w.writeheader()
        self.f.flush()

    def write(self, row: dict) -> None:
        self.w.writerow({k: row.get(k, "") for k in self.columns})
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def read_csv(path: str) -> list:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def read_json(path: str) -> dict | None:
    """The JSON object in ``path``; None when it is missing, unreadable or not an object."""
    try:
        with open(path, encoding="utf-8") as f:
            obj = json.load(f)
    except (OSError, ValueError):
        return None
    return obj if isinstance(obj, dict) else None


def write_json_atomic(path: str, obj: dict) -> None:
    """Write JSON via a temp file and ``os.replace`` so a reader never sees half a file."""
    with atomic_open(path, "w", fsync=True, encoding="utf-8") as f:
        json.dump(obj, f, indent=2, default=_json_default)
        f.write("\n")


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        v = float(o)
        return v if math.isfinite(v) else None
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
