"""Video files and live sources: decoding (PyAV, then OpenCV, then imageio), sampling, background threads.

Every backend yields ``(frame number, time in seconds or None, (H, W, 3)
uint8 RGB)``. :func:`probe_video` decodes one frame to check a file before
any slow work starts; :func:`iter_video` decodes the stream, falling back to
the next backend only when one cannot even start, and converts only the
frames a :class:`FrameSampler` keeps. :class:`BackgroundIterator` runs a
decoder in a thread with a bounded queue, so decoding overlaps the model;
:class:`LiveReader` reads a camera or a stream URL in a thread and hands out
only the newest frame, dropping the ones the model is too slow for.
"""

from __future__ import annotations

import math
import queue
import sys
import threading
import time
import warnings
from typing import Callable, Iterable, Iterator

import numpy as np

from .errors import InputError, one_line, warn

VIDEO_EXTS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".gif", ".wmv", ".flv")
URL_SCHEMES = ("rtsp://", "rtsps://", "rtmp://", "http://", "https://", "udp://", "tcp://", "srt://")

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


# --------------------------------------------------------------------------- #
# Sampling: --stride and --fps
# --------------------------------------------------------------------------- #

class FrameSampler:
    """Which frames to keep: every ``stride``-th, or with ``fps`` the first frame of each ``1/fps`` s interval.

    Intervals count from the first frame's time, on the stream's own
    timestamps (so variable-frame-rate video is sampled by time, not by
    count). A frame without a time uses ``index / stream_fps``; with
    neither, ``fps`` sampling raises :class:`InputError`.
    """

    def __init__(self, stride: int = 1, fps: float | None = None, stream_fps: float | None = None):
        if stride < 1:
            raise InputError(f"--stride must be >= 1, got {stride}")
        if fps is not None and not fps > 0:
            raise InputError(f"--fps must be > 0, got {fps}")
        self.stride, self.fps, self.stream_fps = stride, fps, stream_fps
        self.t0: float | None = None
        self.last_bucket = -1

    def __call__(self, index: int, t: float | None) -> bool:
        if self.fps is None:
            return index % self.stride == 0
        if t is None:
            if not self.stream_fps:
                raise InputError("--fps needs frame timestamps, and this source has none; use --stride instead")
            t = index / self.stream_fps
        if self.t0 is None:
            self.t0 = t
        bucket = math.floor((t - self.t0) * self.fps + 1e-6)  # 1e-6: times like 0.99999999 of a 1 s interval
        if bucket <= self.last_bucket:
            return False
        self.last_bucket = bucket
        return True


def count_sampled(times: Iterable[float], fps: float) -> int:
    """How many of the frames at ``times`` (seconds, in stream order) :class:`FrameSampler` keeps at ``fps``."""
    s = FrameSampler(fps=fps)
    return sum(s(i, t) for i, t in enumerate(times))


# --------------------------------------------------------------------------- #
# Files
# --------------------------------------------------------------------------- #

class NoVideoStream(ValueError):
    """The file opens, but holds no video stream (e.g. audio only)."""


def _missing_plugin(e: Exception) -> bool:
    """imageio without a plugin for this format: it says nothing about the file, only what is not installed."""
    return "could not find a backend" in str(e).lower()


def _decode_error(path: str, errors: list) -> InputError:
    """Why no backend decoded ``path``: a missing decoder (with the install hint) only when that is the cause.

    ``errors``: ``(backend, exception)`` of each backend tried.
    """
    real = [(b, e) for b, e in errors if not _missing_plugin(e)]
    if not real:
        return InputError(f"cannot decode video {path}: {NO_DECODER}")
    said = "; ".join(f"{b}: {type(e).__name__}: {one_line(e)}" for b, e in real)
    if any(isinstance(e, NoVideoStream) for _, e in real):
        return InputError(f"cannot decode video {path}: it has no video stream ({said})")
    return InputError(f"cannot decode video {path}: the file is corrupt, truncated or not a video ({said})")


def probe_video(path: str) -> tuple[int | None, float | None, bool]:
    """Open ``path`` once to check it decodes; returns (frame count or None, fps or None, whether the count is exact).

    A container that does not store its frame count (e.g. MKV) gets one
    estimated from its duration and frame rate (``exact`` False).
    """
    backends = video_backends()
    if not backends:
        raise InputError(f"cannot decode video {path}: {NO_DECODER}")
    errors = []
    for b in backends:
        try:
            n, fps, *duration = _PROBES[b](path)
        except Exception as e:
            errors.append((b, e))
            continue
        if n is None and duration and duration[0] and fps:
            return max(1, round(duration[0] * fps)), fps, False
        return n, fps, True
    raise _decode_error(path, errors)


