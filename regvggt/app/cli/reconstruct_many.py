"""``regvggt reconstruct`` of several inputs: one folder each under ``--out``, ``--out/jobs.json``, and under
``torchrun`` the inputs split over the ranks.

Rank 0 checks every input and folder and makes the plan: the folder of each input, which are done
already, which rank runs which (longest first, :func:`~regvggt.app.evaluation.distributed.assign`). The
other ranks receive it, so all act on one reading of the disk. Each rank loads the model once and runs
its inputs. An input's own ``run.json`` is the record of its state: a rerun skips one completed with the
same settings and redoes the others (a rank that died leaves its input ``running``).
"""

from __future__ import annotations

import contextlib
import copy
import json
import os
import re
import threading
import uuid

from ..errors import InputError, info, require_pil, warn
from ..evaluation.distributed import assign, job
from ..inputs import discover, is_live_spec
from ..runtime import dtype_name
from ..writers import read_json, write_json_atomic
from .outputs import TOOL, check_out_dir, now, written_record
from ...model.streamvggt import precompile_kernels
from .reconstruct import _check_args, load_checked, model_setup, reconstruct_one

JOBS = "jobs.json"
POLL_S = 5.0  # rank 0 rereads the folders' run.json this often for the job line
# the options that change what an input's folder holds: a completed folder made with others is not skipped
KEYED = ("checkpoint", "policy", "retention", "stride", "max_frames", "fps", "image_size", "query_stride",
         "conf_percentile", "points_per_frame", "max_points", "on_bad_image", "export", "points", "intrinsics",
         "colmap_resolution", "colmap_camera", "mask_black_bg", "mask_white_bg", "no_depth_png", "half_heads")


def folder_names(specs: list[str]) -> list[str]:
    """Each input's folder under ``--out``: its stem; a stem already taken (case-insensitively, so that
    the names stay apart on any file system) gets ``-2``, ``-3``, ... in the order the inputs are given."""
    taken, names = {JOBS}, []
    for spec in specs:
        stem = _stem(spec)
        name, k = stem, 1
        while name.lower() in taken:
            k += 1
            name = f"{stem}-{k}"
        taken.add(name.lower())
        names.append(name)
    return names


def _stem(spec: str) -> str:
    path = spec.rstrip("/\\")
    if any(c in path for c in "*?["):  # a glob: named after its folder
        path = os.path.dirname(path)
    path = os.path.abspath(path or ".")
    name = os.path.basename(path)
    if not os.path.isdir(path):  # a video or an image: without its extension
        name = os.path.splitext(name)[0]
    return re.sub(r"[^\w.-]+", "_", name).strip("._") or "input"


def settings_key(args, config: dict | None, dtype) -> dict:
    """What must match for a completed folder to be skipped: the options of :data:`KEYED`, the model sizes
    and the dtype (as JSON reads them back)."""
    key = {name: getattr(args, name, None) for name in KEYED}
    key.update(config=config, dtype=dtype_name(dtype))
    return json.loads(json.dumps(key))


def _check_job_dir(out: str, overwrite: bool) -> None:
    """``--out`` of a job: new, empty, or an earlier job's (its ``jobs.json``); anything else needs ``--overwrite``,
    and then only the inputs' folders are written into, each as ``--overwrite`` allows for one run."""
    if not str(out).strip():
        raise InputError(f"--out must name an output folder, got {str(out)!r} (e.g. --out out/scenes)")
    if os.path.exists(out) and not os.path.isdir(out):
        raise InputError(f"--out {out} exists and is not a folder")
    if not os.path.isdir(out):
        return
    path = os.path.join(out, JOBS)
    if os.path.lexists(path):
        prev = read_json(path)
        if not (prev and prev.get("tool") == TOOL and isinstance(prev.get("inputs"), list)):
            raise InputError(f"--out {out}: {path} is not a jobs.json of regvggt reconstruct; choose another --out")
    elif os.listdir(out) and not overwrite:
        raise InputError(f"output folder {out} already exists, is not empty and holds no {JOBS} of an earlier "
                         "regvggt job; pass --overwrite to write the inputs' folders into it, or choose another --out")


