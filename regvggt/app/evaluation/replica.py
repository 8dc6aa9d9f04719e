"""Tiny synthetic replicas of each dataset's on-disk layout, as :func:`open_dataset` reads them.

Random images, a gentle camera arc and a tilted-plane depth: enough to run
``regvggt eval run`` end to end (``regvggt eval make-replica``) and to test
the readers, never meaningful numbers. Each ``make_<dataset>(root, ...)``
writes under ``root`` and returns it.
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import require_pil
from ..metrics.trajectory import quat_to_rotmat, rotmat_to_quat

__all__ = ["REPLICAS", "make_replica", "make_tum", "make_scannet", "make_7scenes", "make_nrgbd", "make_bonn",
           "poses", "scene_depth", "write_rgb", "write_depth_png", "W", "H", "RW", "RH"]

W, H = 70, 56  # replica frames: preprocessed to 56x42 for the tiny model (17 tokens)
RW, RH = 640, 480  # 7-Scenes / NRGBD: the size their fixed focal lengths are for
BONN_SEQUENCES = ("balloon2", "crowd2", "crowd3", "person_tracking2", "synchronous")


def write_rgb(path, seed, w=W, h=H) -> None:
    arr = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    require_pil().fromarray(arr).save(path)


def write_depth_png(path, metres, scale) -> None:
    """16-bit PNG depth, ``scale`` units per metre (TUM / Bonn 5000, the others 1000)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    require_pil().fromarray(np.round(metres * scale).astype(np.uint16)).save(path)


def poses(n, seed=0) -> list[np.ndarray]:
    """n camera-to-world poses moving along a gentle arc."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        c2w = np.eye(4)
        c2w[:3, :3] = quat_to_rotmat([0.0, np.sin(0.02 * i), 0.0, np.cos(0.02 * i)])
        c2w[:3, 3] = [0.05 * i, 0.01 * np.sin(i), 0.002 * i] + 1e-4 * rng.standard_normal(3)
        out.append(c2w)
    return out


def scene_depth(i, w=W, h=H) -> np.ndarray:
    """A tilted plane with a bump: depth (h, w) in metres, one invalid corner."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64) * (W / w)
    d = 1.5 + 0.01 * u + 0.005 * v + 0.2 * np.exp(-((u - 35) ** 2 + (v - 28) ** 2) / 60) + 0.01 * i
    d[:5, :5] = 0.0
    return d


def _tum_line(t, c2w) -> str:
    q = rotmat_to_quat(c2w[:3, :3])
    return f"{t:.6f} " + " ".join(f"{v:.9f}" for v in (*c2w[:3, 3], *q)) + "\n"


def _mk(base, name) -> str:
    os.makedirs(base, exist_ok=True)
    return os.path.join(base, name)


def make_tum(root, names=("rgbd_dataset_freiburg3_walking_xyz",), n=8):
    for s, name in enumerate(names):
        base = os.path.join(root, name)
        trajectory = poses(n + 2, s)
        with open(_mk(base, "rgb.txt"), "w") as f:
            f.write("# color images\n# file: 'x.bag'\n# timestamp filename\n")
            for i in range(n):
                f.write(f"{100 + 0.1 * i:.6f} rgb/{100 + 0.1 * i:.6f}.png\n")
                write_rgb(os.path.join(base, "rgb", f"{100 + 0.1 * i:.6f}.png"), 10 * s + i)
        with open(os.path.join(base, "groundtruth.txt"), "w") as f:
            f.write("# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n")
            f.write(_tum_line(99.5, trajectory[-1]))  # no image near it: not associated
            for i in range(n):
                f.write(_tum_line(100 + 0.1 * i + 0.004, trajectory[i]))
    return root


