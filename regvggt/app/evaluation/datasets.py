"""Readers of the paper's evaluation datasets, in each one's published on-disk layout.

The layouts and frame selections follow the CUT3R / TTT3R / StreamVGGT
evaluation code (``datasets_preprocess/long_prepare_*.py``, ``eval/mv_recon/data.py``):

* ``tum`` -- TUM RGB-D (dynamics): ``SEQ/rgb.txt``, ``SEQ/groundtruth.txt`` (and the
  images they list); rgb and ground truth associated by timestamp (0.02 s), stride 1.
* ``scannet`` -- ScanNet as its SensReader exports it: ``SCENE/color/<i>.jpg``,
  ``SCENE/pose/<i>.txt`` (camera-to-world), ``depth/``, ``intrinsic/``; stride 3, and
  ``n // 3`` frames of an ``n``-frame scene (TTT3R's ``long_prepare_scannet.py``).
* ``7scenes`` -- ``SCENE/seq-XX/frame-XXXXXX.color.png``, ``.depth.proj.png`` (the
  depth registered to colour; required), ``.pose.txt``; the sequences of each scene's
  ``TestSplit.txt`` (every ``seq-*`` without one); stride 2.
* ``nrgbd`` -- Neural RGB-D: ``SCENE/images/img<i>.png``, ``SCENE/depth/depth<i>.png``,
  ``SCENE/poses.txt`` (4 rows per OpenGL camera-to-world pose; a ``nan`` one is the
  identity, as the reference loader reads it); stride 2.
* ``bonn`` -- Bonn RGB-D Dynamic: ``rgbd_bonn_<seq>/rgb/*.png``, ``depth/*.png`` (5000
  per metre), ``groundtruth.txt``; the first 30 frames dropped, stride 1.

A missing file raises :class:`~regvggt.app.errors.InputError` naming it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..errors import InputError
from ..inputs import natural_key
from ..metrics.trajectory import associate, quat_to_rotmat

__all__ = ["Frame", "Sequence", "EvalDataset", "DATASETS", "open_dataset", "read_depth"]


@dataclass
class Frame:
    """One frame: image path, camera-to-world pose (4, 4) float64 OpenCV (or the ``pose_file`` holding it,
    read when asked for), depth map path; a pose that is None or not finite is unknown."""

    image: str
    c2w: Optional[np.ndarray] = None
    depth: Optional[str] = None
    timestamp: float = 0.0
    pose_file: Optional[str] = None


@dataclass
class Sequence:
    """The frames of one sequence at the dataset's stride, in stream order.

    intrinsics: (3, 3) of the depth maps (None when unused); depth_scale:
    depth units per metre; depth_max: GT beyond it is invalid (None: no limit).
    """

    dataset: str
    name: str
    frames: list[Frame] = field(default_factory=list)
    intrinsics: Optional[np.ndarray] = None
    depth_scale: float = 1000.0
    depth_max: Optional[float] = None

    def __len__(self) -> int:
        return len(self.frames)

    def check(self, count: int, depth: bool) -> None:
        """Raise InputError naming the first missing file of the first ``count`` frames."""
        for f in self.frames[:count]:
            for path in (f.image, f.depth if depth else None, f.pose_file):
                if path is not None and not os.path.isfile(path):
                    raise InputError(f"{self.dataset} sequence {self.name}: missing file {path}")
            if depth and f.depth is None:
                raise InputError(f"{self.dataset} sequence {self.name}: no depth map for {f.image}")

    def c2w(self, i: int) -> np.ndarray:
        """Camera-to-world pose (4, 4) of frame ``i``; NaN where unknown."""
        f = self.frames[i]
        if f.c2w is None and f.pose_file is not None:
            try:
                f.c2w = np.loadtxt(f.pose_file, dtype=np.float64).reshape(4, 4)
            except OSError:
                raise InputError(f"{self.dataset} sequence {self.name}: missing file {f.pose_file}") from None
            except ValueError as e:
                raise InputError(f"{self.dataset} sequence {self.name}: {f.pose_file} is not a 4x4 pose ({e})") from None
        return np.full((4, 4), np.nan) if f.c2w is None else f.c2w

    def depth(self, i: int) -> np.ndarray:
        """Depth of frame ``i`` in metres, (H, W) float64; 0 where invalid."""
        d = read_depth(self.frames[i].depth) / self.depth_scale
        d[~np.isfinite(d)] = 0.0
        if self.depth_max is not None:
            d[d > self.depth_max] = 0.0
        d[d < 1e-3] = 0.0
        return d

    def world_points(self, i: int, grid=None) -> tuple[np.ndarray, np.ndarray]:
        """GT points of frame ``i`` from depth, intrinsics and pose: ``(H, W, 3)`` world, ``(H, W)`` valid;
        on the depth's grid, or on the model's (``grid``: a :class:`~.preprocess.CropRescale`, whose K it uses)."""
        d = self.depth(i)
        k = self.intrinsics if grid is None else grid.K
        if k is None:
            raise ValueError(f"{self.dataset} has no intrinsics for GT points")
        if grid is not None:
            d = grid.depth(d)
        c2w = self.c2w(i)
        h, w = d.shape
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        cam = np.stack(((u - k[0, 2]) * d / k[0, 0], (v - k[1, 2]) * d / k[1, 1], d), axis=-1)
        valid = d > 0
        if not np.isfinite(c2w).all():
            return np.full_like(cam, np.nan), np.zeros_like(valid)
        pts = cam @ c2w[:3, :3].T + c2w[:3, 3]
        return pts, valid & np.isfinite(pts).all(-1)


def read_depth(path: str) -> np.ndarray:
    """A 16-bit depth PNG as (H, W) float64 raw units."""
    from ..errors import require_pil

    Image = require_pil()
    try:
        with Image.open(path) as im:
            return np.asarray(im, dtype=np.float64)
    except FileNotFoundError:
        raise InputError(f"missing depth map {path}") from None
    except Exception as e:  # Pillow raises many types for broken files
        raise InputError(f"cannot read depth map {path}: {type(e).__name__}: {e}") from None


def _need(path: str, what: str) -> str:
    if not os.path.exists(path):
        raise InputError(f"{what}: missing {path}")
    return path


def _subdirs(root: str) -> list[str]:
    return sorted((d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d))), key=natural_key)


def _read_rows(path: str, what: str) -> list[list[str]]:
    """Whitespace/comma rows of a text file, ``#`` comments skipped."""
    with open(_need(path, what), encoding="utf-8") as f:
        rows = [ln.replace(",", " ").split() for ln in f]
    return [r for r in rows if r and not r[0].startswith("#")]


