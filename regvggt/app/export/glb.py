"""``scene.glb``: the point cloud and the camera frustums as one glTF 2.0 binary file.

Two meshes under one root node: ``points`` (mode POINTS, ``POSITION`` float32
and ``COLOR_0`` RGBA uint8 normalized) and ``cameras`` (mode LINES: per
frame, 8 segments from the camera centre to the image corners and around
the image, coloured from the first frame (blue) to the last (red)).
Positions are the model's world coordinates; the root node's matrix
``diag(1, -1, -1)`` turns its OpenCV axes (y down, z forward) into glTF's
(y up, z toward the viewer), so viewers show the scene upright. Points
stream into temporary files next to ``scene.glb`` while the run goes; the
file is assembled (and the temporaries removed) by :meth:`GlbWriter.close`.
"""

from __future__ import annotations

import json
import os
import shutil
import struct

import numpy as np

from ..errors import InputError
from ..writers import turbo, w2c_to_c2w

GLB_MAGIC = 0x46546C67  # "glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
FLOAT, UBYTE = 5126, 5121
MODE_POINTS, MODE_LINES = 0, 1
OPENCV_TO_GLTF = [1.0, 0, 0, 0, 0, -1.0, 0, 0, 0, 0, -1.0, 0, 0, 0, 0, 1.0]  # column-major diag(1, -1, -1, 1)


