"""Video decoding through PyAV, then OpenCV, then imageio: whichever is installed.

Every backend yields ``(H, W, 3)`` uint8 RGB frames. :func:`probe_video`
decodes one frame to check the file before any slow work starts;
:func:`iter_video` decodes the whole stream, falling back to the next
backend only when one cannot even start.
"""

from __future__ import annotations

import warnings
from typing import Iterator

import numpy as np

from .errors import InputError, one_line, warn

VIDEO_EXTS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".gif", ".wmv", ".flv")

NO_DECODER = (
    "no video decoder is installed: pip install av  (or opencv-python, or imageio[ffmpeg]), "
    "or extract the frames to a folder of images"
)


def video_backends() -> list[str]:
    """The installed decoders, in order of preference."""
    names = []
    for mod in ("av", "cv2", "imageio"):
        try:
            __import__(mod)
            names.append(mod)
        except ImportError:
            pass
    return names


def probe_video(path: str) -> tuple[int | None, float | None]:
    """Open ``path`` once to check it decodes; returns (frame count or None, fps or None)."""
    backends = video_backends()
    if not backends:
        raise InputError(f"cannot decode video {path}: {NO_DECODER}")
    errors = []
    for b in backends:
        try:
            return _PROBES[b](path)
        except Exception as e:
            errors.append(f"{b}: {type(e).__name__}: {one_line(e)}")
    raise InputError(f"cannot decode video {path} ({'; '.join(errors)})")


def iter_video(path: str) -> Iterator[tuple[int, np.ndarray]]:
    """``(frame number, (H, W, 3) uint8 RGB)`` of every frame; a stream that breaks midway ends with a warning."""
    backends = video_backends()
    if not backends:
        raise InputError(f"cannot decode video {path}: {NO_DECODER}")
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
                errors.append(f"{b}: {type(e).__name__}: {one_line(e)}")
                continue
            warn(f"video {path}: decoding stopped after frame {i}: {type(e).__name__}: {one_line(e)}")
            return
    raise InputError(f"cannot decode video {path} ({'; '.join(errors)})")


# --------------------------------------------------------------------------- #
# Probes: decode one frame, report (frame count, fps)
# --------------------------------------------------------------------------- #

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
    import imageio.v3 as iio

    with warnings.catch_warnings():
        # imageio tries each of its plugins on an unknown file, some of them deprecated
        warnings.simplefilter("ignore")
        next(iter(iio.imiter(path)))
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


# --------------------------------------------------------------------------- #
# Decoders: every frame as (H, W, 3) uint8 RGB
# --------------------------------------------------------------------------- #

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
