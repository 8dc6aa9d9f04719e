"""Input discovery and decoding, preprocessing, and the streaming output writers.

Nothing here is imported by ``import regvggt``; the optional libraries
(Pillow for images, PyAV / OpenCV / imageio for video, matplotlib for plots)
are imported lazily, and a missing one raises :class:`MissingExtra` naming
what to install.

Writers flush after every frame so that whatever was written before a crash
or Ctrl-C is a valid file:

* :class:`TumWriter`         ``poses_tum.txt``   ``timestamp tx ty tz qx qy qz qw`` (camera-to-world)
* :class:`IntrinsicsWriter`  ``intrinsics.txt``  ``frame timestamp width height fx fy cx cy``
* :func:`save_depth`         ``depth/NNNNNN.npy`` (float32) + ``depth/NNNNNN.png`` (colorized)
* :class:`PlyWriter`         ``points.ply``      binary, x y z float32 + red green blue uchar;
  the vertex count in the header is patched after every frame
* :class:`CsvWriter`         ``memory.csv``; :func:`plot_memory` -> ``memory.png``
* :func:`write_json_atomic`  ``run.json``
"""

from __future__ import annotations

import csv
import glob as _glob
import json
import math
import os
import re
import sys
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
VIDEO_EXTS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".gif", ".wmv", ".flv")


class InputError(Exception):
    """A problem with the user's input, reported as one line without a traceback."""


class MissingExtra(InputError):
    """An optional dependency is not installed."""

    def __init__(self, module: str, purpose: str, extra: str = "cli"):
        super().__init__(
            f"{purpose} needs the '{module}' package, which is not installed: "
            f"pip install {module if module != 'PIL' else 'pillow'}  (or: pip install regvggt[{extra}])"
        )


def require_pil():
    """Import Pillow's ``Image`` or raise :class:`MissingExtra`."""
    try:
        from PIL import Image
    except ImportError:
        raise MissingExtra("PIL", "reading and writing images") from None
    return Image


def warn(msg: str) -> None:
    print(f"regvggt: warning: {msg}", file=sys.stderr, flush=True)


