"""The output folder of ``regvggt reconstruct``: its files, their writers, and ``run.json``."""

from __future__ import annotations

import datetime as _dt
import os
import shutil
import sys

from ..errors import InputError, warn
from ..export import DEFAULT_EXPORTS, EXPORT_OUTPUTS, ExportFrame, Exports, parse_exports
from ..export.viewdata import VIEW_DIR
from ..info import device_info, versions
from ..plots import plot_memory
from ..runtime import dtype_name
from ..writers import CsvWriter, IntrinsicsWriter, TumWriter, save_depth, w2c_to_c2w, write_json_atomic

FILES = ("poses_tum.txt", "intrinsics.txt", "points.ply", "memory.csv", "memory.png", "run.json")
# what a previous run may have left; --overwrite removes these
OUTPUT_NAMES = FILES + ("depth", "run.json.tmp", VIEW_DIR, "colmap", "scene.glb", "scene.glb.tmp",
                        "scene.glb.positions.tmp", "scene.glb.colors.tmp")
MEMORY_COLUMNS = ["frame", "source_index", "name", "timestamp", "latency_ms", "tokens_total", "tokens_max",
                  "kv_bytes", "kv_used_bytes", "gpu_allocated_bytes", "gpu_peak_bytes"]


def now() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def check_out_dir(out: str, overwrite: bool) -> None:
    """Refuse an ``--out`` that cannot become this run's folder, creating nothing (checked before any slow work).

    Refused: a file; an existing, non-empty folder without ``--overwrite``; a
    path below a file; a place without write permission or on a read-only
    file system.
    """
    if os.path.exists(out) and not os.path.isdir(out):
        raise InputError(f"--out {out} exists and is not a folder")
    if os.path.isdir(out):
        try:
            entries = os.listdir(out)
        except OSError as e:
            raise InputError(f"--out {out}: cannot list the folder ({e.strerror})") from None
        if entries and not overwrite:
            raise InputError(f"output folder {out} already exists and is not empty; pass --overwrite to replace it")
        where = out
    else:
        where = os.path.dirname(os.path.abspath(out))
        while not os.path.exists(where):  # the nearest existing folder above, where makedirs would start
            where = os.path.dirname(where)
        if not os.path.isdir(where):
            raise InputError(f"--out {out}: {where} is a file, not a folder, so {out} cannot be created")
    if _read_only(where):
        raise InputError(f"--out {out}: {where} is on a read-only file system")
    if not os.access(where, os.W_OK | os.X_OK):
        raise InputError(f"--out {out}: no permission to write in {where}")


def _read_only(path: str) -> bool:
    try:
        return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except (OSError, AttributeError):  # no statvfs (Windows): makedirs will tell
        return False


def prepare_out_dir(out: str, overwrite: bool) -> None:
    """Create ``--out`` and ``--out/depth``; with ``--overwrite``, remove a previous run's files, only those."""
    check_out_dir(out, overwrite)
    try:
        if os.path.isdir(out) and os.listdir(out):
            for name in OUTPUT_NAMES:
                p = os.path.join(out, name)
                if os.path.isdir(p):
                    shutil.rmtree(p)
                elif os.path.exists(p):
                    os.remove(p)
        os.makedirs(os.path.join(out, "depth"), exist_ok=True)
    except OSError as e:  # e.g. read-only file system, no permission, disk full
        where = f" ({e.filename})" if e.filename else ""
        raise InputError(f"--out {out}: cannot create the output folder: {e.strerror or e}{where}") from None


def new_run_record(args, src, planned: int | None, dtype, image_width: int, cfg: dict, device) -> dict:
    """The first ``run.json``: what runs, on what, with which settings; the loop fills in the rest."""
    return {
        "command": "reconstruct",
        "argv": sys.argv[1:] if args._argv is None else list(args._argv),
        "status": "running",
        "started": now(),
        "input": {"spec": args.input, "kind": src.kind, "frames_in_source": src.length, "fps": src.fps,
                  "frames_planned": planned},
        "settings": {"checkpoint": args.checkpoint, "policy": args.policy, "retention": args.retention,
                     "stride": args.stride, "max_frames": args.max_frames, "dtype": dtype_name(dtype),
                     "image_width": image_width, "conf_percentile": args.conf_percentile,
                     "points_per_frame": args.points_per_frame, "max_points": args.max_points,
                     "on_bad_image": args.on_bad_image, "cuda_graphs": not args.no_cuda_graphs,
                     "compile": args.compile, "half_heads": args.half_heads,
                     "export": list(parse_exports(getattr(args, "export", None)))},
        "model_config": cfg,
        "versions": versions(),
        "device": device_info(device),
        "frames_done": 0,
        "frames_skipped": [],
        "last_frame": None,
        "outputs": _output_names(parse_exports(getattr(args, "export", None))),
    }


