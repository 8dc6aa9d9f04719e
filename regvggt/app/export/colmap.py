"""A COLMAP sparse model of the reconstruction, streamed frame by frame, and a reader of its binary files.

Layout (what Gaussian-splatting trainers read: ``train.py -s OUT/colmap``)::

    OUT/colmap/images/NNNNNN.jpg                 the input frames at their own size (or the model's frames)
    OUT/colmap/sparse/0/cameras.bin  .txt        one PINHOLE camera per frame, or one shared (pixels of those images)
    OUT/colmap/sparse/0/images.bin   .txt        world-to-camera pose (qw qx qy qz, tx ty tz) + 2D observations
    OUT/colmap/sparse/0/points3D.bin .txt        xyz, rgb, reprojection error, track (image_id, point2D_idx)

Formats as COLMAP's ``reconstruction_io_{binary,text}.cc`` read them (little
endian; ``camera_t``/``image_t``/``point2D_t`` uint32, ``point3D_t``
uint64). Camera ``k + 1`` belongs to image ``k + 1`` = output frame ``k``.
COLMAP puts the centre of the top-left pixel at (0.5, 0.5), OpenCV (and
``intrinsics.txt``) at (0, 0): the principal point is written as
``(cx + 0.5, cy + 0.5)``, focal lengths as they are. At the original
resolution both are carried back through the preprocessing's resize by
``(sx, sy)`` and crop of ``top`` rows: ``fx / sx``, ``fy / sy``,
``(cx + 0.5) / sx``, ``(cy + top + 0.5) / sy``. Each point is observed
once, in the frame it came from, at that pixel's centre ``(col + 0.5, row +
0.5)`` (at the original resolution ``((col + 0.5) / sx, (row + 0.5 + top) /
sy)``); its error is the distance in pixels between that observation and
the point projected by the frame's camera (-1 when the point is behind the
camera). A camera
COLMAP cannot hold (a focal length that is not finite and positive, a pose
that is not finite, as a random-weight model predicts) is written with
``fx = fy`` (or a 60 degree field of view) and an identity pose, with a
warning. No
``rigs``/``frames`` files: COLMAP reads such a model as one rig per camera.
The counts at the head of every file are rewritten after each frame, so a
run that stops early leaves a readable model.
"""

from __future__ import annotations

import math
import os
import struct

import numpy as np

from ..errors import InputError, require_pil, warn
from ..metrics.trajectory import rotmat_to_quat

PINHOLE = 1  # COLMAP's model id; params fx, fy, cx, cy
INVALID_POINT3D = 2**64 - 1

_CAMERA = struct.Struct("<IiQQdddd")
_IMAGE_HEAD = struct.Struct("<I4d3dI")
_OBS = np.dtype([("xy", "<f8", 2), ("point3D_id", "<u8")])
_POINT = np.dtype([("id", "<u8"), ("xyz", "<f8", 3), ("rgb", "u1", 3), ("error", "<f8"), ("track_length", "<u8"),
                   ("image_id", "<u4"), ("point2D_idx", "<u4")])

_TEXT_HEADERS = {
    "cameras.txt": "# Camera list with one line of data per camera:\n"
                   "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n# Number of cameras: {}\n",
    "images.txt": "# Image list with two lines of data per image:\n"
                  "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
                  "#   POINTS2D[] as (X, Y, POINT3D_ID)\n# Number of images: {}\n",
    "points3D.txt": "# 3D point list with one line of data per point:\n"
                    "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
                    "# Number of points: {}, mean track length: 1\n",
}
_COUNT_WIDTH = 12


class _Counted:
    """A file with an item count at a fixed place near its start, rewritten (and flushed) on every update."""

    def __init__(self, path: str, binary: bool, header: str = ""):
        self.f = open(path, "wb")
        self.binary, self.count = binary, 0
        if binary:
            self._pos = 0
            self.f.write(struct.pack("<Q", 0))
        else:
            before, after = header.split("{}")
            self.f.write(before.encode())
            self._pos = self.f.tell()
            self.f.write((self._field() + after).encode())
        self.f.flush()

    def _field(self) -> str:
        return str(self.count).ljust(_COUNT_WIDTH)

    def write(self, data: bytes, n: int) -> None:
        self.f.seek(0, os.SEEK_END)
        self.f.write(data)
        self.count += n
        self.f.seek(self._pos)
        self.f.write(struct.pack("<Q", self.count) if self.binary else self._field().encode())
        self.f.flush()

    def close(self) -> None:
        if not self.f.closed:
            self.f.close()


def _g(x) -> str:
    return repr(float(x))


