"""``INPUT`` of ``regvggt reconstruct``: discovery, decoding and preprocessing of the frames.

:func:`discover` resolves an image folder, a video file, one image, a glob,
a camera index or a stream URL into a :class:`Source`; :func:`iter_frames`
decodes it one frame at a time, ahead of the caller in a background thread
(files) or newest-frame-first (live sources); :class:`Preprocessor` turns a
frame into the model's input the way the official
``load_and_preprocess_images(mode="crop")`` does. Pillow is imported lazily
(:func:`~regvggt.app.errors.require_pil`), video decoders in
:mod:`regvggt.app.video`.
"""

from __future__ import annotations

import glob as _glob
import os
import re
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np
import torch

from .errors import InputError, MissingExtra, info, one_line, require_pil, warn
from .video import (VIDEO_EXTS, FrameSampler, LiveReader, background, count_sampled, is_live_spec, iter_video,
                    open_live, probe_video)

PREFETCH = 4  # decoded frames waiting for the model, at most

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")


def natural_key(s: str) -> list:
    """Sort key that orders ``frame2`` before ``frame10``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", s)]


def _is_glob(s: str) -> bool:
    return any(c in s for c in "*?[")


@dataclass
class RawFrame:
    """One decoded (or undecodable) input frame.

    Attributes:
        index: position in the source before ``stride`` / ``fps`` (frame number of a video,
            capture count of a live source).
        name: file name, or ``"<video>#index"``.
        timestamp: TUM timestamp: the file stem when every stem is a number
            (TUM / ETH3D style names); a video frame's presentation time in
            seconds (when the decoder knows it); a live frame's capture time
            (``time.time()``); else ``index``.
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
    """What ``INPUT`` resolved to: a list of image files, one video file, or a live source."""

    kind: str  # "images" | "video" | "live"
    spec: str
    paths: list = field(default_factory=list)
    length: int | None = None  # frames in the source (None: unknown video length)
    fps: float | None = None
    length_exact: bool = True  # False: a video's length estimated from its duration
    decoded: int | None = None  # frames the decoder delivered, once a video was read to its end

    def describe(self) -> str:
        if self.kind == "images":
            return f"{len(self.paths)} images from {self.spec}"
        if self.kind == "live":
            return f"live source {self.spec} (until Ctrl-C or --max-frames)"
        n = "unknown number of" if self.length is None else str(self.length)
        return f"video {self.spec} ({n} frames{f', {self.fps:g} fps' if self.fps else ''})"

    def planned_frames(self, stride: int = 1, max_frames: int | None = None, fps: float | None = None) -> int | None:
        """How many frames :func:`iter_frames` will yield (None when unknown; for a video's ``fps``, an estimate).

        Raises :class:`InputError` when ``fps`` is given for images without timestamps.
        """
        if self.length is None:
            return max_frames
        if fps is not None:
            if self.kind == "images":
                stamps = _stem_timestamps(self.paths)
                if stamps is None:
                    raise InputError(f"--fps needs timestamps: {self.spec} holds images not named by their time "
                                     "(TUM style, e.g. 1305031102.175304.png); use --stride instead")
                n = count_sampled(stamps, fps)
            elif self.fps:
                n = count_sampled((i / self.fps for i in range(self.length)), fps)
            else:
                return max_frames
        else:
            n = (self.length + stride - 1) // stride
        return n if max_frames is None else min(n, max_frames)


def discover(spec: str) -> Source:
    """Resolve ``INPUT``: an image folder (natural sort), a video file, one image, a glob, or a live source.

    A live source is a camera index (``0``), a device (``/dev/video0``) or a
    stream URL (``rtsp://``, ``http(s)://``, ...), when no file of that name
    exists. Raises :class:`InputError` for a missing path, an empty folder or
    glob, an unknown file type, or a source that does not open; a video or
    live source is probed (one frame decoded) here.
    """
    spec = os.fspath(spec)
    if os.path.isdir(spec):
        names = [n for n in os.listdir(spec) if n.lower().endswith(IMAGE_EXTS) and not n.startswith(".")]
        if not names:
            raise InputError(f"no images in folder {spec} (looked for {', '.join(IMAGE_EXTS)})")
        paths = [os.path.join(spec, n) for n in sorted(names, key=natural_key)]
        return Source("images", spec, paths, len(paths))
    if os.path.isfile(spec):
        low = spec.lower()
        if low.endswith(VIDEO_EXTS):
            length, fps, exact = probe_video(spec)
            return Source("video", spec, [spec], length, fps, exact)
        if low.endswith(IMAGE_EXTS):
            return Source("images", spec, [spec], 1)
        raise InputError(
            f"{spec} is neither an image ({', '.join(IMAGE_EXTS)}) nor a video ({', '.join(VIDEO_EXTS)})"
        )
    if is_live_spec(spec):
        open_live(spec).close()  # fails now, naming the source, if it cannot be opened
        return Source("live", spec)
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