def _output_names(exports) -> dict:
    """``run.json``'s ``outputs``: each file or folder of the run and what it holds."""
    names = {name: name for name in FILES if name != "points.ply"}
    names |= {"depth": "depth/NNNNNN.npy (+ .png)", VIEW_DIR: f"{VIEW_DIR}/NNNNNN.npz (regvggt view)"}
    names |= {fmt: EXPORT_OUTPUTS[fmt] for fmt in exports}
    return names


class RunOutputs:
    """Every file of one run, open for the whole run; :meth:`write_frame` adds one frame to all of them.

    ``exports`` names the formats of :mod:`regvggt.app.export` (``ply``, ``colmap``, ``glb``);
    ``sinks`` are more per-frame sinks (e.g. the live viewer), closed with the rest.
    """

    def __init__(self, out: str, run: dict, depth_png: bool = True, exports=DEFAULT_EXPORTS, sinks=()):
        self.out, self.run, self.depth_png = out, run, depth_png
        self.paths = {name: os.path.join(out, name) for name in FILES}
        self.depth_dir = os.path.join(out, "depth")
        self.save_run()
        self.tum = TumWriter(self.paths["poses_tum.txt"])
        self.intrinsics = IntrinsicsWriter(self.paths["intrinsics.txt"])
        self.exports = Exports(out, exports, extra=sinks)
        self.memory = CsvWriter(self.paths["memory.csv"], MEMORY_COLUMNS)

    @property
    def points_count(self) -> int:
        """Points written so far (to each of points.ply, the COLMAP model, scene.glb)."""
        return self.exports.points_count

    def save_run(self) -> None:
        write_json_atomic(self.paths["run.json"], self.run)

    def write_frame(self, k: int, raw, size: tuple[int, int], pred: dict, points: tuple, row: dict,
                    image=None) -> None:
        """Frame ``k`` into every file, then ``run.json`` records it as done.

        Args:
            raw: the input frame (index, name, timestamp).
            size: ``(W, H)`` of the preprocessed frame.
            pred: the frame's predictions as numpy arrays (``extrinsic``, ``intrinsic``, ``depth``,
                ``world_points``, ``world_points_conf``).
            points: ``(xyz, rgb, pixels)`` of the frame's selected points (:func:`~regvggt.app.ply.select_points`
                with ``return_index=True``).
            row: the frame's ``memory.csv`` row.
            image: ``(H, W, 3)`` uint8, the preprocessed frame.
        """
        self.tum.write(raw.timestamp, w2c_to_c2w(pred["extrinsic"]))
        self.intrinsics.write(k, raw.timestamp, size[0], size[1], pred["intrinsic"])
        save_depth(self.depth_dir, k, pred["depth"], png=self.depth_png)
        self.exports.add(ExportFrame(k, raw.name, raw.timestamp, image, pred["extrinsic"], pred["intrinsic"],
                                     pred["world_points"], pred["world_points_conf"], *points))
        self.memory.write(row)
        self.run["frames_done"] = k + 1
        self.run["last_frame"] = {"frame": k, "source_index": raw.index, "name": raw.name,
                                  "timestamp": raw.timestamp}
        self.save_run()

    def close(self, series: dict, policy: str) -> None:
        """Close the writers and draw ``memory.png`` (when any frame finished and matplotlib is there)."""
        for w in (self.tum, self.intrinsics, self.memory):
            w.close()
        try:
            self.exports.close()
        except OSError as e:
            warn(f"an export was not completed: {e}")
        if series["frame"]:
            try:
                plot_memory({policy: series}, self.paths["memory.png"],
                            f"regvggt reconstruct: policy {policy}, {self.run['frames_done']} frames")
            except InputError as e:
                warn(f"memory.png not written: {e}")

