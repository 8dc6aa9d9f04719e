"""The output folder of ``regvggt reconstruct``: its files, their writers, and ``run.json``."""

from __future__ import annotations

import datetime as _dt
import os
import shutil
import sys

from ..errors import InputError, warn
from ..info import device_info, versions
from ..plots import plot_memory
from ..ply import PlyWriter
from ..runtime import dtype_name
from ..writers import CsvWriter, IntrinsicsWriter, TumWriter, save_depth, w2c_to_c2w, write_json_atomic

FILES = ("poses_tum.txt", "intrinsics.txt", "points.ply", "memory.csv", "memory.png", "run.json")
OUTPUT_NAMES = FILES + ("depth", "run.json.tmp")  # what a previous run may have left; --overwrite removes these
MEMORY_COLUMNS = ["frame", "source_index", "name", "timestamp", "latency_ms", "tokens_total", "tokens_max",
                  "kv_bytes", "kv_used_bytes", "gpu_allocated_bytes", "gpu_peak_bytes"]


def now() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def check_out_dir(out: str, overwrite: bool) -> None:
    """Refuse an existing, non-empty ``--out`` unless ``--overwrite`` (checked before any slow work)."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise InputError(f"--out {out} exists and is not a folder")
    if os.path.isdir(out) and os.listdir(out) and not overwrite:
        raise InputError(f"output folder {out} already exists and is not empty; pass --overwrite to replace it")


def prepare_out_dir(out: str, overwrite: bool) -> None:
    """Create ``--out`` and ``--out/depth``; with ``--overwrite``, remove a previous run's files, only those."""
    check_out_dir(out, overwrite)
    if os.path.isdir(out) and os.listdir(out):
        for name in OUTPUT_NAMES:
            p = os.path.join(out, name)
            if os.path.isdir(p):
                shutil.rmtree(p)
            elif os.path.exists(p):
                os.remove(p)
    os.makedirs(os.path.join(out, "depth"), exist_ok=True)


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
                     "on_bad_image": args.on_bad_image},
        "model_config": cfg,
        "versions": versions(),
        "device": device_info(device),
        "frames_done": 0,
        "frames_skipped": [],
        "last_frame": None,
        "outputs": {name: name for name in FILES} | {"depth": "depth/NNNNNN.npy (+ .png)"},
    }


class RunOutputs:
    """Every file of one run, open for the whole run; :meth:`write_frame` adds one frame to all of them."""

    def __init__(self, out: str, run: dict, depth_png: bool = True):
        self.out, self.run, self.depth_png = out, run, depth_png
        self.paths = {name: os.path.join(out, name) for name in FILES}
        self.depth_dir = os.path.join(out, "depth")
        self.save_run()
        self.tum = TumWriter(self.paths["poses_tum.txt"])
        self.intrinsics = IntrinsicsWriter(self.paths["intrinsics.txt"])
        self.ply = PlyWriter(self.paths["points.ply"])
        self.memory = CsvWriter(self.paths["memory.csv"], MEMORY_COLUMNS)

    def save_run(self) -> None:
        write_json_atomic(self.paths["run.json"], self.run)

    def write_frame(self, k: int, raw, size: tuple[int, int], pred: dict, points: tuple, row: dict) -> None:
        """Frame ``k`` into every file, then ``run.json`` records it as done.

        Args:
            raw: the input frame (index, name, timestamp).
            size: ``(W, H)`` of the preprocessed frame.
            pred: the frame's predictions as numpy arrays (``extrinsic``, ``intrinsic``, ``depth``).
            points: ``(xyz, rgb)`` for ``points.ply``.
            row: the frame's ``memory.csv`` row.
        """
        self.tum.write(raw.timestamp, w2c_to_c2w(pred["extrinsic"]))
        self.intrinsics.write(k, raw.timestamp, size[0], size[1], pred["intrinsic"])
        save_depth(self.depth_dir, k, pred["depth"], png=self.depth_png)
        self.ply.append(*points)
        self.memory.write(row)
        self.run["frames_done"] = k + 1
        self.run["last_frame"] = {"frame": k, "source_index": raw.index, "name": raw.name,
                                  "timestamp": raw.timestamp}
        self.save_run()

    def close(self, series: dict, policy: str) -> None:
        """Close the writers and draw ``memory.png`` (when any frame finished and matplotlib is there)."""
        for w in (self.tum, self.intrinsics, self.ply, self.memory):
            w.close()
        if series["frame"]:
            try:
                plot_memory({policy: series}, self.paths["memory.png"],
                            f"regvggt reconstruct: policy {policy}, {self.run['frames_done']} frames")
            except InputError as e:
                warn(f"memory.png not written: {e}")