def frustum_segments(extrinsic: np.ndarray, intrinsic: np.ndarray, size: tuple[int, int],
                     depth: float) -> np.ndarray:
    """World-space endpoints ``(16, 3)`` of a camera's 8 frustum segments, the image plane at ``depth``."""
    w, h = size
    k = np.asarray(intrinsic, dtype=np.float64)
    uv = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float64)
    corners = np.stack([(uv[:, 0] - k[0, 2]) / k[0, 0], (uv[:, 1] - k[1, 2]) / k[1, 1], np.ones(4)], 1) * depth
    c2w = w2c_to_c2w(extrinsic)
    pts = np.concatenate([np.zeros((1, 3)), corners]) @ c2w[:3, :3].T + c2w[:3, 3]
    pairs = [(0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (2, 3), (3, 4), (4, 1)]
    return pts[np.array(pairs).reshape(-1)]


class GlbWriter:
    """Collects points frame by frame (on disk) and writes ``path`` at :meth:`close`."""

    def __init__(self, path: str):
        self.path = path
        self._pos_path, self._col_path = path + ".positions.tmp", path + ".colors.tmp"
        self._pos = open(self._pos_path, "wb")
        self._col = open(self._col_path, "wb")
        self.count = 0
        self.lo = np.full(3, np.inf)
        self.hi = np.full(3, -np.inf)
        self.cameras = []  # (extrinsic, intrinsic, size) per frame: small, kept for the frustums
        self.depths = []  # median depth of each frame's points, sizes the frustums
        self.closed = False

    def add(self, frame) -> None:
        """Frame ``frame`` (an :class:`~regvggt.app.export.ExportFrame`): its points and its camera."""
        xyz = np.asarray(frame.xyz, dtype=np.float32)
        ok = np.isfinite(xyz).all(1)
        xyz = xyz[ok]
        rgba = np.full((len(xyz), 4), 255, np.uint8)
        rgba[:, :3] = np.asarray(frame.rgb)[ok]
        self._pos.write(xyz.tobytes())
        self._col.write(rgba.tobytes())
        if len(xyz):
            self.lo = np.minimum(self.lo, xyz.min(0))
            self.hi = np.maximum(self.hi, xyz.max(0))
            ext = np.asarray(frame.extrinsic, dtype=np.float64)
            z = xyz @ ext[:3, :3].T[:, 2] + ext[2, 3]
            z = z[z > 0]
            if len(z):
                self.depths.append(float(np.median(z)))
        self.count += len(xyz)
        self.cameras.append((np.asarray(frame.extrinsic, np.float64), np.asarray(frame.intrinsic, np.float64),
                             frame.size))

    def _frustum_depth(self) -> float:
        if self.depths:
            return 0.1 * float(np.median(self.depths))
        centres = np.array([w2c_to_c2w(e)[:3, 3] for e, _, _ in self.cameras])
        if len(centres) > 1:
            step = np.median(np.linalg.norm(np.diff(centres, axis=0), axis=1))
            if step > 0:
                return float(step)
        return 0.1

    def close(self) -> None:
        """Assemble ``path`` from the points so far and the frustums; remove the temporary files."""
        if self.closed:
            return
        self.closed = True
        self._pos.close()
        self._col.close()
        try:
            self._write()
        finally:
            for p in (self._pos_path, self._col_path):
                if os.path.exists(p):
                    os.remove(p)

    def _write(self) -> None:
        d = self._frustum_depth()
        lines = [frustum_segments(e, k, s, d) for e, k, s in self.cameras]
        line_pos = np.concatenate(lines).astype(np.float32) if lines else np.zeros((0, 3), np.float32)
        n_cam = len(self.cameras)
        t = np.arange(n_cam) / max(n_cam - 1, 1)
        line_col = np.full((len(line_pos), 4), 255, np.uint8)
        if n_cam:
            line_col[:, :3] = np.repeat(turbo(0.1 + 0.8 * t), 16, axis=0)

        doc = {"asset": {"version": "2.0", "generator": "regvggt"}, "scene": 0, "scenes": [{"name": "regvggt"}],
               "buffers": [], "bufferViews": [], "accessors": [], "meshes": [], "nodes": []}
        blobs, offset = [], 0

        def view(nbytes: int, source) -> int:
            nonlocal offset
            doc["bufferViews"].append({"buffer": 0, "byteOffset": offset, "byteLength": nbytes, "target": 34962})
            blobs.append(source)
            offset += nbytes
            return len(doc["bufferViews"]) - 1

        def mesh(name: str, n: int, pos_source, col_source, lo, hi, mode: int) -> None:
            pos_view = view(12 * n, pos_source)
            col_view = view(4 * n, col_source)
            acc = len(doc["accessors"])
            doc["accessors"] += [
                {"bufferView": pos_view, "componentType": FLOAT, "count": n, "type": "VEC3",
                 "min": [float(v) for v in lo], "max": [float(v) for v in hi]},
                {"bufferView": col_view, "componentType": UBYTE, "normalized": True, "count": n, "type": "VEC4"},
            ]
            doc["meshes"].append({"name": name, "primitives": [
                {"attributes": {"POSITION": acc, "COLOR_0": acc + 1}, "mode": mode}]})
            doc["nodes"].append({"name": name, "mesh": len(doc["meshes"]) - 1})

        if self.count:
            mesh("points", self.count, self._pos_path, self._col_path, self.lo, self.hi, MODE_POINTS)
        if len(line_pos):
            mesh("cameras", len(line_pos), line_pos.tobytes(), line_col.tobytes(), line_pos.min(0),
                 line_pos.max(0), MODE_LINES)
        children = list(range(len(doc["nodes"])))
        if children:
            doc["nodes"].append({"name": "world (OpenCV axes)", "matrix": OPENCV_TO_GLTF, "children": children})
            doc["scenes"][0]["nodes"] = [len(doc["nodes"]) - 1]
        if offset:
            doc["buffers"].append({"byteLength": offset})
        for key in ("buffers", "bufferViews", "accessors", "meshes", "nodes"):
            if not doc[key]:
                del doc[key]

        js = json.dumps(doc, separators=(",", ":")).encode()
        js += b" " * (-len(js) % 4)
        bin_pad = -offset % 4  # every view is a multiple of 4 bytes long, so only the end needs padding
        total = 12 + 8 + len(js) + (8 + offset + bin_pad if offset else 0)
        tmp = self.path + ".tmp"
        with open(tmp, "wb") as f:
            f.write(struct.pack("<III", GLB_MAGIC, 2, total))
            f.write(struct.pack("<II", len(js), CHUNK_JSON))
            f.write(js)
            if offset:
                f.write(struct.pack("<II", offset + bin_pad, CHUNK_BIN))
                for b in blobs:
                    if isinstance(b, bytes):
                        f.write(b)
                    else:
                        with open(b, "rb") as src:
                            shutil.copyfileobj(src, f)
                f.write(b"\0" * bin_pad)
        os.replace(tmp, self.path)


def read_glb(path: str) -> tuple[dict, bytes]:
    """The JSON document and the BIN chunk of a ``.glb`` file (``b""`` when it has none).

    Raises :class:`InputError` when the header or the chunks are malformed.
    """
    with open(path, "rb") as f:
        data = f.read()
    if len(data) < 20:
        raise InputError(f"{path}: too short for a GLB file ({len(data)} bytes)")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != GLB_MAGIC or version != 2:
        raise InputError(f"{path}: not a glTF 2.0 binary (magic {magic:#x}, version {version})")
    if length != len(data):
        raise InputError(f"{path}: header says {length} bytes, file has {len(data)}")
    off, doc, binary = 12, None, b""
    while off < length:
        if off + 8 > length:
            raise InputError(f"{path}: truncated chunk header at byte {off}")
        n, kind = struct.unpack_from("<II", data, off)
        chunk = data[off + 8: off + 8 + n]
        if len(chunk) != n or n % 4:
            raise InputError(f"{path}: chunk at byte {off} has a bad length {n}")
        if kind == CHUNK_JSON and doc is None:
            doc = json.loads(chunk.decode("utf-8"))
        elif kind == CHUNK_BIN:
            binary = chunk
        off += 8 + n
    if doc is None:
        raise InputError(f"{path}: no JSON chunk")
    return doc, binary


def glb_accessor(doc: dict, binary: bytes, index: int) -> np.ndarray:
    """Accessor ``index`` of a GLB read by :func:`read_glb`, as a ``(count, components)`` array (tight views only)."""
    acc = doc["accessors"][index]
    bv = doc["bufferViews"][acc["bufferView"]]
    dtype = {FLOAT: "<f4", UBYTE: "u1", 5125: "<u4", 5123: "<u2"}[acc["componentType"]]
    comps = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[acc["type"]]
    start = bv.get("byteOffset", 0) + acc.get("byteOffset", 0)
    return np.frombuffer(binary, dtype, acc["count"] * comps, start).reshape(acc["count"], comps)