def _pose_from_tum(values) -> np.ndarray:
    """``tx ty tz qx qy qz qw`` -> (4, 4) camera-to-world."""
    t = np.asarray(values[:3], dtype=np.float64)
    c2w = np.eye(4)
    c2w[:3, :3] = quat_to_rotmat(np.asarray(values[3:7], dtype=np.float64))
    c2w[:3, 3] = t
    return c2w


class EvalDataset:
    """A dataset on disk: its task, the paper's stride and sequence lengths, and its sequences.

    Subclasses set ``name``, ``task`` (``pose``, ``recon`` or ``depth``),
    ``stride``, ``lengths`` and implement ``_names`` and ``_load``. The model input
    of each task is its reference harness's (:mod:`.preprocess`).
    """

    name = ""
    title = ""
    task = ""
    stride = 1
    lengths: tuple[int, ...] = ()
    skip = 0  # frames dropped at the start of every sequence

    def __init__(self, root: str, stride: Optional[int] = None, sequences: Optional[list[str]] = None):
        if not os.path.isdir(root):
            raise InputError(f"{self.name} dataset root not found: {root}")
        if stride is not None and stride < 1:
            raise InputError(f"stride must be >= 1, got {stride}")
        self.root = root
        self.stride = self.stride if stride is None else stride
        names = self._names()
        if sequences:
            unknown = [s for s in sequences if s not in names]
            if unknown:
                raise InputError(f"{self.name}: no sequence {', '.join(unknown)} in {root} "
                                 f"(found: {', '.join(names) or 'none'})")
            names = list(sequences)
        if not names:
            raise InputError(f"{self.name}: no sequence found in {root} ({self.layout})")
        self.sequence_names = names

    layout = ""

    def _names(self) -> list[str]:
        raise NotImplementedError

    def _load(self, name: str) -> Sequence:
        raise NotImplementedError

    def sequences(self):
        """Each sequence (frames at the stride, after ``skip``), read when reached."""
        for name in self.sequence_names:
            seq = self._load(name)
            seq.frames = seq.frames[self.skip:][:: self.stride]
            yield seq

    def __repr__(self) -> str:
        return f"{type(self).__name__}(root={self.root!r}, stride={self.stride}, sequences={len(self.sequence_names)})"