def _state(folder: str, job_key: dict, overwrite: bool, written: dict) -> tuple[bool, bool]:
    """``(skip, overwrite)`` for one input's folder: skipped when completed with ``job_key``; an unfinished
    run of regvggt there is redone in place (its own files replaced); a completed other one needs ``--overwrite``."""
    prev = read_json(os.path.join(folder, "run.json"))
    ours = prev is not None and prev.get("tool") == TOOL
    if ours and prev.get("status") == "completed":
        was = prev.get("job") or {}
        if {k: was.get(k) for k in job_key} == job_key:
            return True, False
        if not overwrite:
            if not was:
                why = "not made by a job of several inputs"
            elif was.get("input") != job_key["input"]:
                why = f"of another input, {was.get('input')}"
            else:
                old, new = was.get("settings") or {}, job_key["settings"]
                changed = [k for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
                why = "with other settings: " + ", ".join(changed)
            raise InputError(f"--out {folder} holds a completed run {why}; pass --overwrite to redo it, or choose "
                             "another --out")
    overwrite = overwrite or ours
    check_out_dir(folder, overwrite, written)
    return False, overwrite


def make_plan(args, specs: list[str], key: dict, ranks: int) -> dict:
    """Every input checked (before the model loads) -> the job: its items and each rank's items in run order."""
    _check_job_dir(args.out, args.overwrite)
    written = written_record(args.export, not args.no_depth_png)
    seen, items = {}, []
    for spec, name in zip(specs, folder_names(specs)):
        real = os.path.realpath(spec)
        if real in seen:
            raise InputError(f"INPUT {spec} is given twice (also as {seen[real]}); each input is reconstructed once")
        seen[real] = spec
        if is_live_spec(spec) and not os.path.exists(spec):
            raise InputError(f"INPUT {spec} is a live source, which runs until stopped; reconstruct it on its own")
        src = discover(spec)
        planned = src.planned_frames(args.stride, args.max_frames, fps=args.fps)
        job_key = {"input": os.path.abspath(spec), "settings": key}
        skip, overwrite = _state(os.path.join(args.out, name), job_key, args.overwrite, written)
        items.append({"input": spec, "out": name, "frames": planned, "src": src, "skip": skip,
                      "overwrite": overwrite, "job": job_key, "rank": None})
    todo = [i for i, it in enumerate(items) if not it["skip"]]
    order = [[todo[j] for j in mine]
             for mine in assign([items[i]["frames"] or 0 for i in todo], [items[i]["out"] for i in todo], ranks)]
    for r, mine in enumerate(order):
        for i in mine:
            items[i]["rank"] = r
    return {"id": uuid.uuid4().hex, "started": now(), "ranks": ranks, "items": items, "order": order}


def job_record(args, plan: dict) -> dict:
    """``jobs.json``: where each input went and its status, read from its folder's ``run.json``."""
    rows = []
    for it in plan["items"]:
        run = read_json(os.path.join(args.out, it["out"], "run.json")) or {}
        if it["skip"]:
            status = "completed"
        elif (run.get("job") or {}).get("id") == plan["id"]:
            status = run.get("status")
        else:
            status = "pending"
        rows.append({"input": it["input"], "out": it["out"], "frames": it["frames"], "rank": it["rank"],
                     "status": status, "skipped": it["skip"]})
    return {"tool": TOOL, "command": "reconstruct", "job": plan["id"], "started": plan["started"], "updated": now(),
            "ranks": plan["ranks"], "total": len(rows), "done": sum(r["status"] == "completed" for r in rows),
            "failed": sum(r["status"] in ("failed", "interrupted") for r in rows), "inputs": rows}


class _JobLine:
    """Rank 0: ``jobs.json`` and the ``job: X/Y inputs done`` line, from the folders, whenever they change."""

    def __init__(self, args, plan: dict):
        self.args, self.plan, self.last = args, plan, None
        self.stop, self.lock = threading.Event(), threading.Lock()  # the lock: one writer of jobs.json at a time
        self.thread = threading.Thread(target=self._poll, name="regvggt-job", daemon=True)

    def __enter__(self):
        self.update()
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()

    def _poll(self) -> None:
        while not self.stop.wait(POLL_S):
            try:
                self.update()
            except OSError:  # e.g. a full disk: the input's own error says it; the job line tries again
                pass

    def update(self) -> dict:
        with self.lock:
            rec = job_record(self.args, self.plan)
            write_json_atomic(os.path.join(self.args.out, JOBS), rec)
            if (rec["done"], rec["failed"]) != self.last:
                self.last = rec["done"], rec["failed"]
                failed = f", {rec['failed']} failed" if rec["failed"] else ""
                info(f"job: {rec['done']}/{rec['total']} inputs done{failed}")
        return rec


def reconstruct_many(args, specs: list[str]) -> int:
    """Several inputs into ``--out/NAME`` each; their share of them on each rank under ``torchrun``."""
    if getattr(args, "live_view", None) is not None:
        raise InputError(f"--live-view watches one input; got {len(specs)} inputs")
    with job(args.device) as (group, device):
        rank = 0 if group is None else group.rank()
        args.device = device
        plan, error = None, None
        try:
            _check_args(args)
            require_pil()
            config, device, dtype = model_setup(args)
            if rank == 0:
                plan = make_plan(args, specs, settings_key(args, config, dtype), 1 if group is None else group.size())
        except InputError as e:
            error = str(e)
        if group is not None:  # rank 0's plan, or its error, to every rank
            import torch.distributed as dist

            box = [(plan, error)]
            dist.broadcast_object_list(box, src=0)
            if error is None:
                plan, error = box[0]
        if error is not None:
            if rank == 0:
                raise InputError(error)
            return 2
        mine = [plan["items"][i] for i in plan["order"][rank]]
        if rank == 0:
            os.makedirs(args.out, exist_ok=True)
            skipped = sum(it["skip"] for it in plan["items"])
            info(f"{len(specs)} inputs into {args.out} ({skipped} completed earlier) on {plan['ranks']} rank(s)")
        with _JobLine(args, plan) if rank == 0 else contextlib.nullcontext() as line:
            code = _run_items(args, mine, plan, config, device, dtype, rank)
            if group is not None and code != 130:
                dist.barrier()  # every rank's inputs ended: the last job line is the job's end
            if rank == 0:
                rec = line.update()
                if code != 130:
                    info(f"outputs in {args.out}, one folder an input ({JOBS} says which)")
                    code = 2 if rec["done"] < rec["total"] else code
        return code


def _run_items(args, mine: list[dict], plan: dict, config: dict | None, device, dtype, rank: int) -> int:
    """This rank's inputs, one after another with one model; an input that fails is said and the next one runs."""
    if not mine:
        return 0
    precompile_kernels(device)  # compiling in workers while the checkpoint loads
    model, cfg, width = load_checked(args, config)
    code = 0
    for it in mine:
        a = copy.copy(args)
        a.input, a.out, a.overwrite = it["input"], os.path.join(args.out, it["out"]), it["overwrite"]
        info(f"{it['input']} -> {a.out}")
        try:
            code_one = reconstruct_one(a, it["src"], it["frames"], model, cfg, width, device, dtype,
                                       extra={"job": dict(it["job"], id=plan["id"])}, progress=rank == 0, hints=False)
        except InputError as e:
            warn(f"INPUT {it['input']} failed: {e}")
            code = 2
            continue
        if code_one == 130:
            return 130
    return code

