"""Point clouds as PLY: the streaming writer of ``points.ply``, a whole-file writer, and a reader.

:func:`select_points` picks the confident, subsampled, coloured points of
one frame that ``regvggt reconstruct`` appends (and, for the COLMAP export,
the pixel each came from).
"""

from __future__ import annotations

import os

import numpy as np

from .errors import InputError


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
    return_index: bool = False,
    keep: np.ndarray | None = None,
) -> tuple[np.ndarray, ...]:
    """Confident, subsampled, coloured points of one frame.

    Keeps finite points whose confidence is above the frame's
    ``conf_percentile``-th percentile (the official demo's filter), then a
    uniform random subset of at most ``max_points``.

    Args:
        world_points: ``(H, W, 3)``; conf: ``(H, W)``; image: ``(H, W, 3)`` uint8.
        return_index: also return each point's flat pixel index (``row * W + col``).
        keep: ``(H, W)`` bool, False for pixels a mask removes (:func:`background_mask`), after the percentile.
    Returns:
        ``xyz (n, 3)`` float32, ``rgb (n, 3)`` uint8 (, ``pixels (n,)`` int64, ascending).
    """
    p = world_points.reshape(-1, 3)
    c = conf.reshape(-1)
    rgb = image.reshape(-1, 3)
    ok = np.isfinite(p).all(1) & np.isfinite(c)
    if conf_percentile > 0 and ok.any():
        ok &= c >= np.percentile(c[ok], conf_percentile)
    if keep is not None:
        ok &= np.asarray(keep, bool).reshape(-1)
    idx = np.flatnonzero(ok)
    if len(idx) > max_points:
        rng = rng or np.random.default_rng(0)
        idx = np.sort(rng.choice(idx, size=max_points, replace=False))
    if return_index:
        return p[idx].astype(np.float32), rgb[idx], idx.astype(np.int64)
    return p[idx].astype(np.float32), rgb[idx]


def background_mask(image: np.ndarray, black: bool = False, white: bool = False) -> np.ndarray | None:
    """``(H, W)`` bool, False on background pixels of ``image (H, W, 3)`` uint8; None when no filter is on.

    As VGGT's demos: black background is an RGB sum under 16, white
    background every channel above 240.
    """
    if not (black or white):
        return None
    rgb = np.asarray(image, dtype=np.int32)
    keep = np.ones(rgb.shape[:2], bool)
    if black:
        keep &= rgb.sum(-1) >= 16
    if white:
        keep &= ~(rgb > 240).all(-1)
    return keep