def info(msg: str) -> None:
    print(f"regvggt: {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- #
# Input discovery
# --------------------------------------------------------------------------- #

def natural_key(s: str) -> list:
    """Sort key that orders ``frame2`` before ``frame10``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", s)]


def _is_glob(s: str) -> bool:
    return any(c in s for c in "*?[")


@dataclass
class RawFrame:
    """One decoded (or undecodable) input frame.

    Attributes:
        index: position in the source before ``stride`` (frame number of a video).
        name: file name, or ``"<video>#index"``.
        timestamp: TUM timestamp: the file stem when every stem is a number
            (TUM / ETH3D style names), else ``index``.
        image: ``(H, W, 3)`` uint8 RGB, or None when decoding failed.
        error: why decoding failed, or None.
    """

    index: int
    name: str
    timestamp: float
    image: np.ndarray | None = None
    error: str | None = None


@dataclass
class Source:
    """What ``INPUT`` resolved to: a list of image files or one video file."""

    kind: str  # "images" | "video"
    spec: str
    paths: list = field(default_factory=list)
    length: int | None = None  # frames in the source (None: unknown video length)
    fps: float | None = None

    def describe(self) -> str:
        if self.kind == "images":
            return f"{len(self.paths)} images from {self.spec}"
        n = "unknown number of" if self.length is None else str(self.length)
        return f"video {self.spec} ({n} frames)"

    def planned_frames(self, stride: int = 1, max_frames: int | None = None) -> int | None:
        """How many frames :func:`iter_frames` will yield (None when unknown)."""
        if self.length is None:
            return max_frames
        n = (self.length + stride - 1) // stride
        return n if max_frames is None else min(n, max_frames)


def discover(spec: str) -> Source:
    """Resolve ``INPUT``: an image folder (natural sort), a video file, one image, or a glob.

    Raises :class:`InputError` for a missing path, an empty folder or glob, or
    an unknown file type.
    """
    spec = os.fspath(spec)
    if os.path.isdir(spec):
        names = [n for n in os.listdir(spec) if n.lower().endswith(IMAGE_EXTS) and not n.startswith(".")]
        if not names:
            raise InputError(
                f"no images in folder {spec} (looked for {', '.join(IMAGE_EXTS)})"
            )
        paths = [os.path.join(spec, n) for n in sorted(names, key=natural_key)]
        return Source("images", spec, paths, len(paths))
    if os.path.isfile(spec):
        low = spec.lower()
        if low.endswith(VIDEO_EXTS):
            length, fps = _probe_video(spec)
            return Source("video", spec, [spec], length, fps)
        if low.endswith(IMAGE_EXTS):
            return Source("images", spec, [spec], 1)
        raise InputError(
            f"{spec} is neither an image ({', '.join(IMAGE_EXTS)}) nor a video ({', '.join(VIDEO_EXTS)})"
        )
    if _is_glob(spec):
        paths = [p for p in _glob.glob(spec) if os.path.isfile(p) and p.lower().endswith(IMAGE_EXTS)]
        if not paths:
            raise InputError(f"no image files match {spec!r}")
        paths.sort(key=natural_key)
        return Source("images", spec, paths, len(paths))
    raise InputError(f"input not found: {spec}")


def _stem_timestamps(paths: list) -> list | None:
    out = []
    for p in paths:
        stem = os.path.splitext(os.path.basename(p))[0]
        try:
            out.append(float(stem))
        except ValueError:
            return None
    return out


def iter_frames(src: Source, stride: int = 1, max_frames: int | None = None) -> Iterator[RawFrame]:
    """Decode the frames of ``src`` one at a time, every ``stride``-th, at most ``max_frames``.

    An undecodable image is yielded with ``image=None`` and ``error`` set (the
    caller decides to skip or stop). A video that cannot be opened raises
    :class:`InputError`; one that breaks mid-stream ends with a warning.
    """
    if stride < 1:
        raise InputError(f"--stride must be >= 1, got {stride}")
    if src.kind == "images":
        paths = src.paths[::stride]
        idx = list(range(0, len(src.paths), stride))
        if max_frames is not None:
            paths, idx = paths[:max_frames], idx[:max_frames]
        stamps = _stem_timestamps(src.paths)
        for i, p in zip(idx, paths):
            ts = float(stamps[i]) if stamps is not None else float(i)
            try:
                yield RawFrame(i, p, ts, load_image(p))
            except MissingExtra:
                raise
            except Exception as e:  # Pillow raises many types for broken files
                yield RawFrame(i, p, ts, None, f"{type(e).__name__}: {_one_line(e)}")
        return
    n = 0
    for i, img in _iter_video(src.spec):
        if i % stride:
            continue
        if max_frames is not None and n >= max_frames:
            return
        n += 1
        yield RawFrame(i, f"{src.spec}#{i}", float(i), img)


def load_image(path: str) -> np.ndarray:
    """Read an image file as ``(H, W, 3)`` uint8 RGB.

    Transparent images are composited on white and everything else converted
    to RGB, as the official ``load_and_preprocess_images`` does.
    """
    Image = require_pil()
    with Image.open(path) as im:
        im.load()  # force the full decode here, so a truncated file fails now
        if im.mode in ("RGBA", "LA") or (im.mode == "P" and "transparency" in im.info):
            im = im.convert("RGBA")
            bg = Image.new("RGBA", im.size, (255, 255, 255, 255))
            im = Image.alpha_composite(bg, im)
        elif im.mode in ("I;16", "I;16B", "I", "F"):
            # 16-bit / float grayscale: scale to 8 bit instead of clipping
            a = np.asarray(im, dtype=np.float64)
            hi = a.max() if a.size and a.max() > 0 else 1.0
            im = Image.fromarray((a / hi * 255).astype(np.uint8))
        return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()


# --------------------------------------------------------------------------- #
# Video decoding: PyAV, then OpenCV, then imageio (whichever is installed)
# --------------------------------------------------------------------------- #

def _video_backends() -> list:
    names = []
    for mod in ("av", "cv2", "imageio"):
        try:
            __import__(mod)
            names.append(mod)
        except ImportError:
            pass
    return names


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


_NO_DECODER = (
    "no video decoder is installed: pip install av  (or opencv-python, or imageio[ffmpeg]), "
    "or extract the frames to a folder of images"
)


def _probe_video(path: str) -> tuple[int | None, float | None]:
    """Open ``path`` once to check it decodes; returns (frame count or None, fps or None)."""
    backends = _video_backends()
    if not backends:
        raise InputError(f"cannot decode video {path}: {_NO_DECODER}")
    errors = []
    for b in backends:
        try:
            return _PROBES[b](path)
        except Exception as e:
            errors.append(f"{b}: {type(e).__name__}: {_one_line(e)}")
    raise InputError(f"cannot decode video {path} ({'; '.join(errors)})")


def _probe_av(path):
    import av

    with av.open(path) as c:
        s = c.streams.video[0]
        next(c.decode(s))  # a header alone is not enough: decode one frame
        fps = float(s.average_rate) if s.average_rate else None
        return (int(s.frames) or None), fps


def _probe_cv2(path):
    import cv2

    cap = cv2.VideoCapture(path)
    try:
        ok, _ = cap.read() if cap.isOpened() else (False, None)
        if not ok:
            raise ValueError("OpenCV could not read a frame")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = cap.get(cv2.CAP_PROP_FPS)
        return (n if n > 0 else None), (fps if fps > 0 else None)
    finally:
        cap.release()


def _probe_imageio(path):
    import warnings

    import imageio.v3 as iio

    with warnings.catch_warnings():
        # imageio tries each of its plugins on an unknown file, some of them deprecated
        warnings.simplefilter("ignore")
        return _probe_imageio_quiet(iio, path)


def _probe_imageio_quiet(iio, path):
    it = iio.imiter(path)
    next(iter(it))
    n = None
    try:
        props = iio.improps(path)
        if len(props.shape) == 4:
            n = int(props.shape[0])
    except Exception:
        pass
    fps = None
    try:
        fps = iio.immeta(path).get("fps")
    except Exception:
        pass
    return n, fps


_PROBES = {"av": _probe_av, "cv2": _probe_cv2, "imageio": _probe_imageio}


def _iter_video(path: str) -> Iterator[tuple[int, np.ndarray]]:
    backends = _video_backends()
    if not backends:
        raise InputError(f"cannot decode video {path}: {_NO_DECODER}")
    errors = []
    for b in backends:
        it = _ITERS[b](path)
        i = -1
        try:
            for i, img in enumerate(it):
                yield i, img
            return
        except GeneratorExit:
            raise
        except Exception as e:
            if i < 0:  # this backend could not even start: try the next
                errors.append(f"{b}: {type(e).__name__}: {_one_line(e)}")
                continue
            warn(f"video {path}: decoding stopped after frame {i}: {type(e).__name__}: {_one_line(e)}")
            return
    raise InputError(f"cannot decode video {path} ({'; '.join(errors)})")


def _iter_av(path):
    import av

    with av.open(path) as c:
        for frame in c.decode(video=0):
            yield frame.to_ndarray(format="rgb24")


def _iter_cv2(path):
    import cv2

    cap = cv2.VideoCapture(path)
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                return
            yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    finally:
        cap.release()


def _iter_imageio(path):
    import imageio.v3 as iio

    for img in iio.imiter(path):
        img = np.asarray(img)
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        yield np.ascontiguousarray(img[..., :3]).astype(np.uint8)


_ITERS = {"av": _iter_av, "cv2": _iter_cv2, "imageio": _iter_imageio}


# --------------------------------------------------------------------------- #
# Preprocessing
# --------------------------------------------------------------------------- #

def preprocessed_size(width: int, height: int, target: int = 518, patch: int = 14) -> tuple[int, int]:
    """Size ``(W, H)`` the official ``load_and_preprocess_images(mode="crop")`` produces.

    Width becomes ``target``; height keeps the aspect ratio, rounded to a
    multiple of ``patch``, and is centre-cropped to ``target`` when taller
    (640x480 -> 518x392).
    """
    h = round(height * (target / width) / patch) * patch
    return target, max(patch, min(h, target))


class Preprocessor:
    """Turns decoded frames into model input ``(3, H, W)`` float32 in [0, 1].

    The first frame fixes the output size (official "crop" rule, see
    :func:`preprocessed_size`); a later frame with a different size is
    resized straight to that size so every frame has the same token grid,
    and that is reported once.
    """

    def __init__(self, target: int = 518, patch: int = 14):
        self.target, self.patch = target, patch
        self.first_size: tuple[int, int] | None = None  # (W, H) of the first input
        self.size: tuple[int, int] | None = None  # (W, H) after preprocessing
        self.mixed_warned = False

    def __call__(self, image: np.ndarray, name: str = ""):
        """``image (H, W, 3) uint8`` -> ``torch.Tensor (3, H', W')`` float32."""
        import torch

        Image = require_pil()
        h0, w0 = image.shape[:2]
        im = Image.fromarray(image)
        if self.size is None:
            self.first_size = (w0, h0)
            self.size = preprocessed_size(w0, h0, self.target, self.patch)
        if (w0, h0) == self.first_size:
            w, full_h = self.target, round(h0 * (self.target / w0) / self.patch) * self.patch
            im = im.resize((w, max(full_h, self.patch)), Image.Resampling.BICUBIC)
            if full_h > self.size[1]:  # portrait: centre crop as the official code
                top = (full_h - self.size[1]) // 2
                im = im.crop((0, top, w, top + self.size[1]))
        else:
            if not self.mixed_warned:
                warn(
                    f"images have different sizes ({name or 'a frame'} is {w0}x{h0}, the first was "
                    f"{self.first_size[0]}x{self.first_size[1]}); resizing every such frame to "
                    f"{self.size[0]}x{self.size[1]}"
                )
                self.mixed_warned = True
            im = im.resize(self.size, Image.Resampling.BICUBIC)
        arr = np.asarray(im, dtype=np.float32) / 255.0
        return torch.from_numpy(arr).permute(2, 0, 1).contiguous()


# --------------------------------------------------------------------------- #
# Geometry helpers
# --------------------------------------------------------------------------- #

def w2c_to_c2w(extrinsic: np.ndarray) -> np.ndarray:
    """``(3, 4)`` world-to-camera ``[R | t]`` -> ``(4, 4)`` camera-to-world."""
    e = np.asarray(extrinsic, dtype=np.float64)
    r, t = e[:3, :3], e[:3, 3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t
    return out


# --------------------------------------------------------------------------- #
# Writers
# --------------------------------------------------------------------------- #

class TumWriter:
    """``poses_tum.txt``: one camera-to-world pose per line, flushed per frame."""

    def __init__(self, path: str):
        self.f = open(path, "w", encoding="utf-8")
        self.f.write("# timestamp tx ty tz qx qy qz qw  (camera-to-world, OpenCV camera axes)\n")
        self.f.flush()

    def write(self, timestamp: float, c2w: np.ndarray) -> None:
        from .metrics import rotmat_to_quat

        q = rotmat_to_quat(c2w[:3, :3])
        t = c2w[:3, 3]
        self.f.write(
            f"{timestamp:.6f} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} "
            f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n"
        )
        self.f.flush()

    def close(self) -> None:
        self.f.close()


class IntrinsicsWriter:
    """``intrinsics.txt``: pinhole intrinsics of every frame, in pixels of the model input."""

    HEADER = "# frame timestamp width height fx fy cx cy  (pixels of the preprocessed image)\n"

    def __init__(self, path: str):
        self.f = open(path, "w", encoding="utf-8")
        self.f.write(self.HEADER)
        self.f.flush()

    def write(self, frame: int, timestamp: float, width: int, height: int, k: np.ndarray) -> None:
        self.f.write(
            f"{frame} {timestamp:.6f} {width} {height} "
            f"{k[0, 0]:.6f} {k[1, 1]:.6f} {k[0, 2]:.6f} {k[1, 2]:.6f}\n"
        )
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def read_intrinsics(path: str) -> np.ndarray:
    """``intrinsics.txt`` -> ``(N, 8)`` array ``frame timestamp width height fx fy cx cy``."""
    return np.loadtxt(path, comments="#", ndmin=2)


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


def save_depth(folder: str, frame: int, depth: np.ndarray, png: bool = True) -> str:
    """Write ``folder/NNNNNN.npy`` (float32 ``(H, W)``) and the colorized ``NNNNNN.png``."""
    path = os.path.join(folder, f"{frame:06d}.npy")
    np.save(path, np.asarray(depth, dtype=np.float32))
    if png:
        Image = require_pil()
        Image.fromarray(colorize_depth(depth)).save(os.path.join(folder, f"{frame:06d}.png"))
    return path


def load_depth_stack(path: str, png_scale: float | None = None) -> list:
    """Depth maps from a folder of ``.npy`` (or 16-bit ``.png`` with ``png_scale``) files or one ``.npy`` stack.

    Returns a list of ``(H, W)`` float arrays, in natural file order.
    Raises :class:`InputError` when nothing is found.
    """
    if os.path.isdir(path):
        names = sorted((n for n in os.listdir(path) if n.lower().endswith(".npy")), key=natural_key)
        if names:
            return [np.load(os.path.join(path, n)).astype(np.float64).squeeze() for n in names]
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
        a = np.load(path)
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


class PlyWriter:
    """A binary PLY point cloud that is valid after every :meth:`append`.

    Vertices are ``x y z`` float32 and ``red green blue`` uchar. The vertex
    count sits in a fixed-width header field that is rewritten (and the file
    flushed) after every append, so a crash or Ctrl-C leaves a readable file.
    """

    _COUNT_WIDTH = 12

    def __init__(self, path: str):
        self.path = path
        self.count = 0
        self.f = open(path, "wb")
        head = "ply\nformat binary_little_endian 1.0\ncomment regvggt point cloud\n"
        self.f.write(head.encode())
        self._count_pos = self.f.tell()  # start of the "element vertex" line
        self.f.write(self._count_line().encode())
        tail = (
            "property float x\nproperty float y\nproperty float z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
        )
        self.f.write(tail.encode())
        self.f.flush()
        self._dtype = np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3)])

    def _count_line(self) -> str:
        # Right-padded so the number directly follows one space, as parsers expect.
        return "element vertex " + str(self.count).ljust(self._COUNT_WIDTH) + "\n"

    def append(self, xyz: np.ndarray, rgb: np.ndarray) -> None:
        """Append ``xyz (n, 3)`` float and ``rgb (n, 3)`` uint8 points."""
        n = len(xyz)
        if n == 0:
            return
        rec = np.empty(n, self._dtype)
        rec["xyz"] = xyz
        rec["rgb"] = rgb
        self.f.seek(0, os.SEEK_END)
        self.f.write(rec.tobytes())
        self.count += n
        self.f.seek(self._count_pos)
        self.f.write(self._count_line().encode())
        self.f.flush()

    def close(self) -> None:
        if not self.f.closed:
            self.f.close()


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def read_ply(path: str) -> dict:
    """Read the vertices of a PLY file (ascii or binary, either endianness).

    Returns:
        dict with ``points (N, 3)`` float64, and ``normals (N, 3)`` /
        ``colors (N, 3)`` uint8 when the file has ``nx ny nz`` / ``red green blue``.
    Raises :class:`InputError` on a malformed file.
    """
    if not os.path.isfile(path):
        raise InputError(f"not found: {path}")
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise InputError(f"{path} is not a PLY file")
        fmt, elements = None, []
        while True:
            line = f.readline()
            if not line:
                raise InputError(f"{path}: PLY header has no end_header")
            words = line.decode("ascii", "replace").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append([words[1], int(words[2]), []])
            elif words[0] == "property":
                if not elements:
                    raise InputError(f"{path}: PLY property before any element")
                if words[1] == "list":
                    elements[-1][2].append((words[4], None))
                else:
                    if words[1] not in _PLY_TYPES:
                        raise InputError(f"{path}: unknown PLY type {words[1]!r}")
                    elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
            elif words[0] == "end_header":
                break
        if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
            raise InputError(f"{path}: unsupported PLY format {fmt!r}")
        data = None
        for name, count, props in elements:
            if name == "vertex":
                if any(t is None for _, t in props):
                    raise InputError(f"{path}: list properties in the vertex element are not supported")
                if fmt == "ascii":
                    rows = [f.readline().split() for _ in range(count)]
                    arr = np.array(rows, dtype=np.float64).reshape(count, len(props))
                    data = {p: arr[:, i] for i, (p, _) in enumerate(props)}
                else:
                    end = "<" if fmt == "binary_little_endian" else ">"
                    dt = np.dtype([(p, end + t) for p, t in props])
                    buf = f.read(dt.itemsize * count)
                    if len(buf) < dt.itemsize * count:
                        raise InputError(
                            f"{path}: truncated PLY ({len(buf) // dt.itemsize} of {count} vertices)"
                        )
                    arr = np.frombuffer(buf, dtype=dt)
                    data = {p: arr[p] for p, _ in props}
                break
            # Skip an element that comes before the vertices (rare).
            if any(t is None for _, t in props):
                raise InputError(f"{path}: cannot skip list element {name!r} before the vertices")
            if fmt == "ascii":
                for _ in range(count):
                    f.readline()
            else:
                f.seek(count * sum(np.dtype(t).itemsize for _, t in props), os.SEEK_CUR)
    if data is None or not all(c in data for c in "xyz"):
        raise InputError(f"{path}: PLY has no vertex x/y/z")
    out = {"points": np.stack([data["x"], data["y"], data["z"]], 1).astype(np.float64)}
    if all(c in data for c in ("nx", "ny", "nz")):
        out["normals"] = np.stack([data["nx"], data["ny"], data["nz"]], 1).astype(np.float64)
    if all(c in data for c in ("red", "green", "blue")):
        out["colors"] = np.stack([data["red"], data["green"], data["blue"]], 1).astype(np.uint8)
    return out


def write_ply(path: str, points: np.ndarray, colors: np.ndarray | None = None,
              normals: np.ndarray | None = None) -> None:
    """Write a whole binary PLY at once (``points (N, 3)``, optional ``colors``/``normals (N, 3)``)."""
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rec = np.empty(len(points), np.dtype(fields))
    for i, c in enumerate("xyz"):
        rec[c] = points[:, i]
    if normals is not None:
        for i, c in enumerate(("nx", "ny", "nz")):
            rec[c] = normals[:, i]
    if colors is not None:
        for i, c in enumerate(("red", "green", "blue")):
            rec[c] = colors[:, i]
    names = {"<f4": "float", "u1": "uchar"}
    head = "ply\nformat binary_little_endian 1.0\n" f"element vertex {len(points)}\n"
    head += "".join(f"property {names[t]} {n}\n" for n, t in fields) + "end_header\n"
    with open(path, "wb") as f:
        f.write(head.encode())
        f.write(rec.tobytes())


def select_points(
    world_points: np.ndarray,
    conf: np.ndarray,
    image: np.ndarray,
    max_points: int,
    conf_percentile: float = 50.0,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Confident, subsampled, coloured points of one frame.

    Keeps finite points whose confidence is above the frame's
    ``conf_percentile``-th percentile (the official demo's filter), then a
    uniform random subset of at most ``max_points``.

    Args:
        world_points: ``(H, W, 3)``; conf: ``(H, W)``; image: ``(H, W, 3)`` uint8.
    Returns:
        ``xyz (n, 3)`` float32, ``rgb (n, 3)`` uint8.
    """
    p = world_points.reshape(-1, 3)
    c = conf.reshape(-1)
    rgb = image.reshape(-1, 3)
    ok = np.isfinite(p).all(1) & np.isfinite(c)
    if conf_percentile > 0 and ok.any():
        ok &= c >= np.percentile(c[ok], conf_percentile)
    idx = np.flatnonzero(ok)
    if len(idx) > max_points:
        rng = rng or np.random.default_rng(0)
        idx = np.sort(rng.choice(idx, size=max_points, replace=False))
    return p[idx].astype(np.float32), rgb[idx]


class CsvWriter:
    """A CSV file with a fixed header, flushed after every row."""

    def __init__(self, path: str, columns: list):
        self.columns = list(columns)
        self.f = open(path, "w", newline="", encoding="utf-8")
        self.w = csv.DictWriter(self.f, fieldnames=self.columns)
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


def require_matplotlib():
    try:
        import matplotlib

        matplotlib.use("Agg")  # files only, never a window
        import matplotlib.pyplot as plt
    except ImportError:
        raise MissingExtra("matplotlib", "plotting memory.png") from None
    return plt


def plot_memory(series: dict, path: str, title: str) -> None:
    """Plot per-frame KV tokens, KV MiB and latency of one or more runs to a PNG.

    Args:
        series: ``{label: {"frame": [...], "tokens": [...], "kv_mib": [...], "latency_ms": [...]}}``.
    """
    plt = require_matplotlib()
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    panels = [("tokens", "KV tokens per head (all global layers)"), ("kv_mib", "KV memory (MiB)"),
              ("latency_ms", "latency per frame (ms)")]
    for ax, (key, label) in zip(axes, panels):
        for name, s in series.items():
            if s.get(key):
                ax.plot(s["frame"], s[key], label=name, lw=1.5)
        ax.set_xlabel("frame")
        ax.set_ylim(bottom=0)  # from zero, so a flat curve does not look like growth
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    if len(series) > 1:
        axes[0].legend()
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_json_atomic(path: str, obj: dict) -> None:
    """Write JSON via a temp file and ``os.replace`` so a reader never sees half a file."""
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=2, default=_json_default)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        v = float(o)
        return v if math.isfinite(v) else None
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
