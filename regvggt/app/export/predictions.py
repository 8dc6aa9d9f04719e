"""``predictions/``: the model's per-frame arrays under VGGT's names, one ``.npy`` per array with a leading frame axis.

* ``extrinsic.npy`` ``(N, 3, 4)`` float32: world-to-camera ``[R | t]``, OpenCV axes (x right, y down, z forward);
* ``intrinsic.npy`` ``(N, 3, 3)`` float32: pinhole K, pixels of the preprocessed frame (top-left centre (0, 0));
* ``depth.npy`` ``(N, H, W)`` float32: z-depth along the optical axis (VGGT's has a trailing axis of 1);
* ``depth_conf.npy`` ``(N, H, W)`` float32: the depth head's confidence;
* ``world_points.npy`` ``(N, H, W, 3)`` float32: the point head's world points (not the depth unprojected);
* ``world_points_conf.npy`` ``(N, H, W)`` float32: the point head's confidence;
* ``timestamp.npy`` ``(N,)`` float64: the frame's timestamp, as in ``poses_tum.txt``.

Each file grows by one frame per :meth:`PredictionsWriter.add`: the frame
is appended, then the shape in the header is rewritten, so after every
frame (and after a crash) each file is a valid ``.npy`` of the frames done.
Memory stays one frame, whatever the length; :func:`load_predictions`
memory-maps them (``np.load(path, mmap_mode="r")`` does the same).
"""

from __future__ import annotations

import os
import struct

import numpy as np

from ..errors import InputError

ARRAYS = {"extrinsic": np.float32, "intrinsic": np.float32, "depth": np.float32, "depth_conf": np.float32,
          "world_points": np.float32, "world_points_conf": np.float32, "timestamp": np.float64}
_HEADER = 128  # bytes, magic included: room for any shape, a multiple of 64 as numpy aligns data


class GrowingNpy:
    """A ``.npy`` file of ``(n, *frame_shape)`` whose ``n`` grows by :meth:`append`; valid after every append."""

    def __init__(self, path: str, dtype, frame_shape: tuple):
        self.dtype, self.frame_shape, self.n = np.dtype(dtype), tuple(int(d) for d in frame_shape), 0
        self.f = open(path, "wb")
        self._write_header()
        self.f.flush()

    def _write_header(self) -> None:
        text = repr({"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False,
                     "shape": (self.n, *self.frame_shape)})
        body = text.ljust(_HEADER - 10 - 1) + "\n"  # numpy pads its own headers with spaces the same way
        self.f.seek(0)
        self.f.write(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(body)) + body.encode("latin1"))

    def append(self, a: np.ndarray) -> None:
        a = np.asarray(a, dtype=self.dtype)
        if a.shape != self.frame_shape:
            raise ValueError(f"frame {self.n}: shape {a.shape}, the file holds frames of {self.frame_shape}")
        self.f.seek(0, os.SEEK_END)
        self.f.write(np.ascontiguousarray(a).tobytes())
        self.n += 1
        self._write_header()  # after the data: a crash in between leaves the previous count, still valid
        self.f.flush()

    def close(self) -> None:
        self.f.close()


class PredictionsWriter:
    """``root/<name>.npy`` for every name of :data:`ARRAYS`, one frame per :meth:`add`."""

    def __init__(self, root: str):
        self.root = root
        os.makedirs(root, exist_ok=True)
        self.files: dict[str, GrowingNpy] = {}

    def add(self, frame) -> None:
        """Frame ``frame`` (an :class:`~regvggt.app.export.ExportFrame` carrying ``pred``)."""
        arrays = dict(frame.pred) | {"timestamp": np.float64(frame.timestamp)}
        if not self.files:
            for name, dtype in ARRAYS.items():
                self.files[name] = GrowingNpy(os.path.join(self.root, name + ".npy"), dtype, np.shape(arrays[name]))
        for name, f in self.files.items():
            f.append(arrays[name])

    def close(self) -> None:
        for f in self.files.values():
            f.close()


def load_predictions(path: str, mmap: bool = True) -> dict[str, np.ndarray]:
    """The arrays of ``path`` (a run's ``--out`` or its ``predictions/``), memory-mapped unless ``mmap=False``."""
    folder = os.path.join(path, "predictions") if os.path.isdir(os.path.join(path, "predictions")) else path
    missing = [n for n in ARRAYS if not os.path.isfile(os.path.join(folder, n + ".npy"))]
    if missing:
        raise InputError(f"{folder}: no {missing[0]}.npy (written by 'regvggt reconstruct --export predictions')")
    return {n: np.load(os.path.join(folder, n + ".npy"), mmap_mode="r" if mmap else None) for n in ARRAYS}
