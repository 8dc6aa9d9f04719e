"""The output folder of ``regvggt reconstruct``: its files, their writers, and ``run.json``."""

from __future__ import annotations

import datetime as _dt
import errno
import json
import os
import re
import sys

from ..errors import InputError, warn
from ..export import DEFAULT_EXPORTS, EXPORT_OUTPUTS, ExportFrame, Exports, parse_exports
from ..export.viewdata import VIEW_DIR
from ..info import device_info, versions
from ..plots import plot_memory
from ..runtime import dtype_name
from ..writers import TMP_SUFFIX, CsvWriter, IntrinsicsWriter, TumWriter, save_depth, w2c_to_c2w, write_json_atomic

FILES = ("poses_tum.txt", "intrinsics.txt", "points.ply", "memory.csv", "memory.png", "run.json")
MEMORY_COLUMNS = ["frame", "source_index", "name", "timestamp", "latency_ms", "tokens_total", "tokens_max",
                  "kv_bytes", "kv_used_bytes", "gpu_allocated_bytes", "gpu_peak_bytes"]
TOOL = "regvggt"  # run.json's "tool": how --overwrite knows a run.json is ours
# a per-frame file: NNNNNN.EXT, or its temporary name while written (NNNNNN.EXT.tmp, NNNNNN.tmp.EXT)
FRAME_FILE = re.compile(r"^(\d{6})(?:\.tmp)?\.([a-z]+)(?:\.tmp)?$")


def now() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def written_record(exports=DEFAULT_EXPORTS, depth_png: bool = True) -> dict:
    """``run.json``'s ``written``: what this run creates in ``--out``, the only things a later ``--overwrite`` removes.

    ``files`` are paths (each also with ``.tmp`` appended, its name while
    written); ``frames`` maps a folder to the extensions of its
    ``NNNNNN.EXT`` files, one per frame up to ``frames_done`` (that frame
    may have been mid-write); ``folders`` are removed once empty.
    """
    exports = parse_exports(exports)
    files = ["run.json", "poses_tum.txt", "intrinsics.txt", "memory.csv", "memory.png"]
    frames = {"depth": ["npy", "png"] if depth_png else ["npy"], VIEW_DIR: ["npz"]}
    folders = ["depth", VIEW_DIR]
    if "ply" in exports:
        files.append(EXPORT_OUTPUTS["ply"])
    if "glb" in exports:
        glb = EXPORT_OUTPUTS["glb"]
        files += [glb, glb + ".positions.tmp", glb + ".colors.tmp"]
    if "colmap" in exports:
        files += [f"colmap/sparse/0/{n}.{e}" for n in ("cameras", "images", "points3D") for e in ("bin", "txt")]
        frames["colmap/images"] = ["jpg"]
        folders += ["colmap/images", "colmap/sparse/0", "colmap/sparse", "colmap"]
    if "predictions" in exports:
        from ..export.predictions import ARRAYS

        files += [f"predictions/{name}.npy" for name in ARRAYS]
        folders.append("predictions")
    return {"files": files, "frames": frames, "folders": folders}


def check_out_dir(out: str, overwrite: bool, written: dict | None = None) -> tuple[list, list]:
    """Refuse an ``--out`` that cannot become this run's folder, creating and removing nothing ->
    ``(files, folders)`` that ``--overwrite`` will remove (:func:`_removal_plan`; empty for a new folder).

    Refused: an empty name; a file; an existing, non-empty folder without
    ``--overwrite``; with it, a folder where this run would replace or mix
    with anything an earlier regvggt run (its ``run.json``) did not write; a
    path below a file; a place without write permission or on a read-only
    file system. ``written`` is this run's :func:`written_record`.
    """
    if not str(out).strip():
        raise InputError(f"--out must name an output folder, got {str(out)!r} (e.g. --out out/scene)")
    if os.path.exists(out) and not os.path.isdir(out):
        raise InputError(f"--out {out} exists and is not a folder")
    if os.path.isdir(out):
        try:
            entries = sorted(os.listdir(out))
        except OSError as e:
            raise InputError(f"--out {out}: cannot list the folder ({e.strerror})") from None
        if entries and not overwrite:
            raise InputError(f"output folder {out} already exists and is not empty (it holds {_names(entries)}); "
                             "pass --overwrite to replace the outputs of an earlier regvggt run there, or choose "
                             "another --out")
        plan = _removal_plan(out, written or written_record()) if entries else ([], [])
        where = out
    else:
        plan, where = ([], []), os.path.dirname(os.path.abspath(out))
        while not os.path.exists(where):  # the nearest existing folder above, where makedirs would start
            where = os.path.dirname(where)
        if not os.path.isdir(where):
            raise InputError(f"--out {out}: {where} is a file, not a folder, so {out} cannot be created")
    if _read_only(where):
        raise InputError(f"--out {out}: {where} is on a read-only file system")
    if not os.access(where, os.W_OK | os.X_OK):
        raise InputError(f"--out {out}: no permission to write in {where}")
    return plan