def pinhole_params(intrinsic: np.ndarray) -> tuple[float, float, float, float]:
    """``(3, 3)`` K -> COLMAP PINHOLE ``(fx, fy, cx, cy)``."""
    k = np.asarray(intrinsic, dtype=np.float64)
    return float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])


def valid_camera(intrinsic: np.ndarray, extrinsic: np.ndarray, size: tuple[int, int]) -> tuple[tuple, np.ndarray, str]:
    """``(fx, fy, cx, cy)`` (OpenCV pixels), ``(3, 4)`` pose, and what was replaced (``""`` if nothing) so COLMAP
    can read the camera."""
    fx, fy, cx, cy = pinhole_params(intrinsic)
    w, h = size
    ok = [math.isfinite(f) and f > 0 for f in (fx, fy)]
    fixed = []
    if not all(ok):
        f = fx if ok[0] else fy if ok[1] else (w / 2) / math.tan(math.radians(30))
        fixed.append(f"focal lengths fx = {fx:g}, fy = {fy:g} -> {f:g}")
        fx, fy = (fx if ok[0] else f), (fy if ok[1] else f)
    if not (math.isfinite(cx) and math.isfinite(cy)):
        fixed.append(f"principal point ({cx:g}, {cy:g}) -> the image centre")
        cx, cy = (w - 1) / 2, (h - 1) / 2
    ext = np.asarray(extrinsic, dtype=np.float64)
    if not np.isfinite(ext).all():
        fixed.append("a pose that is not finite -> identity")
        ext = np.eye(4)[:3]
    return (fx, fy, cx, cy), ext, "; ".join(fixed)


def colmap_qvec(rotation: np.ndarray) -> np.ndarray:
    """``(3, 3)`` world-to-camera rotation -> COLMAP's ``(qw, qx, qy, qz)`` (w >= 0)."""
    x, y, z, w = rotmat_to_quat(rotation)
    return np.array([w, x, y, z])


def reprojection_error(xyz: np.ndarray, extrinsic: np.ndarray, intrinsic: np.ndarray,
                       xy: np.ndarray) -> np.ndarray:
    """Pixel distance between ``xyz (n, 3)`` projected by ``K [R | t]`` and ``xy (n, 2)``; -1 behind the camera."""
    e = np.asarray(extrinsic, dtype=np.float64)
    cam = np.asarray(xyz, dtype=np.float64) @ e[:3, :3].T + e[:3, 3]
    z = cam[:, 2]
    err = np.full(len(cam), -1.0)
    front = z > 1e-12
    if front.any():
        uvw = cam[front] @ np.asarray(intrinsic, dtype=np.float64).T
        err[front] = np.linalg.norm(uvw[:, :2] / uvw[:, 2:3] - xy[front], axis=1)
    return err


COLMAP_RESOLUTIONS = ("original", "model")
COLMAP_CAMERAS = ("per-frame", "shared")