class TumDynamics(EvalDataset):
    name, title, task, stride = "tum", "TUM RGB-D dynamics", "pose", 1
    lengths = (50, 100, 150, 200, 300, 400, 500, 600, 700, 800, 900, 1000)
    layout = "SEQ/rgb.txt + SEQ/groundtruth.txt per sequence"

    def _names(self):
        return [d for d in _subdirs(self.root) if os.path.isfile(os.path.join(self.root, d, "rgb.txt"))]

    def _load(self, name):
        base = os.path.join(self.root, name)
        what = f"tum sequence {name}"
        rgb = _read_rows(os.path.join(base, "rgb.txt"), what)
        gt = _read_rows(os.path.join(base, "groundtruth.txt"), what)
        if not rgb or not gt:
            raise InputError(f"{what}: rgb.txt or groundtruth.txt lists nothing")
        t_rgb = np.array([float(r[0]) for r in rgb])
        t_gt = np.array([float(r[0]) for r in gt])
        i_rgb, i_gt = associate(t_rgb, t_gt, max_diff=0.02)
        frames = [Frame(os.path.join(base, rgb[i][1]), _pose_from_tum(gt[j][1:8]), None, float(t_rgb[i]))
                  for i, j in zip(i_rgb, i_gt)]
        return Sequence(self.name, name, frames)