def iter_video(path: str, select: Callable[[int, float | None], bool] | None = None, stats: dict | None = None
               ) -> Iterator[tuple[int, float | None, np.ndarray]]:
    """``(frame number, time in s or None, (H, W, 3) uint8 RGB)`` of every frame ``select(i, t)`` keeps.

    Frames that ``select`` drops are decoded but never converted to RGB. A
    stream that breaks midway ends with a warning. ``stats["decoded"]``
    counts the frames the decoder delivered, kept or not.
    """
    backends = video_backends()
    if not backends:
        raise InputError(f"cannot decode video {path}: {NO_DECODER}")
    select = select or (lambda i, t: True)
    stats = {} if stats is None else stats
    errors = []
    for b in backends:
        it = _ITERS[b](path, select)
        stats["decoded"] = 0
        try:
            for item in it:
                stats["decoded"] += 1
                if item is not None:
                    yield item
            if stats["decoded"]:
                return
            raise ValueError("no frame decoded")
        except (GeneratorExit, InputError):
            raise
        except Exception as e:
            if not stats["decoded"]:  # this backend could not even start: try the next
                errors.append((b, e))
                continue
            warn(f"video {path}: decoding stopped early: {type(e).__name__}: {one_line(e)}")
            return
    raise _decode_error(path, errors)


def _probe_av(path):
    import av

    with av.open(path) as c:
        if not c.streams.video:
            kinds = sorted({s.type for s in c.streams}) or ["no"]
            raise NoVideoStream(f"{'/'.join(kinds)} streams only")
        s = c.streams.video[0]
        next(c.decode(s))  # a header alone is not enough: decode one frame
        fps = float(s.average_rate) if s.average_rate else None
        return (int(s.frames) or None), fps, (c.duration / 1e6 if c.duration else None)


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


# Decoders yield (i, t, rgb) for a kept frame and None for a dropped one (so the caller sees progress).

def _iter_av(path, select, **open_kw):
    import av

    with av.open(path, **open_kw) as c:
        stream = c.streams.video[0]
        stream.thread_type = "AUTO"  # frame and slice threads inside FFmpeg
        for i, frame in enumerate(c.decode(stream)):
            t = frame.time
            yield (i, t, frame.to_ndarray(format="rgb24")) if select(i, t) else None


def _iter_cv2(path, select):
    import cv2

    cap = cv2.VideoCapture(path)
    try:
        i = 0
        while cap.grab():
            ms = cap.get(cv2.CAP_PROP_POS_MSEC)
            t = ms / 1e3 if ms > 0 or i == 0 else None
            if select(i, t):
                ok, bgr = cap.retrieve()
                if not ok:
                    return
                yield i, t, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            else:
                yield None
            i += 1
    finally:
        cap.release()


def _iter_imageio(path, select):
    import imageio.v3 as iio

    fps = None
    try:
        fps = iio.immeta(path).get("fps")
    except Exception:
        pass
    for i, img in enumerate(iio.imiter(path)):
        t = i / fps if fps else None
        if not select(i, t):
            yield None
            continue
        img = np.asarray(img)
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        yield i, t, np.ascontiguousarray(img[..., :3]).astype(np.uint8)


_ITERS = {"av": _iter_av, "cv2": _iter_cv2, "imageio": _iter_imageio}


# --------------------------------------------------------------------------- #
# A decoder in a background thread
# --------------------------------------------------------------------------- #

_END = object()


class BackgroundIterator:
    """Iterates ``iterable`` in a daemon thread; items wait in a queue of at most ``maxsize``.

    The producer blocks when the queue is full, so at most ``maxsize``
    decoded frames are held. An exception in the producer is raised by
    ``next()`` in the consumer; :meth:`close` (also on garbage collection of
    a generator that wraps this) stops the producer at its next item. Every
    wait is bounded (``poll`` s) so Ctrl-C reaches the consumer at once.
    """

    def __init__(self, iterable: Iterable, maxsize: int = 4, name: str = "regvggt-decode", poll: float = 0.1):
        if maxsize < 1:
            raise ValueError(f"BackgroundIterator: maxsize must be >= 1, got {maxsize}")
        self.queue: queue.Queue = queue.Queue(maxsize)
        self.maxsize, self.poll = maxsize, poll
        self._stop = threading.Event()
        self._it = iter(iterable)
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.thread.start()

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self.queue.put(item, timeout=self.poll)
                return True
            except queue.Full:
                continue
        return False

    def _run(self) -> None:
        try:
            for item in self._it:
                if not self._put(("item", item)):
                    break
            else:
                self._put(("end", _END))
        except BaseException as e:  # handed to the consumer
            self._put(("error", e))
        finally:
            close = getattr(self._it, "close", None)
            if close is not None:
                close()

    def __iter__(self):
        return self

    def __next__(self):
        while True:
            try:
                kind, value = self.queue.get(timeout=self.poll)
                break
            except queue.Empty:
                if not self.thread.is_alive() and self.queue.empty():
                    raise StopIteration from None
        if kind == "item":
            return value
        self._stop.set()
        if kind == "error":
            raise value
        raise StopIteration

    def close(self, timeout: float = 5.0) -> None:
        """Stop the producer and wait (at most ``timeout`` s) for its thread to end."""
        self._stop.set()
        self.thread.join(timeout)