def make_scannet(root, scene="scene0707_00", n=14):
    base = os.path.join(root, scene)
    for i, c2w in enumerate(poses(n)):
        write_rgb(os.path.join(base, "color", f"{i}.jpg"), i)
        write_depth_png(os.path.join(base, "depth", f"{i}.png"), np.full((H, W), 2.0), 1000)
        np.savetxt(_mk(os.path.join(base, "pose"), f"{i}.txt"), c2w)
    np.savetxt(_mk(os.path.join(base, "intrinsic"), "intrinsic_color.txt"), np.eye(4))
    return root


def make_7scenes(root, n=8):
    for scene, seqs in (("chess", (1, 2)), ("fire", (1,))):
        with open(_mk(os.path.join(root, scene), "TestSplit.txt"), "w") as f:
            f.write("".join(f"sequence{s}\n" for s in seqs[:1]))  # chess/seq-02 is not a test sequence
        for s in seqs:
            base = os.path.join(root, scene, f"seq-{s:02d}")
            for i, c2w in enumerate(poses(n, s)):
                write_rgb(os.path.join(base, f"frame-{i:06d}.color.png"), 100 * s + i, RW, RH)
                write_depth_png(os.path.join(base, f"frame-{i:06d}.depth.proj.png"), scene_depth(i, RW, RH), 1000)
                np.savetxt(os.path.join(base, f"frame-{i:06d}.pose.txt"), c2w)
    return root


def make_nrgbd(root, scene="breakfast_room", n=8, nan_at=3):
    """``nan_at``: the frame whose pose is ``nan`` (lost tracking, as in the real poses.txt); None for none."""
    base = os.path.join(root, scene)
    lines = []
    for i, c2w in enumerate(poses(n)):
        write_rgb(os.path.join(base, "images", f"img{i}.png"), i, RW, RH)
        write_depth_png(os.path.join(base, "depth", f"depth{i}.png"), scene_depth(i, RW, RH), 1000)
        gl = c2w.copy()
        gl[:, 1:3] *= -1  # NRGBD's poses are OpenGL's
        lines += ["nan nan nan nan\n"] * 4 if i == nan_at else [" ".join(f"{v:.9f}" for v in r) + "\n" for r in gl]
    with open(os.path.join(base, "poses.txt"), "w") as f:
        f.writelines(lines)
    return root


def make_bonn(root, seqs=BONN_SEQUENCES, n=34):
    """``n`` frames a sequence; the reader drops the first 30."""
    for s, name in enumerate(seqs):
        base = os.path.join(root, f"rgbd_bonn_{name}")
        for i in range(n):
            t = f"{1548266469.0 + 0.03 * i:.6f}"
            write_rgb(os.path.join(base, "rgb", f"{t}.png"), 50 * s + i)
            write_depth_png(os.path.join(base, "depth", f"{t}.png"), scene_depth(i), 5000)
        with open(os.path.join(base, "groundtruth.txt"), "w") as f:
            f.writelines(_tum_line(1548266469.0 + 0.03 * i, p) for i, p in enumerate(poses(n)))
    return root


# dataset -> (writer, frames a sequence by default, the fewest frames that leave the reader one)
REPLICAS = {
    "tum": (make_tum, 8, 1),
    "scannet": (make_scannet, 14, 3),
    "7scenes": (make_7scenes, 8, 1),
    "nrgbd": (make_nrgbd, 8, 1),
    "bonn": (make_bonn, 34, 31),
}


def make_replica(dataset: str, root, frames: int | None = None):
    """Write ``dataset``'s replica under ``root`` with ``frames`` frames a sequence (default: a few strides' worth)."""
    if dataset not in REPLICAS:
        raise ValueError(f"dataset must be one of {', '.join(REPLICAS)}, got {dataset!r}")
    make, default, least = REPLICAS[dataset]
    n = default if frames is None else frames
    if isinstance(n, bool) or not isinstance(n, int) or n < least:
        raise ValueError(f"{dataset} needs at least {least} frames a sequence, got {n!r}")
    return make(root, n=n)