def iter_frames(src: Source, stride: int = 1, max_frames: int | None = None, fps: float | None = None,
                prefetch: int = PREFETCH) -> Iterator[RawFrame]:
    """Decode the frames of ``src`` one at a time: every ``stride``-th, or sampled at ``fps``; at most ``max_frames``.

    Images and videos are decoded in a background thread, at most
    ``prefetch`` frames ahead (``prefetch=0``: in the caller's thread). A
    live source yields the newest frame each time it is asked and drops the
    ones in between (said at the end). An undecodable image is yielded with
    ``image=None`` and ``error`` set (the caller decides to skip or stop). A
    video that cannot be opened raises :class:`InputError`; one that breaks
    mid-stream ends with a warning.
    """
    sampler = FrameSampler(stride, fps, src.fps)  # checks stride and fps
    if src.kind == "live":
        yield from _iter_live(src.spec, sampler, max_frames)
        return
    if src.kind == "images":
        if fps is not None:
            src.planned_frames(fps=fps)  # raises for images without timestamps
        frames = _iter_images(src.paths, sampler, max_frames)
    else:
        frames = _iter_video(src, sampler, max_frames)
    yield from (background(frames, prefetch, "regvggt-decode") if prefetch > 0 else frames)


def _iter_video(src: Source, sampler: FrameSampler, max_frames: int | None) -> Iterator[RawFrame]:
    """The video's frames; at its end (not at ``max_frames``) ``src.decoded`` says how many the decoder gave."""
    n, stats, spec = 0, {}, src.spec
    for i, t, img in iter_video(spec, sampler, stats=stats):
        if max_frames is not None and n >= max_frames:
            return
        n += 1
        yield RawFrame(i, f"{spec}#{i}", float(t) if t is not None else float(i), img)
    src.decoded = stats.get("decoded")


def _iter_live(spec: str, sampler: FrameSampler, max_frames: int | None) -> Iterator[RawFrame]:
    reader = LiveReader(open_live(spec), sampler)
    n = 0
    try:
        for i, t, img in reader:
            if max_frames is not None and n >= max_frames:
                return
            n += 1
            yield RawFrame(i, f"{spec}#{i}", t, img)
    finally:
        reader.close()
        if reader.dropped:
            info(f"live source {spec}: {reader.captured} frames captured, {reader.dropped} dropped while the "
                 "model was busy")


def _iter_images(all_paths: list, sampler: FrameSampler, max_frames: int | None) -> Iterator[RawFrame]:
    stamps = _stem_timestamps(all_paths)
    idx = [i for i in range(len(all_paths)) if sampler(i, stamps[i] if stamps is not None else None)]
    if max_frames is not None:
        idx = idx[:max_frames]
    paths = [all_paths[i] for i in idx]
    for i, p in zip(idx, paths):
        ts = float(stamps[i]) if stamps is not None else float(i)
        try:
            yield RawFrame(i, p, ts, load_image(p))
        except MissingExtra:
            raise
        except Exception as e:  # Pillow raises many types for broken files
            yield RawFrame(i, p, ts, None, f"{type(e).__name__}: {one_line(e)}")


def load_image(path: str) -> np.ndarray:
    """Read an image file as ``(H, W, 3)`` uint8 RGB.

    The EXIF orientation (phone photos) is applied, as image viewers do.
    Transparent images are composited on white and everything else converted
    to RGB, as the official ``load_and_preprocess_images`` does.
    """
    Image = require_pil()
    from PIL import ImageOps

    with Image.open(path) as im:
        im.load()  # force the full decode here, so a truncated file fails now
        im = ImageOps.exif_transpose(im)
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
    and that is reported once. A frame of another aspect ratio (a portrait
    photo among landscape ones) is distorted by that: each is named in a
    warning (the first :attr:`NAMED` of them) and listed in :attr:`reshaped`.
    """

    NAMED = 5
    ASPECT_TOL = 0.01  # relative; rounding of odd sizes stays below it

    def __init__(self, target: int = 518, patch: int = 14):
        self.target, self.patch = target, patch
        self.first_size: tuple[int, int] | None = None  # (W, H) of the first input
        self.size: tuple[int, int] | None = None  # (W, H) after preprocessing
        self.mixed_warned = False
        self.reshaped: list[str] = []  # frames of another aspect ratio than the first

    def __call__(self, image: np.ndarray, name: str = "") -> torch.Tensor:
        """``image (H, W, 3) uint8`` -> ``(3, H', W')`` float32."""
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
            self._check_aspect(w0, h0, name)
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

    def transform(self, w0: int, h0: int) -> tuple[float, float, int]:
        """``(sx, sy, top)`` that took a ``w0 x h0`` input to the preprocessed size (after the first frame):
        the "crop" rule for the first frame's size, a plain resize for any other."""
        from .intrinsics import preprocess_transform

        if (w0, h0) == self.first_size:
            sx, sy, top, _ = preprocess_transform(w0, h0, self.target, self.patch)
            return sx, sy, top
        return self.size[0] / w0, self.size[1] / h0, 0

    def _check_aspect(self, w0: int, h0: int, name: str) -> None:
        fw, fh = self.first_size
        if abs((w0 / h0) / (fw / fh) - 1) <= self.ASPECT_TOL:
            return
        self.reshaped.append(name)
        if len(self.reshaped) <= self.NAMED:
            last = len(self.reshaped) == self.NAMED
            more = " (further such frames are not named; run.json lists them)" if last else ""
            warn(f"{name or 'a frame'} is {w0}x{h0} (aspect {w0 / h0:.2f}), not the first frame's {fw}x{fh} "
                 f"({fw / fh:.2f}): it is stretched to {self.size[0]}x{self.size[1]}, which distorts its geometry; "
                 f"reconstruct frames of one shape together{more}")