def background(iterable: Iterable, maxsize: int = 4, name: str = "regvggt-decode") -> Iterator:
    """A generator over ``iterable`` decoded ahead in a :class:`BackgroundIterator`; closing it stops the thread."""
    bg = BackgroundIterator(iterable, maxsize, name)
    try:
        yield from bg
    finally:
        bg.close()


# --------------------------------------------------------------------------- #
# Live sources: a camera or a stream URL
# --------------------------------------------------------------------------- #

def is_live_spec(spec: str) -> bool:
    """A camera index (``0``), a device (``/dev/video0``) or a stream URL (``rtsp://...``, ``http(s)://...``)."""
    s = str(spec)
    return s.isdigit() or s.startswith("/dev/video") or s.lower().startswith(URL_SCHEMES)


def open_live(spec: str) -> Iterator[np.ndarray]:
    """Frames ``(H, W, 3)`` uint8 RGB of a camera or stream, as they come; raises :class:`InputError` if it won't open.

    A camera index goes to OpenCV when installed (portable), otherwise to
    PyAV (``v4l2`` on Linux, ``avfoundation`` on macOS); a device path and a
    URL to PyAV, then OpenCV.
    """
    backends = [b for b in video_backends() if b in ("av", "cv2")]
    if not backends:
        raise InputError(f"cannot open live source {spec}: pip install av  (or opencv-python)")
    if spec.isdigit():
        backends.sort(key=lambda b: b != "cv2")
    errors = []
    for b in backends:
        try:
            it = _open_live_av(spec) if b == "av" else _open_live_cv2(spec)
            first = next(it)
        except StopIteration:
            errors.append(f"{b}: no frame")
            continue
        except Exception as e:
            errors.append(f"{b}: {type(e).__name__}: {one_line(e)}")
            continue
        return _chain_first(first, it)
    raise InputError(f"cannot open live source {spec} ({'; '.join(errors)})")


def _chain_first(first, it):
    yield first
    yield from it


def _open_live_av(spec):
    kw = {"timeout": 10.0}
    if spec.lower().startswith(("rtsp://", "rtsps://")):
        kw["options"] = {"rtsp_transport": "tcp"}
    if spec.isdigit() or spec.startswith("/dev/video"):
        if sys.platform.startswith("linux"):
            spec, kw["format"] = (f"/dev/video{spec}" if spec.isdigit() else spec), "v4l2"
        elif sys.platform == "darwin":
            kw["format"] = "avfoundation"
        else:
            raise ValueError("camera indices need OpenCV on this system (pip install opencv-python)")
    for _, _, img in (f for f in _iter_av(spec, lambda i, t: True, **kw) if f is not None):
        yield img


def _open_live_cv2(spec):
    import cv2

    cap = cv2.VideoCapture(int(spec) if spec.isdigit() else spec)
    try:
        if not cap.isOpened():
            raise ValueError("OpenCV could not open it")
        while True:
            ok, bgr = cap.read()
            if not ok:
                return
            yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    finally:
        cap.release()


class LiveReader:
    """Reads ``frames`` in a daemon thread and keeps only the newest one that ``select`` keeps.

    :meth:`next` waits for a frame newer than the last one handed out and
    returns ``(index, wall-clock time.time() of capture, image)``; the
    frames captured meanwhile are dropped (:attr:`dropped` counts them).
    Raises :class:`StopIteration` when the source ends (or after
    :meth:`close`), and re-raises an error of the reader.
    """

    def __init__(self, frames: Iterable[np.ndarray], select: Callable[[int, float], bool] | None = None,
                 poll: float = 0.1, name: str = "regvggt-live"):
        self._frames, self._select = frames, select or (lambda i, t: True)
        self.poll = poll
        self._cond = threading.Condition()
        self._latest = None  # (index, t, image) not yet handed out
        self._done, self._error = False, None
        self._stop = threading.Event()
        self.captured = self.dropped = 0
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        it = iter(self._frames)
        try:
            for i, img in enumerate(it):
                t = time.time()
                if self._stop.is_set():
                    break
                self.captured = i + 1
                if not self._select(i, t):
                    continue
                with self._cond:
                    if self._latest is not None:
                        self.dropped += 1
                    self._latest = (i, t, img)
                    self._cond.notify_all()
        except BaseException as e:
            self._error = e
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()
            with self._cond:
                self._done = True
                self._cond.notify_all()

    def next(self) -> tuple[int, float, np.ndarray]:
        with self._cond:
            while self._latest is None:
                if self._done:
                    if self._error is not None:
                        raise self._error
                    raise StopIteration
                self._cond.wait(self.poll)
            item, self._latest = self._latest, None
            return item

    def __iter__(self):
        while True:
            try:
                yield self.next()
            except StopIteration:
                return

    def close(self, timeout: float = 5.0) -> None:
        """Stop reading (after the frame being read) and wait at most ``timeout`` s for the thread."""
        self._stop.set()
        self.thread.join(timeout)