class ScanNet(EvalDataset):
    name, title, task, stride = "scannet", "ScanNet", "pose", 3
    lengths = (50, 90, 100, 150, 200, 250, 300, 350, 400, 450, 500, 550, 600, 650, 700, 750, 800, 850, 900, 950, 1000)
    layout = "SCENE/color/<i>.jpg and SCENE/pose/<i>.txt per scene"

    def _names(self):
        return [d for d in _subdirs(self.root) if os.path.isdir(os.path.join(self.root, d, "color"))]

    def _load(self, name):
        base = os.path.join(self.root, name)
        color = os.path.join(base, "color")
        _need(os.path.join(base, "pose"), f"scannet scene {name}")
        files = {os.path.splitext(n)[0]: n for n in os.listdir(color) if n.lower().endswith((".jpg", ".png"))}
        ids = sorted(files, key=natural_key)
        frames = [Frame(os.path.join(color, files[i]), None, os.path.join(base, "depth", i + ".png"), float(k),
                        os.path.join(base, "pose", i + ".txt")) for k, i in enumerate(ids)]
        return Sequence(self.name, name, frames)

    def sequences(self):
        for name in self.sequence_names:
            seq = self._load(name)
            # as the reference's preparation: n // stride frames (a short last stride is left out)
            seq.frames = seq.frames[: len(seq.frames) // self.stride * self.stride: self.stride]
            yield seq


class SevenScenes(EvalDataset):
    name, title, task, stride = "7scenes", "7-Scenes", "recon", 2
    lengths = (50, 100, 150, 200, 250, 300)
    layout = "SCENE/seq-XX/frame-XXXXXX.color.png, .depth(.proj).png, .pose.txt"
    intrinsics = np.array([[525.0, 0, 320.0], [0, 525.0, 240.0], [0, 0, 1]])  # registered (SimpleRecon) depth

    def _names(self):
        names = []
        for scene in _subdirs(self.root):
            split = os.path.join(self.root, scene, "TestSplit.txt")
            if os.path.isfile(split):
                with open(split, encoding="utf-8") as f:
                    nums = ["".join(c for c in ln if c.isdigit()) for ln in f if ln.strip()]
                names += [f"{scene}/seq-{n.zfill(2)}" for n in nums if n]
            else:
                names += [f"{scene}/{d}" for d in _subdirs(os.path.join(self.root, scene)) if d.startswith("seq-")]
        return names

    def _load(self, name):
        base = _need(os.path.join(self.root, name), f"7scenes sequence {name}")
        count = len([n for n in os.listdir(base) if n.endswith(".color.png")])
        frames = []
        for i in range(count):
            stem = os.path.join(base, f"frame-{i:06d}")
            frames.append(Frame(stem + ".color.png", None, stem + ".depth.proj.png", float(i), stem + ".pose.txt"))
        missing = [f.depth for f in frames if not os.path.isfile(f.depth)]
        if missing:  # the raw .depth.png is registered to the depth camera, not the colour one: not a substitute
            raise InputError(f"7scenes sequence {name}: {len(missing)} of {count} frames have no .depth.proj.png "
                             f"(the depth registered to colour, e.g. {missing[0]})")
        return Sequence(self.name, name, frames, self.intrinsics, 1000.0, 10.0)


class NRGBD(EvalDataset):
    name, title, task, stride = "nrgbd", "Neural RGB-D", "recon", 2
    lengths = (50, 100, 150, 200, 250, 300)
    layout = "SCENE/images/img<i>.png, SCENE/depth/depth<i>.png, SCENE/poses.txt"
    intrinsics = np.array([[554.2562584220408, 0, 320.0], [0, 554.2562584220408, 240.0], [0, 0, 1]])

    def _names(self):
        return [d for d in _subdirs(self.root) if os.path.isdir(os.path.join(self.root, d, "images"))]

    def _load(self, name):
        base = os.path.join(self.root, name)
        what = f"nrgbd scene {name}"
        count = len(os.listdir(os.path.join(base, "images")))
        with open(_need(os.path.join(base, "poses.txt"), what), encoding="utf-8") as f:
            lines = [ln for ln in f if ln.strip()]
        poses = []
        for i in range(0, len(lines) - 3, 4):
            if "nan" in lines[i].lower():  # the reference's identity, flipped as the others: its points are kept
                c2w = np.eye(4)
            else:
                c2w = np.array([[float(x) for x in ln.split()] for ln in lines[i: i + 4]])
            c2w[:, 1:3] *= -1.0  # OpenGL -> OpenCV camera axes
            poses.append(c2w)
        if len(poses) < count:
            raise InputError(f"{what}: poses.txt holds {len(poses)} poses for {count} images")
        frames = [Frame(os.path.join(base, "images", f"img{i}.png"), poses[i],
                        os.path.join(base, "depth", f"depth{i}.png"), float(i)) for i in range(count)]
        return Sequence(self.name, name, frames, self.intrinsics, 1000.0, 10.0)

    def sequences(self):
        for name in self.sequence_names:
            seq = self._load(name)
            # as the reference loader: the stride never exceeds half the sequence
            seq.frames = seq.frames[:: max(1, min(self.stride, len(seq.frames) // 2))]
            yield seq


class Bonn(EvalDataset):
    name, title, task, stride, skip = "bonn", "Bonn RGB-D Dynamic", "depth", 1, 30
    lengths = (50, 100, 150, 200, 250, 300, 350, 400, 450, 500)
    layout = "rgbd_bonn_<seq>/rgb/*.png and depth/*.png per sequence"
    default_sequences = ("balloon2", "crowd2", "crowd3", "person_tracking2", "synchronous")

    def __init__(self, root, stride=None, sequences=None):
        self._explicit = bool(sequences)
        super().__init__(root, stride, sequences)

    def _names(self):
        found = [d[len("rgbd_bonn_"):] for d in _subdirs(self.root) if d.startswith("rgbd_bonn_")]
        if self._explicit or not found:
            return found
        missing = [s for s in self.default_sequences if s not in found]
        if missing:
            raise InputError(
                f"bonn: the evaluation's sequences {', '.join('rgbd_bonn_' + s for s in missing)} are missing in "
                f"{self.root} (name the sequences to use to evaluate others)"
            )
        return list(self.default_sequences)

    def _load(self, name):
        base = os.path.join(self.root, f"rgbd_bonn_{name}")
        what = f"bonn sequence {name}"
        rgb_dir, depth_dir = _need(os.path.join(base, "rgb"), what), _need(os.path.join(base, "depth"), what)
        rgb = sorted(n for n in os.listdir(rgb_dir) if n.endswith(".png"))
        depth = sorted(n for n in os.listdir(depth_dir) if n.endswith(".png"))
        n = min(len(rgb), len(depth))
        frames = [Frame(os.path.join(rgb_dir, rgb[i]), None, os.path.join(depth_dir, depth[i]), float(i))
                  for i in range(n)]
        return Sequence(self.name, name, frames, None, 5000.0, None)


DATASETS = {c.name: c for c in (TumDynamics, ScanNet, SevenScenes, NRGBD, Bonn)}


def open_dataset(name: str, root: str, stride: Optional[int] = None, sequences: Optional[list[str]] = None):
    """The reader of dataset ``name`` (one of :data:`DATASETS`) over ``root``."""
    if name not in DATASETS:
        raise InputError(f"unknown dataset {name!r}; choose from {', '.join(DATASETS)}")
    return DATASETS[name](root, stride, sequences)