class ColmapWriter:
    """``root/images`` + ``root/sparse/0`` (binary and text), one frame per :meth:`add`.

    Args:
        root: the model's folder (``OUT/colmap``).
        image_ext: ``".jpg"`` (quality 95, no chroma subsampling) or ``".png"`` for the frames in ``images/``.
        resolution: ``"original"``: the decoded input frames at their own size, cameras and observations
            mapped onto them (:func:`~regvggt.app.intrinsics.to_original`); a frame without its original
            is written as the model saw it. ``"model"``: the preprocessed frames and their cameras.
        camera: ``"per-frame"``: camera ``k + 1`` for frame ``k``; ``"shared"``: one camera per image size
            (one for a video), the median of its frames' ``fx, fy, cx, cy``, rewritten after each frame.
    """

    def __init__(self, root: str, image_ext: str = ".jpg", resolution: str = "original", camera: str = "per-frame"):
        if image_ext not in (".jpg", ".png"):
            raise ValueError(f"ColmapWriter: image_ext must be '.jpg' or '.png', got {image_ext!r}")
        if resolution not in COLMAP_RESOLUTIONS:
            raise ValueError(f"ColmapWriter: resolution must be one of {COLMAP_RESOLUTIONS}, got {resolution!r}")
        if camera not in COLMAP_CAMERAS:
            raise ValueError(f"ColmapWriter: camera must be one of {COLMAP_CAMERAS}, got {camera!r}")
        self.root, self.image_ext, self.resolution, self.shared = root, image_ext, resolution, camera == "shared"
        self.images_dir = os.path.join(root, "images")
        self.sparse_dir = os.path.join(root, "sparse", "0")
        os.makedirs(self.images_dir, exist_ok=True)
        os.makedirs(self.sparse_dir, exist_ok=True)
        self.next_point_id = 1
        self.fixed_warned = False
        self.shared_params = {}  # (W, H) -> (camera id, [per-frame (fx, fy, cx, cy)])
        self.files = {}
        names = ("images", "points3D") if self.shared else ("cameras", "images", "points3D")
        for name in names:
            self.files[name + ".bin"] = _Counted(os.path.join(self.sparse_dir, name + ".bin"), True)
            txt = name + ".txt"
            self.files[txt] = _Counted(os.path.join(self.sparse_dir, txt), False, _TEXT_HEADERS[txt])
        if self.shared:
            self._write_shared_cameras()

    def add(self, frame) -> None:
        """Frame ``frame`` (an :class:`~regvggt.app.export.ExportFrame`): its image, camera, pose and points."""
        from ..writers import atomic_open

        Image = require_pil()
        k = frame.index
        image_id = k + 1
        name = f"{k:06d}{self.image_ext}"
        original = self.resolution == "original" and frame.original is not None
        image = frame.original if original else frame.image
        sx, sy, top = frame.transform if original else (1.0, 1.0, 0)
        h, w = image.shape[:2]
        opts = {"quality": 95, "subsampling": 0} if self.image_ext == ".jpg" else {}
        with atomic_open(os.path.join(self.images_dir, name)) as f:  # a kill mid-write leaves no half image
            Image.fromarray(np.ascontiguousarray(image)).save(f, format="JPEG" if self.image_ext == ".jpg" else "PNG",
                                                             **opts)

        (fx, fy, cx, cy), ext, fixed = valid_camera(frame.intrinsic, frame.extrinsic, frame.size)
        if fixed and not self.fixed_warned:
            warn(f"COLMAP export, frame {k}: {fixed} (a camera COLMAP can read; said once)")
            self.fixed_warned = True
        # onto the written image, in COLMAP pixels (top-left pixel centre at (0.5, 0.5))
        fx, fy, cx, cy = fx / sx, fy / sy, (cx + 0.5) / sx, (cy + top + 0.5) / sy
        if self.shared:
            camera_id = self._share((w, h), (fx, fy, cx, cy))
        else:
            camera_id = image_id
            self.files["cameras.bin"].write(_CAMERA.pack(camera_id, PINHOLE, w, h, fx, fy, cx, cy), 1)
            self.files["cameras.txt"].write(
                f"{camera_id} PINHOLE {w} {h} {_g(fx)} {_g(fy)} {_g(cx)} {_g(cy)}\n".encode(), 1)

        q, t = colmap_qvec(ext[:3, :3]), ext[:3, 3]
        n = len(frame.xyz)
        pix = np.asarray(frame.pixels, dtype=np.int64)
        fw = frame.size[0]
        xy = np.stack([(pix % fw + 0.5) / sx, (pix // fw + 0.5 + top) / sy], 1).astype(np.float64)
        ids = np.arange(self.next_point_id, self.next_point_id + n, dtype=np.uint64)
        self.next_point_id += n

        obs = np.empty(n, _OBS)
        obs["xy"], obs["point3D_id"] = xy, ids
        head = _IMAGE_HEAD.pack(image_id, *q, *t, camera_id) + name.encode() + b"\0" + struct.pack("<Q", n)
        self.files["images.bin"].write(head + obs.tobytes(), 1)
        line2 = " ".join(f"{_g(a)} {_g(b)} {i}" for (a, b), i in zip(xy, ids.tolist()))
        self.files["images.txt"].write(
            (f"{image_id} {' '.join(_g(v) for v in q)} {' '.join(_g(v) for v in t)} {camera_id} {name}\n"
             f"{line2}\n").encode(), 1)

        pts = np.empty(n, _POINT)
        pts["id"], pts["xyz"], pts["rgb"] = ids, frame.xyz, frame.rgb
        k_used = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])  # the frame's own camera, also when shared
        pts["error"] = reprojection_error(frame.xyz, ext, k_used, xy)
        pts["track_length"], pts["image_id"] = 1, image_id
        pts["point2D_idx"] = np.arange(n, dtype=np.uint32)
        self.files["points3D.bin"].write(pts.tobytes(), n)
        xyz = pts["xyz"]
        self.files["points3D.txt"].write("".join(
            f"{pid} {_g(p[0])} {_g(p[1])} {_g(p[2])} {c[0]} {c[1]} {c[2]} {_g(er)} {image_id} {j}\n"
            for j, (pid, p, c, er) in enumerate(zip(ids.tolist(), xyz, pts["rgb"].tolist(), pts["error"]))
        ).encode(), n)

    def _share(self, size: tuple[int, int], params: tuple) -> int:
        """The shared camera of ``size``'s images, now also holding ``params``; the camera files rewritten."""
        cid, seen = self.shared_params.setdefault(size, (len(self.shared_params) + 1, []))
        seen.append(params)
        self._write_shared_cameras()
        return cid

    def _write_shared_cameras(self) -> None:
        from ..writers import atomic_open

        cams = [(cid, w, h, *np.median(np.array(seen), axis=0)) for (w, h), (cid, seen) in self.shared_params.items()]
        with atomic_open(os.path.join(self.sparse_dir, "cameras.bin")) as f:
            f.write(struct.pack("<Q", len(cams)) + b"".join(_CAMERA.pack(c[0], PINHOLE, *c[1:]) for c in cams))
        with atomic_open(os.path.join(self.sparse_dir, "cameras.txt")) as f:
            f.write(_TEXT_HEADERS["cameras.txt"].format(len(cams)).encode() + "".join(
                f"{c[0]} PINHOLE {c[1]} {c[2]} {' '.join(_g(v) for v in c[3:])}\n" for c in cams).encode())

    def close(self) -> None:
        for f in self.files.values():
            f.close()


# --------------------------------------------------------------------------- #
# Reading the binary model back
# --------------------------------------------------------------------------- #

def read_colmap_binary(folder: str) -> dict:
    """Read ``cameras.bin``, ``images.bin``, ``points3D.bin`` of ``folder`` (any COLMAP model, PINHOLE-type ids).

    Returns:
        ``{"cameras": {id: {"model_id", "width", "height", "params"}},
        "images": {id: {"qvec" (4,), "tvec" (3,), "camera_id", "name", "xy" (n, 2), "point3D_ids" (n,)}},
        "points3D": {id: {"xyz" (3,), "rgb" (3,), "error", "track" [(image_id, point2D_idx), ...]}}}``.
    Raises :class:`InputError` for a missing or truncated file.
    """
    n_params = {0: 3, 1: 4, 2: 4, 3: 5, 4: 8, 5: 8, 6: 12, 7: 5, 8: 4, 9: 5, 10: 12}
    data = {}
    for name in ("cameras", "images", "points3D"):
        path = os.path.join(folder, name + ".bin")
        if not os.path.isfile(path):
            raise InputError(f"not found: {path}")
        with open(path, "rb") as f:
            data[name] = f.read()
    try:
        return {"cameras": _read_cameras(data["cameras"], n_params), "images": _read_images(data["images"]),
                "points3D": _read_points(data["points3D"])}
    except (struct.error, ValueError, KeyError) as e:
        raise InputError(f"{folder}: malformed COLMAP binary model ({e})") from None


def _read_cameras(buf: bytes, n_params: dict) -> dict:
    (n,), off, out = struct.unpack_from("<Q", buf, 0), 8, {}
    for _ in range(n):
        cid, model, w, h = struct.unpack_from("<IiQQ", buf, off)
        off += 24
        k = n_params[model]
        params = np.frombuffer(buf, "<f8", k, off).copy()
        off += 8 * k
        out[cid] = {"model_id": model, "width": w, "height": h, "params": params}
    return out


def _read_images(buf: bytes) -> dict:
    (n,), off, out = struct.unpack_from("<Q", buf, 0), 8, {}
    for _ in range(n):
        iid, qw, qx, qy, qz, tx, ty, tz, cid = _IMAGE_HEAD.unpack_from(buf, off)
        off += _IMAGE_HEAD.size
        end = buf.index(b"\0", off)
        name = buf[off:end].decode()
        off = end + 1
        (m,) = struct.unpack_from("<Q", buf, off)
        off += 8
        obs = np.frombuffer(buf, _OBS, m, off)
        off += _OBS.itemsize * m
        out[iid] = {"qvec": np.array([qw, qx, qy, qz]), "tvec": np.array([tx, ty, tz]), "camera_id": cid,
                    "name": name, "xy": obs["xy"].copy(), "point3D_ids": obs["point3D_id"].copy()}
    return out


def _read_points(buf: bytes) -> dict:
    (n,), off, out = struct.unpack_from("<Q", buf, 0), 8, {}
    head = np.dtype([("id", "<u8"), ("xyz", "<f8", 3), ("rgb", "u1", 3), ("error", "<f8"), ("track_length", "<u8")])
    for _ in range(n):
        p = np.frombuffer(buf, head, 1, off)[0]
        off += head.itemsize
        m = int(p["track_length"])
        track = np.frombuffer(buf, "<u4", 2 * m, off).reshape(m, 2)
        off += 8 * m
        out[int(p["id"])] = {"xyz": p["xyz"].copy(), "rgb": p["rgb"].copy(), "error": float(p["error"]),
                             "track": [tuple(map(int, t)) for t in track]}
    if off != len(buf):
        raise ValueError(f"{len(buf) - off} trailing bytes in points3D.bin")
    return out
