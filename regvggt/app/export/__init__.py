"""Exports of ``regvggt reconstruct`` for the next tool in the pipeline, written frame by frame.

Every writer here is a *sink*: ``add(frame)`` once per finished frame (an
:class:`ExportFrame`), ``close()`` at the end, however the run ended.

* ``ply``    -- ``points.ply`` (:mod:`regvggt.app.ply`), the default
* ``colmap`` -- ``colmap/sparse/0/{cameras,images,points3D}.{bin,txt}`` and the
  frames in ``colmap/images/`` (:mod:`.colmap`): the layout Gaussian-splatting
  trainers read (``train.py -s OUT/colmap``)
* ``glb``    -- ``scene.glb``, points and camera frustums in one glTF 2.0 binary (:mod:`.glb`)
* ``predictions`` -- ``predictions/*.npy``, the per-frame arrays under VGGT's names (:mod:`.predictions`)

:class:`~.viewdata.ViewDataWriter` (``view/NNNNNN.npz``, what ``regvggt
view`` shows) is written on every run. :class:`Exports` holds the sinks of
one run.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

EXPORT_FORMATS = ("ply", "colmap", "glb", "predictions")
DEFAULT_EXPORTS = ("ply",)
# what each format writes under --out (for run.json and --overwrite)
EXPORT_OUTPUTS = {"ply": "points.ply", "colmap": "colmap", "glb": "scene.glb", "predictions": "predictions"}


@dataclass
class ExportFrame:
    """One finished frame, as every sink receives it (numpy, float32 unless said).

    Attributes:
        index: 0-based position in processing order (the output frame number).
        name: the input frame's name (file path or ``"<video>#i"``).
        timestamp: its timestamp (seconds or frame index, as in ``poses_tum.txt``).
        image: ``(H, W, 3)`` uint8 RGB, the preprocessed frame the model saw.
        extrinsic: ``(3, 4)`` world-to-camera ``[R | t]``, OpenCV axes.
        intrinsic: ``(3, 3)`` pinhole matrix in pixels of ``image``.
        world_points: ``(H, W, 3)``; conf: ``(H, W)``: the cloud of ``--points`` (the point head's, or the
            depth unprojected with the depth head's confidence).
        xyz, rgb, pixels: the frame's selected points ``(n, 3)`` float32, ``(n, 3)``
            uint8 and the flat pixel index ``(n,)`` (``row * W + col``) of each.
        original: ``(H0, W0, 3)`` uint8, the decoded input frame (None: not kept).
        transform: ``(sx, sy, top)`` that took ``original`` to ``image``
            (:meth:`~regvggt.app.inputs.Preprocessor.transform`).
        keep: ``(H, W)`` bool, False where a background mask removes the pixel (None: none).
        pred: the model's raw arrays of the frame (``extrinsic``, ``intrinsic``, ``depth``,
            ``depth_conf``, ``world_points``, ``world_points_conf``), for the predictions export.
    """

    index: int
    name: str
    timestamp: float
    image: np.ndarray
    extrinsic: np.ndarray
    intrinsic: np.ndarray
    world_points: np.ndarray
    conf: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    pixels: np.ndarray
    original: np.ndarray | None = None
    transform: tuple[float, float, int] = (1.0, 1.0, 0)
    keep: np.ndarray | None = None
    pred: dict | None = None

    @property
    def size(self) -> tuple[int, int]:
        """``(W, H)`` of the preprocessed frame."""
        return int(self.image.shape[1]), int(self.image.shape[0])


def parse_exports(spec) -> tuple[str, ...]:
    """``"colmap,glb"`` (or a list of names) -> ``("colmap", "glb")``; unknown or empty names raise.

    Raises :class:`InputError` naming ``--export`` and the choices.
    """
    if spec is None:
        return DEFAULT_EXPORTS
    parts = spec.split(",") if isinstance(spec, str) else list(spec)
    names = [str(p).strip().lower() for p in parts]
    out = []
    for n in names:
        if n not in EXPORT_FORMATS:
            raise InputError(f"--export: unknown format {n!r} in {spec!r} (choose from {', '.join(EXPORT_FORMATS)}, "
                             "comma-separated)")
        if n not in out:
            out.append(n)
    return tuple(out)


class Exports:
    """The sinks of one run: the chosen ``formats``, the viewer's data, and any ``extra`` sinks.

    Args:
        out: the output folder.
        formats: names from :data:`EXPORT_FORMATS`.
        view_data: write ``view/NNNNNN.npz`` for ``regvggt view``.
        extra: more sinks (objects with ``add(frame)`` and ``close()``), e.g. a live viewer.
        colmap: keyword arguments of :class:`~.colmap.ColmapWriter` (``resolution``, ``camera``).
    """

    def __init__(self, out: str, formats=DEFAULT_EXPORTS, view_data: bool = True, extra=(), colmap=None):
        formats = parse_exports(formats)
        self.formats = formats
        self.points_count = 0  # points written per format (every format takes the same points)
        self.sinks = []
        try:
            for name in formats:
                self.sinks.append(_open_format(name, out, colmap or {}))
            if view_data:
                from .viewdata import ViewDataWriter

                self.sinks.append(ViewDataWriter(out))
        except BaseException:
            self.close()
            raise
        self.sinks.extend(extra)

    def add(self, frame: ExportFrame) -> None:
        """Frame ``frame`` into every sink."""
        for s in self.sinks:
            s.add(frame)
        self.points_count += len(frame.xyz)

    def close(self) -> None:
        """Close every sink (each one, even when an earlier one fails; the first error is raised)."""
        first = None
        for s in self.sinks:
            try:
                s.close()
            except Exception as e:  # noqa: PERF203 - each sink must get its close
                first = first or e
        if first is not None:
            raise first


class PlySink:
    """``points.ply`` through :class:`~regvggt.app.ply.PlyWriter` (valid after every frame)."""

    def __init__(self, path: str):
        from ..ply import PlyWriter

        self.writer = PlyWriter(path)

    def add(self, frame: ExportFrame) -> None:
        self.writer.append(frame.xyz, frame.rgb)

    def close(self) -> None:
        self.writer.close()


def _open_format(name: str, out: str, colmap: dict):
    path = os.path.join(out, EXPORT_OUTPUTS[name])
    if name == "ply":
        return PlySink(path)
    if name == "colmap":
        from .colmap import ColmapWriter

        return ColmapWriter(path, **colmap)
    if name == "predictions":
        from .predictions import PredictionsWriter

        return PredictionsWriter(path)
    from .glb import GlbWriter

    return GlbWriter(path)