def _names(names: list, at_most: int = 5) -> str:
    shown = ", ".join(names[:at_most])
    return shown + (f" and {len(names) - at_most} more" if len(names) > at_most else "")


def _read_only(path: str) -> bool:
    try:
        return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except (OSError, AttributeError):  # no statvfs (Windows): makedirs will tell
        return False


def _previous_run(out: str) -> dict | None:
    """The ``run.json`` of an earlier regvggt run in ``out``; None when there is none; refused when foreign."""
    path = os.path.join(out, "run.json")
    if not os.path.lexists(path):
        return None
    try:
        with open(path, encoding="utf-8") as f:
            run = json.load(f)
    except (OSError, ValueError) as e:
        run, why = None, f"cannot read it as JSON: {type(e).__name__}"
    else:
        why = "it has no 'tool': 'regvggt' and no list of the files it wrote"
    if not (isinstance(run, dict) and run.get("tool") == TOOL and isinstance(run.get("written"), dict)):
        raise InputError(f"--overwrite: {path} is not a run.json of regvggt reconstruct ({why}), so nothing in "
                         f"{out} is known to be regvggt's; --overwrite removes only what such a record lists. "
                         "Move the folder's files yourself, or choose another --out")
    return run


def _relative(rel) -> str | None:
    """A path inside ``--out`` from run.json, or None for one that is absolute or leaves the folder."""
    if not isinstance(rel, str) or not rel or os.path.isabs(rel):
        return None
    rel = os.path.normpath(rel)
    return None if rel == ".." or rel.startswith(".." + os.sep) else rel


def _removal_plan(out: str, written: dict) -> tuple[list, list]:
    """``(files, folders)`` of an earlier run in ``out`` that ``--overwrite`` removes (folders: once empty).

    Raises :class:`InputError`, naming them, when this run (``written``)
    would replace or write into anything that run did not write.
    """
    prev = _previous_run(out)
    files, folders, ours = [], [], set()
    if prev is not None:
        w = prev["written"]
        for rel in filter(None, map(_relative, w.get("files", []))):
            files += [p for p in (rel, rel + TMP_SUFFIX) if os.path.isfile(os.path.join(out, p))]
        frames = int(prev.get("frames_done") or 0) + 1  # the frame after the last complete one may be half-written
        for folder, exts in (w.get("frames") or {}).items():
            folder = _relative(folder)
            if folder is None or not os.path.isdir(os.path.join(out, folder)):
                continue
            ours.add(folder)
            for name in sorted(os.listdir(os.path.join(out, folder))):
                m = FRAME_FILE.match(name)
                if m and int(m[1]) < frames and m[2] in exts and os.path.isfile(os.path.join(out, folder, name)):
                    files.append(os.path.join(folder, name))
        folders = sorted(filter(None, map(_relative, w.get("folders", []))), key=lambda p: -p.count(os.sep))
    removed = set(files)
    conflicts = [rel for rel in written["files"] if os.path.lexists(os.path.join(out, rel)) and rel not in removed]
    for folder in written["frames"]:
        d = os.path.join(out, folder)
        if os.path.lexists(d) and not os.path.isdir(d):
            conflicts.append(folder)
        elif os.path.isdir(d) and folder not in ours:  # e.g. a dataset's own depth/: never written into
            conflicts.append(folder + "/")
        elif os.path.isdir(d):  # a frame file of ours would replace one named like it; other files stay
            conflicts += [os.path.join(folder, n) for n in sorted(os.listdir(d))
                          if FRAME_FILE.match(n) and os.path.join(folder, n) not in removed]
    if conflicts:
        raise InputError(
            f"--out {out} --overwrite: {_names(sorted(set(conflicts)))} "
            f"{'is' if len(set(conflicts)) == 1 else 'are'} not listed as written by an earlier regvggt run "
            f"({'no run.json there' if prev is None else 'its run.json'}), and this run would replace or write "
            "into them; nothing was removed. Move them away, or choose another --out"
        )
    return files, folders


def prepare_out_dir(out: str, overwrite: bool, written: dict | None = None) -> None:
    """Create ``--out`` and ``--out/depth``; with ``--overwrite``, first remove an earlier run's files, only those.

    Only what that run's ``run.json`` lists as written is removed
    (:func:`written_record`); folders only when nothing else is left in them.
    """
    files, folders = check_out_dir(out, overwrite, written)
    try:
        for rel in files:
            os.remove(os.path.join(out, rel))
        for rel in folders:
            d = os.path.join(out, rel)
            if os.path.isdir(d) and not os.listdir(d):
                os.rmdir(d)
        os.makedirs(os.path.join(out, "depth"), exist_ok=True)
    except OSError as e:  # e.g. read-only file system, no permission, disk full
        raise InputError(f"--out {out}: cannot create the output folder: {os_error_text(e, out)}") from None


def os_error_text(e: OSError, where: str) -> str:
    """An OSError as the user reads it; a full disk is said as such, with the path."""
    path = e.filename or where
    if e.errno == errno.ENOSPC:
        return f"no space left on device (writing {path})"
    return f"{e.strerror or e} ({path})"


def new_run_record(args, src, planned: int | None, dtype, image_width: int, cfg: dict, device) -> dict:
    """The first ``run.json``: what runs, on what, with which settings; the loop fills in the rest."""
    return {
        "tool": TOOL,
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
                     "export": list(parse_exports(getattr(args, "export", None))),
                     "points": getattr(args, "points", None),
                     "colmap_resolution": getattr(args, "colmap_resolution", None),
                     "colmap_camera": getattr(args, "colmap_camera", None),
                     "mask_black_bg": getattr(args, "mask_black_bg", False),
                     "mask_white_bg": getattr(args, "mask_white_bg", False)},
        "model_config": cfg,
        "versions": versions(),
        "device": device_info(device),
        "frames_done": 0,
        "frames_skipped": [],
        "last_frame": None,
        "outputs": _output_names(parse_exports(getattr(args, "export", None))),
        "written": written_record(getattr(args, "export", None), not args.no_depth_png),
    }


def _output_names(exports) -> dict:
    """``run.json``'s ``outputs``: each file or folder of the run and what it holds."""
    names = {name: name for name in FILES if name != "points.ply"}
    names |= {"depth": "depth/NNNNNN.npy (+ .png)", VIEW_DIR: f"{VIEW_DIR}/NNNNNN.npz (regvggt view)"}
    names |= {fmt: EXPORT_OUTPUTS[fmt] for fmt in exports}
    return names


class RunOutputs:
    """Every file of one run, open for the whole run; :meth:`write_frame` adds one frame to all of them.

    ``exports`` names the formats of :mod:`regvggt.app.export` (``ply``, ``colmap``, ``glb``, ``predictions``);
    ``colmap`` the options of its COLMAP writer;
    ``sinks`` are more per-frame sinks (e.g. the live viewer), closed with the rest.
    """

    def __init__(self, out: str, run: dict, depth_png: bool = True, exports=DEFAULT_EXPORTS, sinks=(), colmap=None):
        self.out, self.run, self.depth_png = out, run, depth_png
        self.paths = {name: os.path.join(out, name) for name in FILES}
        self.depth_dir = os.path.join(out, "depth")
        self.save_run()
        self.tum = TumWriter(self.paths["poses_tum.txt"])
        self.intrinsics = IntrinsicsWriter(self.paths["intrinsics.txt"])
        self.exports = Exports(out, exports, extra=sinks, colmap=colmap)
        self.memory = CsvWriter(self.paths["memory.csv"], MEMORY_COLUMNS)

    @property
    def points_count(self) -> int:
        """Points written so far (to each of points.ply, the COLMAP model, scene.glb)."""
        return self.exports.points_count

    def save_run(self) -> None:
        write_json_atomic(self.paths["run.json"], self.run)

    def write_frame(self, k: int, raw, size: tuple[int, int], pred: dict, points: tuple, row: dict,
                    image=None, cloud=None, transform=(1.0, 1.0, 0), keep=None) -> None:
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
            cloud: ``(world_points (H, W, 3), conf (H, W))`` the exports take (``--points``); default
                the point head's.
            transform: ``(sx, sy, top)`` from ``raw.image`` to ``image``; keep: the background mask or None.
        """
        self.tum.write(raw.timestamp, w2c_to_c2w(pred["extrinsic"]))
        self.intrinsics.write(k, raw.timestamp, size[0], size[1], pred["intrinsic"])
        save_depth(self.depth_dir, k, pred["depth"], png=self.depth_png)
        xyz_map, conf_map = cloud or (pred["world_points"], pred["world_points_conf"])
        self.exports.add(ExportFrame(k, raw.name, raw.timestamp, image, pred["extrinsic"], pred["intrinsic"],
                                     xyz_map, conf_map, *points, original=raw.image, transform=transform, keep=keep,
                                     pred=pred))
        self.memory.write(row)
        self.run["frames_done"] = k + 1
        self.run["last_frame"] = {"frame": k, "source_index": raw.index, "name": raw.name,
                                  "timestamp": raw.timestamp}
        self.save_run()

    def close(self, series: dict, policy: str) -> None:
        """Close the writers and draw ``memory.png`` (when any frame finished and matplotlib is there).

        Best effort: a writer that cannot finish (e.g. the disk is full) is
        warned about, and the others are still closed.
        """
        for name, w in (("poses_tum.txt", self.tum), ("intrinsics.txt", self.intrinsics), ("memory.csv", self.memory)):
            try:
                w.close()
            except OSError as e:
                warn(f"{name} not completed: {os_error_text(e, self.paths[name])}")
        try:
            self.exports.close()
        except OSError as e:
            warn(f"an export was not completed: {os_error_text(e, self.out)}")
        if series["frame"]:
            try:
                plot_memory({policy: series}, self.paths["memory.png"],
                            f"regvggt reconstruct: policy {policy}, {self.run['frames_done']} frames")
            except InputError as e:
                warn(f"memory.png not written: {e}")
            except OSError as e:
                warn(f"memory.png not written: {os_error_text(e, self.paths['memory.png'])}")

