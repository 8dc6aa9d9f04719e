"""The ``regvggt`` command.

::

    regvggt demo                                     # no checkpoint, no download
    regvggt reconstruct INPUT --checkpoint CKPT --out DIR [--policy regvggt|full|xstream|infinite|evict3r]
    regvggt eval trajectory EST.txt GT.txt [--json]
    regvggt eval depth PRED GT [--json]
    regvggt eval points PRED.ply GT.ply [--json]
    regvggt bench                                    # kernel microbenchmarks (GPU)
    regvggt info                                     # versions, backends, GPU

Errors print ``regvggt: error: ...`` on stderr and return 2, without a
traceback; Ctrl-C during ``reconstruct`` returns 130 with every output file
valid up to the last finished frame.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import inspect
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import time

from . import io as rio
from .io import InputError, info, warn

__all__ = ["main", "build_parser"]

POLICIES = ("regvggt", "full", "xstream", "infinite", "evict3r")
OUTPUT_NAMES = ("poses_tum.txt", "intrinsics.txt", "depth", "points.ply", "memory.csv", "memory.png",
                "run.json", "run.json.tmp")
MEMORY_COLUMNS = ["frame", "source_index", "name", "timestamp", "latency_ms", "tokens_total", "tokens_max",
                  "kv_bytes", "kv_used_bytes", "gpu_allocated_bytes", "gpu_peak_bytes"]


# --------------------------------------------------------------------------- #
# Shared helpers
# --------------------------------------------------------------------------- #

def _now() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def resolve_device(name: str):
    """``auto`` -> first CUDA device, else CPU (said once); an unusable explicit device is an error."""
    import torch

    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", torch.cuda.current_device())
        info("no GPU found (torch.cuda.is_available() is False): running on CPU, which is slow")
        return torch.device("cpu")
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError):
        raise InputError(f"--device: not a device: {name!r} (use auto, cpu, cuda or cuda:N)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"--device {name}: no CUDA GPU is visible (use --device cpu or auto)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise InputError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) visible")
    elif dev.type != "cpu":
        raise InputError(f"--device {name}: only cpu and cuda devices are supported")
    return dev


def resolve_dtype(name: str, device):
    """``auto`` -> bfloat16 on a GPU that has it (float16 otherwise), float32 on CPU."""
    import torch

    if name == "auto":
        if device.type == "cuda":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return torch.float32
    table = {"float32": torch.float32, "fp32": torch.float32, "bfloat16": torch.bfloat16, "bf16": torch.bfloat16,
             "float16": torch.float16, "fp16": torch.float16, "float64": torch.float64}
    if name not in table:
        raise InputError(f"--dtype: unknown dtype {name!r} (auto, float32, bfloat16, float16)")
    return table[name]


def _load_config_arg(value: str | None) -> dict | None:
    """``--config``: a JSON file or an inline JSON object of model sizes."""
    if value is None:
        return None
    try:
        if os.path.isfile(value):
            with open(value, encoding="utf-8") as f:
                cfg = json.load(f)
        else:
            cfg = json.loads(value)
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(f"--config: not a JSON file or JSON object: {value!r} ({e})") from None
    if not isinstance(cfg, dict):
        raise InputError(f"--config must be a JSON object, got {type(cfg).__name__}")
    return cfg.get("config", cfg) if isinstance(cfg.get("config"), dict) else cfg


def load_model(checkpoint: str, config: dict | None = None):
    """``StreamVGGT.from_pretrained(checkpoint)``; any failure becomes a one-line :class:`InputError`."""
    import regvggt

    try:
        cls = regvggt.StreamVGGT
    except Exception as e:  # the model package failed to import
        raise InputError(f"the StreamVGGT model is not available: {type(e).__name__}: {e}") from None
    try:
        if config is not None:
            params = inspect.signature(cls.from_pretrained).parameters
            if "config" in params:
                return cls.from_pretrained(checkpoint, config=config)
            if "cfg" in params:
                return cls.from_pretrained(checkpoint, cfg=config)
            return _load_with_config(cls, checkpoint, config)
        return cls.from_pretrained(checkpoint)
    except InputError:
        raise
    except Exception as e:
        # Keep the loader's line structure (one line per kind of mismatch), bounded in size.
        lines = [ln.rstrip() for ln in str(e).splitlines() if ln.strip()] or [type(e).__name__]
        lines = [ln if len(ln) <= 600 else ln[:600] + " ..." for ln in lines[:12]]
        if type(e).__name__ == "CheckpointMismatchError":
            lines.append("  (a checkpoint that is not the official size needs --config with its sizes)")
        msg = "\n".join(lines)
        if checkpoint not in lines[0]:
            msg = f"cannot load checkpoint {checkpoint}: {msg}"
        raise InputError(msg) from None


def _load_with_config(cls, checkpoint: str, config: dict):
    """Fallback for ``--config`` when ``from_pretrained`` takes no config: build, then load strictly."""
    import torch

    if not os.path.isfile(checkpoint):
        raise FileNotFoundError(f"no such file: {checkpoint}")
    model = cls.from_config(config)
    if checkpoint.endswith(".safetensors"):
        from safetensors.torch import load_file

        sd = load_file(checkpoint)
    else:
        sd = torch.load(checkpoint, map_location="cpu", weights_only=True)
        if isinstance(sd, dict):
            for key in ("state_dict", "model"):
                if isinstance(sd.get(key), dict):
                    sd = sd[key]
    model.load_state_dict(sd, strict=True)
    return model


def model_config(model) -> dict:
    cfg = getattr(model, "config", None) or getattr(model, "cfg", None)
    if cfg is None:
        return {}
    if hasattr(cfg, "to_dict"):
        return cfg.to_dict()
    return dict(cfg) if isinstance(cfg, dict) else {}


def tokens_per_frame(cfg: dict, width: int, height: int) -> int:
    """N = 1 camera + registers + patch grid (DESIGN §2)."""
    p = int(cfg.get("patch_size", 14))
    return 1 + int(cfg.get("num_register_tokens", 4)) + (height // p) * (width // p)


def regulated_layers_for(depth: int) -> list[int] | None:
    """RegVGGT's regulated layers for a model of ``depth`` global layers.

    None (the policy's default, 0-based 10..16) for the official 24 layers;
    otherwise the same fraction of the depth, 10/24 to 17/24, at least one layer.
    """
    if depth == 24:
        return None
    lo = min(depth - 1, round(10 * depth / 24))
    hi = max(lo + 1, round(17 * depth / 24))
    return list(range(lo, min(hi, depth)))


def make_policy(name: str, retention: float, num_tokens: int, num_frames: int | None,
                query_stride: int | None = None, depth: int = 24):
    """The memory policy for ``--policy``; budgeted baselines get RegVGGT's token budget for the sequence.

    Returns:
        ``(policy, budget)``, budget None for ``full`` and ``regvggt``.
    """
    import regvggt

    if name == "full":
        return regvggt.FullCache(), None
    if name == "regvggt":
        kwargs = {"retention": retention}
        layers = regulated_layers_for(depth)
        if layers is not None:
            kwargs["regulated_layers"] = layers
        if query_stride is not None:
            kwargs["query_stride"] = query_stride
        try:
            return regvggt.RegVGGT(**kwargs), None
        except (TypeError, ValueError) as e:
            raise InputError(f"RegVGGT policy: {e}") from None
    if num_frames is None:
        raise InputError(
            f"--policy {name} needs the sequence length for its equal token budget, "
            "which this video does not report: pass --max-frames"
        )
    from regvggt.policies import regvggt_budget

    budget = regvggt_budget(num_tokens, num_frames, retention)
    cls = {"xstream": regvggt.XStreamVGGT, "infinite": regvggt.InfiniteVGGT, "evict3r": regvggt.Evict3R}[name]
    policy = cls(budget)
    need = policy.min_budget(num_tokens) if hasattr(policy, "min_budget") else 1
    if budget < need:
        raise InputError(
            f"--policy {name} needs a budget of at least {need} tokens per head (N = {num_tokens} tokens per frame), "
            f"but RegVGGT's budget for {num_frames} frames at --retention {retention} is {budget}; "
            "use a longer sequence or a larger --retention"
        )
    return policy, budget


def _versions() -> dict:
    import numpy
    import torch

    import regvggt

    out = {"regvggt": regvggt.__version__, "torch": torch.__version__, "cuda": torch.version.cuda,
           "numpy": numpy.__version__, "python": platform.python_version()}
    for mod, name in (("PIL", "pillow"), ("triton", "triton")):
        try:
            out[name] = __import__(mod).__version__
        except Exception:
            pass
    return out


def _device_info(device) -> dict:
    import torch

    d = {"device": str(device)}
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        d.update(name=p.name, total_memory_bytes=p.total_memory, capability=f"{p.major}.{p.minor}")
    else:
        d.update(name=platform.processor() or platform.machine(), threads=torch.get_num_threads())
    try:
        from .backends import select_backend

        d["backend"] = select_backend(device, torch.bfloat16).name
    except Exception:
        pass
    return d


class _Progress:
    """tqdm when installed, else a plain status line (rewritten in place on a terminal)."""

    def __init__(self, total: int | None, desc: str):
        self.total, self.n, self.t0 = total, 0, time.perf_counter()
        self._last_print = 0.0
        try:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc, unit="frame", file=sys.stderr, dynamic_ncols=True)
        except ImportError:
            self.bar = None
        self.tty = sys.stderr.isatty()

    def update(self, status: str) -> None:
        self.n += 1
        if self.bar is not None:
            self.bar.set_postfix_str(status, refresh=False)
            self.bar.update(1)
            return
        now = time.perf_counter()
        if now - self._last_print < (0.2 if self.tty else 5.0) and self.n != self.total:
            return
        self._last_print = now
        fps = self.n / max(now - self.t0, 1e-9)
        total = f"/{self.total}" if self.total else ""
        line = f"frame {self.n}{total}  {fps:.2f} frames/s  {status}"
        print(("\r" + line) if self.tty else line, end="" if self.tty else "\n", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        elif self.tty:
            print(file=sys.stderr)


class _DeferSigint:
    """Hold a Ctrl-C that arrives while a frame's outputs are being written, raise it afterwards.

    This keeps a frame all-or-nothing on disk. Outside the main thread it does nothing.
    """

    def __enter__(self):
        self.hit, self.old = False, None
        try:
            self.old = signal.signal(signal.SIGINT, self._handler)
        except ValueError:  # not the main thread
            self.old = None
        return self

    def _handler(self, signum, frame):
        self.hit = True

    def __exit__(self, *exc):
        if self.old is not None:
            signal.signal(signal.SIGINT, self.old)
        if self.hit and exc[0] is None:
            raise KeyboardInterrupt
        return False


def _print_table(title: str, rows: list[tuple[str, str]]) -> None:
    width = max(len(k) for k, _ in rows)
    print(title)
    print("-" * max(len(title), width + 16))
    for k, v in rows:
        print(f"{k:<{width}}  {v}")


def _fmt(x, unit: str = "", digits: int = 4) -> str:
    if isinstance(x, float):
        return f"{x:.{digits}f}{unit}"
    return f"{x}{unit}"


# --------------------------------------------------------------------------- #
# reconstruct
# --------------------------------------------------------------------------- #

def _check_out_dir(out: str, overwrite: bool) -> None:
    """Refuse an existing, non-empty ``--out`` unless ``--overwrite`` (checked before any slow work)."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise InputError(f"--out {out} exists and is not a folder")
    if os.path.isdir(out) and os.listdir(out) and not overwrite:
        raise InputError(f"output folder {out} already exists and is not empty; pass --overwrite to replace it")


def _prepare_out_dir(out: str, overwrite: bool) -> None:
    _check_out_dir(out, overwrite)
    if os.path.isdir(out) and os.listdir(out):
        # Remove only what a previous run wrote, never the user's other files.
        for name in OUTPUT_NAMES:
            p = os.path.join(out, name)
            if os.path.isdir(p):
                shutil.rmtree(p)
            elif os.path.exists(p):
                os.remove(p)
    os.makedirs(os.path.join(out, "depth"), exist_ok=True)


def cmd_reconstruct(args) -> int:
    import numpy as np
    import torch

    if args.stride < 1:
        raise InputError(f"--stride must be >= 1, got {args.stride}")
    if args.max_frames is not None and args.max_frames < 1:
        raise InputError(f"--max-frames must be >= 1, got {args.max_frames}")
    if not 0 < args.retention <= 1:
        raise InputError(f"--retention must be in (0, 1], got {args.retention}")
    rio.require_pil()
    src = rio.discover(args.input)
    planned = src.planned_frames(args.stride, args.max_frames)
    _check_out_dir(args.out, args.overwrite)
    config = _load_config_arg(args.config)
    device = resolve_device(args.device)
    dtype = resolve_dtype(args.dtype, device)
    info(f"input: {src.describe()}; {planned if planned is not None else 'unknown number of'} frames to process")
    model = load_model(args.checkpoint, config)
    _prepare_out_dir(args.out, args.overwrite)
    cfg = model_config(model)
    target = args.image_size or int(cfg.get("img_size", 518))
    pre = rio.Preprocessor(target=target, patch=int(cfg.get("patch_size", 14)))

    out = args.out
    paths = {k: os.path.join(out, k) for k in ("poses_tum.txt", "intrinsics.txt", "points.ply", "memory.csv",
                                                "memory.png", "run.json")}
    depth_dir = os.path.join(out, "depth")
    run = {
        "command": "reconstruct",
        "argv": sys.argv[1:] if args._argv is None else list(args._argv),
        "status": "running",
        "started": _now(),
        "input": {"spec": args.input, "kind": src.kind, "frames_in_source": src.length, "fps": src.fps,
                  "frames_planned": planned},
        "settings": {"checkpoint": args.checkpoint, "policy": args.policy, "retention": args.retention,
                     "stride": args.stride, "max_frames": args.max_frames, "dtype": str(dtype).replace("torch.", ""),
                     "image_width": target, "conf_percentile": args.conf_percentile,
                     "points_per_frame": args.points_per_frame, "max_points": args.max_points,
                     "on_bad_image": args.on_bad_image},
        "model_config": cfg,
        "versions": _versions(),
        "device": _device_info(device),
        "frames_done": 0,
        "frames_skipped": [],
        "last_frame": None,
        "outputs": {k: os.path.basename(v) for k, v in paths.items()} | {"depth": "depth/NNNNNN.npy (+ .png)"},
    }
    rio.write_json_atomic(paths["run.json"], run)

    tum = rio.TumWriter(paths["poses_tum.txt"])
    intr = rio.IntrinsicsWriter(paths["intrinsics.txt"])
    ply = rio.PlyWriter(paths["points.ply"])
    mem = rio.CsvWriter(paths["memory.csv"], MEMORY_COLUMNS)
    series = {"frame": [], "tokens": [], "kv_mib": [], "latency_ms": []}
    rng = np.random.default_rng(0)
    session, progress, code = None, None, 0
    t_start = time.perf_counter()
    points_full_warned = False
    try:
        for raw in rio.iter_frames(src, args.stride, args.max_frames):
            if raw.image is None:
                if args.on_bad_image == "stop":
                    raise InputError(
                        f"cannot read image {raw.name}: {raw.error} (pass --on-bad-image skip to skip such files)"
                    )
                warn(f"skipping unreadable image {raw.name}: {raw.error}")
                run["frames_skipped"].append(raw.name)
                continue
            img = pre(raw.image, raw.name)  # (3, H, W) float32 in [0, 1]
            h, w = img.shape[-2:]
            if session is None:
                n_tok = tokens_per_frame(cfg, w, h)
                policy, budget = make_policy(args.policy, args.retention, n_tok, planned, args.query_stride,
                                             depth=int(cfg.get("depth", 24)))
                run["settings"].update(image_size=[w, h], tokens_per_frame=n_tok, budget=budget,
                                       policy_repr=repr(policy))
                info(f"frames {raw.image.shape[1]}x{raw.image.shape[0]} -> {w}x{h} ({n_tok} tokens); "
                     f"policy {policy!r} on {device} ({str(dtype).replace('torch.', '')})")
                session = model.stream(policy=policy, device=device, dtype=dtype, outputs_to_cpu=True,
                                       cuda_graphs=False if args.no_cuda_graphs else None)
                progress = _Progress(planned, "reconstruct")
                if device.type == "cuda":
                    torch.cuda.reset_peak_memory_stats(device)

            t0 = time.perf_counter()
            with torch.no_grad():
                pred = session.step(img.to(device))
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            latency = (time.perf_counter() - t0) * 1e3
            rep = session.memory()
            k = run["frames_done"]

            def first(name):
                return pred[name][0].detach().float().cpu().numpy()

            extr, intrinsic, depth = first("extrinsic"), first("intrinsic"), first("depth")
            pts, pconf = first("world_points"), first("world_points_conf")
            depth = depth.reshape(depth.shape[0], depth.shape[1])
            rgb = (img.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
            budget_left = args.max_points - ply.count
            take = max(0, min(args.points_per_frame, budget_left))
            if take == 0 and not points_full_warned:
                warn(f"points.ply reached --max-points {args.max_points}; later frames add no points")
                points_full_warned = True
            xyz, col = rio.select_points(pts, pconf, rgb, take, args.conf_percentile, rng)
            tokens = list(rep.tokens_per_layer)
            row = {"frame": k, "source_index": raw.index, "name": os.path.basename(raw.name),
                   "timestamp": f"{raw.timestamp:.6f}", "latency_ms": f"{latency:.3f}",
                   "tokens_total": sum(tokens), "tokens_max": max(tokens) if tokens else 0, "kv_bytes": rep.bytes,
                   "kv_used_bytes": getattr(rep, "used_bytes", "")}
            if device.type == "cuda":
                row["gpu_allocated_bytes"] = torch.cuda.memory_allocated(device)
                row["gpu_peak_bytes"] = torch.cuda.max_memory_allocated(device)
            with _DeferSigint():  # one frame's files are written all together or not at all
                tum.write(raw.timestamp, rio.w2c_to_c2w(extr))
                intr.write(k, raw.timestamp, w, h, intrinsic)
                rio.save_depth(depth_dir, k, depth, png=not args.no_depth_png)
                ply.append(xyz, col)
                mem.write(row)
                run["frames_done"] = k + 1
                run["last_frame"] = {"frame": k, "source_index": raw.index, "name": raw.name,
                                     "timestamp": raw.timestamp}
                rio.write_json_atomic(paths["run.json"], run)
            series["frame"].append(k)
            series["tokens"].append(sum(tokens))
            series["kv_mib"].append(rep.bytes / 2**20)
            series["latency_ms"].append(latency)
            progress.update(f"KV {rep.bytes / 2**20:.1f} MiB, {latency:.0f} ms")
        if run["frames_done"] == 0:
            raise InputError(f"no frame of {args.input} could be read")
        run["status"] = "completed"
    except KeyboardInterrupt:
        run["status"] = "interrupted"
        code = 130
    except InputError as e:
        run["status"], run["error"] = "failed", str(e)
        raise
    except torch.cuda.OutOfMemoryError as e:
        run["status"], run["error"] = "failed", f"out of memory: {' '.join(str(e).split())[:300]}"
        raise InputError(
            f"out of GPU memory after {run['frames_done']} frames (policy {args.policy}); "
            "try --policy regvggt, a lower --retention, or --max-frames"
        ) from None
    except BaseException as e:
        run["status"], run["error"] = "failed", f"{type(e).__name__}: {e}"
        raise
    finally:
        if progress is not None:
            progress.close()
        for wr in (tum, intr, ply, mem):
            wr.close()
        run["finished"] = _now()
        run["elapsed_s"] = round(time.perf_counter() - t_start, 3)
        if series["frame"]:
            try:
                rio.plot_memory({args.policy: series}, paths["memory.png"],
                                f"regvggt reconstruct: policy {args.policy}, {run['frames_done']} frames")
            except InputError as e:
                warn(f"memory.png not written: {e}")
        rio.write_json_atomic(paths["run.json"], run)

    done = run["frames_done"]
    if code == 130:
        info(f"interrupted after {done} frames; the files in {out} are complete up to frame {done - 1} "
             "(see run.json)")
        return code
    fps = done / max(run["elapsed_s"], 1e-9)
    info(f"done: {done} frames in {run['elapsed_s']:.1f} s ({fps:.2f} frames/s), "
         f"{ply.count} points; KV memory at the end {series['kv_mib'][-1]:.1f} MiB; outputs in {out}")
    if run["frames_skipped"]:
        warn(f"{len(run['frames_skipped'])} unreadable image(s) were skipped (listed in run.json)")
    return 0


# --------------------------------------------------------------------------- #
# eval
# --------------------------------------------------------------------------- #

def _emit(args, title: str, result: dict, rows: list[tuple[str, str]]) -> int:
    if args.json:
        print(json.dumps(result, sort_keys=False))
    else:
        _print_table(title, rows)
    return 0


def cmd_eval_trajectory(args) -> int:
    from . import metrics

    def read(p, what):
        if not os.path.isfile(p):
            raise InputError(f"{what} trajectory not found: {p}")
        try:
            return metrics.read_tum(p)
        except (ValueError, UnicodeDecodeError) as e:
            raise InputError(str(e)) from None

    est, gt = read(args.est, "estimated"), read(args.gt, "ground-truth")
    try:
        r = metrics.trajectory_metrics(est, gt, align=args.align, match=args.match, max_diff=args.max_diff,
                                       delta=args.delta)
    except ValueError as e:
        raise InputError(str(e)) from None
    rows = [("ATE RMSE", _fmt(r["ate"])), ("RPE trans RMSE", _fmt(r["rpe_trans"])),
            ("RPE rot RMSE", _fmt(r["rpe_rot"], " deg")), ("alignment", f"{args.align}, scale {r['scale']:.4f}"),
            ("matched poses", f"{r['pairs']} (est {len(est)}, gt {len(gt)})")]
    return _emit(args, f"trajectory: {args.est} vs {args.gt}", r, rows)


def cmd_eval_depth(args) -> int:
    from . import metrics

    preds = rio.load_depth_stack(args.pred)
    gts = rio.load_depth_stack(args.gt, png_scale=args.png_scale)
    if len(preds) != len(gts):
        raise InputError(f"{len(preds)} predicted depth maps in {args.pred} but {len(gts)} in {args.gt}")
    try:
        r = metrics.depth_metrics(preds, gts, max_depth=args.max_depth)
    except ValueError as e:
        raise InputError(str(e)) from None
    rows = [("Abs Rel (median scale)", _fmt(r["abs_rel"])), ("δ<1.25 (median scale)", _fmt(r["delta_1.25"])),
            ("Abs Rel (scale & shift)", _fmt(r["abs_rel_ss"])),
            ("δ<1.25 (scale & shift)", _fmt(r["delta_1.25_ss"])),
            ("frames / valid pixels", f"{r['frames']} / {r['pixels']}")]
    return _emit(args, f"video depth: {args.pred} vs {args.gt}", r, rows)


def cmd_eval_points(args) -> int:
    import numpy as np

    from . import metrics

    pred, gt = rio.read_ply(args.pred), rio.read_ply(args.gt)
    rng = np.random.default_rng(0)

    def sub(d):
        # Random subsets keep the nearest-neighbour cost bounded on huge clouds.
        n = len(d["points"])
        if args.max_points and n > args.max_points:
            idx = rng.choice(n, args.max_points, replace=False)
            return {k: v[idx] for k, v in d.items()}
        return d

    pred, gt = sub(pred), sub(gt)
    try:
        r = metrics.point_cloud_metrics(pred["points"], gt["points"], pred.get("normals"), gt.get("normals"),
                                        k_normals=args.k)
    except ValueError as e:
        raise InputError(str(e)) from None
    rows = [("Accuracy mean / median", f"{r['acc']:.4f} / {r['acc_med']:.4f}"),
            ("Completion mean / median", f"{r['comp']:.4f} / {r['comp_med']:.4f}"),
            ("Normal consistency mean / median", f"{r['nc']:.4f} / {r['nc_med']:.4f}"),
            ("points pred / gt", f"{r['n_pred']} / {r['n_gt']}")]
    return _emit(args, f"point cloud: {args.pred} vs {args.gt}", r, rows)


# --------------------------------------------------------------------------- #
# bench, info, demo
# --------------------------------------------------------------------------- #

BENCHES = {"attention": "bench_attention.py", "regulate": "bench_regulate.py", "stream": "bench_stream.py"}
DEFAULT_BENCHES = ("attention", "regulate")  # the kernel microbenchmarks; "stream" is the whole model


def _bench_dir() -> str | None:
    here = os.path.dirname(os.path.abspath(__file__))
    for cand in (os.path.join(os.path.dirname(here), "benchmarks"), os.path.join(os.getcwd(), "benchmarks")):
        if os.path.isdir(cand):
            return cand
    return None


def cmd_bench(args) -> int:
    import torch

    if not torch.cuda.is_available() and not args.cpu:
        raise InputError(
            "the kernel benchmarks need a CUDA GPU and none is visible "
            "(pass --cpu to run them on CPU anyway, where the numbers mean little)"
        )
    folder = _bench_dir()
    if folder is None:
        raise InputError("benchmarks/ not found: run 'regvggt bench' from a source checkout of regvggt")
    names = [args.only] if args.only else list(DEFAULT_BENCHES)
    extra = [a for a in args.extra if a != "--"]
    worst = 0
    for name in names:
        script = os.path.join(folder, BENCHES[name])
        if not os.path.isfile(script):
            warn(f"{BENCHES[name]} is not in {folder}; skipping")
            continue
        cmd = [sys.executable, script, *extra]
        if args.csv_dir:
            os.makedirs(args.csv_dir, exist_ok=True)
            cmd += ["--csv", os.path.join(args.csv_dir, f"{name}.csv")]
        info(f"running {' '.join(cmd)}")
        worst = max(worst, subprocess.call(cmd))
    return worst


def cmd_info(args) -> int:
    from . import info as info_mod

    return int(info_mod.main() or 0)


def cmd_demo(args) -> int:
    from . import demo

    return demo.run(args)


# --------------------------------------------------------------------------- #
# parser
# --------------------------------------------------------------------------- #

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="regvggt",
        description="Streaming 3D reconstruction with regulated KV memory (RegVGGT on StreamVGGT).",
        epilog="Run 'regvggt COMMAND -h' for a command's options. Docs: docs/cli.md",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    d = sub.add_parser("demo", help="stream a synthetic sequence through FullCache and RegVGGT with random "
                                    "weights and compare memory and latency (no checkpoint, no download)")
    d.add_argument("--frames", type=int, default=None,
                   help="frames to stream (default: 200 on GPU, 30 on CPU)")
    d.add_argument("--out", default="regvggt_demo", help="folder for demo_memory.csv/png (default: %(default)s)")
    d.add_argument("--device", default="auto", help="auto (default), cpu, cuda, cuda:N")
    d.add_argument("--dtype", default="auto", help="auto (bfloat16 on GPU, float32 on CPU), float32, bfloat16, float16")
    d.add_argument("--retention", type=float, default=0.01, help="RegVGGT retention ratio γ (default: %(default)s)")
    d.add_argument("--size", choices=("auto", "full", "small"), default="auto",
                   help="model size: full = official StreamVGGT (1.2B params, 518x392 frames), small = a reduced "
                        "model on small frames; auto = full on GPU, small on CPU")
    d.add_argument("--width", type=int, default=None, help="frame width (default: 518 full, 252 small)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--config", default=None, metavar="JSON", help="model sizes (JSON file or object); overrides --size")
    d.add_argument("--save-frames", default=None, metavar="DIR",
                   help="also write the synthetic frames as PNGs (an input for 'regvggt reconstruct')")
    d.set_defaults(func=cmd_demo)

    r = sub.add_parser("reconstruct", help="cameras, depth and a point cloud from an image folder, glob or video")
    r.add_argument("input", metavar="INPUT", help="image folder (natural sort), video file, single image, or glob "
                                                  "(quote it: 'frames/*.jpg')")
    r.add_argument("--checkpoint", required=True, metavar="PATH_OR_HUB_ID",
                   help="local .pth/.pt/.safetensors, or a hub id such as lch01/StreamVGGT")
    r.add_argument("--out", required=True, metavar="DIR", help="output folder (must not exist unless --overwrite)")
    r.add_argument("--policy", choices=POLICIES, default="regvggt",
                   help="KV memory policy (default: %(default)s); xstream/infinite/evict3r get RegVGGT's token "
                        "budget for this sequence length")
    r.add_argument("--retention", type=float, default=0.01, help="retention ratio γ (default: %(default)s)")
    r.add_argument("--stride", type=int, default=1, help="use every N-th input frame (default: 1)")
    r.add_argument("--max-frames", type=int, default=None, help="stop after N frames")
    r.add_argument("--device", default="auto", help="auto (default: GPU if any), cpu, cuda, cuda:N")
    r.add_argument("--dtype", default="auto", help="auto (bfloat16 on GPU, float32 on CPU), float32, bfloat16, float16")
    r.add_argument("--overwrite", action="store_true", help="replace the outputs of an earlier run in --out")
    r.add_argument("--on-bad-image", choices=("skip", "stop"), default="skip",
                   help="an unreadable image: skip it with a warning (default) or stop naming it")
    r.add_argument("--conf-percentile", type=float, default=50.0,
                   help="per frame, keep points above this confidence percentile (default: %(default)s)")
    r.add_argument("--points-per-frame", type=int, default=20000,
                   help="random subset of confident points per frame (default: %(default)s)")
    r.add_argument("--max-points", type=int, default=5_000_000, help="cap on points.ply (default: %(default)s)")
    r.add_argument("--no-depth-png", action="store_true", help="write depth .npy only, no colorized .png")
    r.add_argument("--no-cuda-graphs", action="store_true",
                   help="run every frame eagerly (default on a GPU: replay each frame's fixed-shape work as CUDA graphs)")
    r.add_argument("--image-size", type=int, default=None,
                   help="preprocessed width (default: the model's img_size, 518 for the official model)")
    r.add_argument("--query-stride", type=int, default=None, help="RegVGGT saliency query stride (ablation)")
    r.add_argument("--config", default=None, metavar="JSON",
                   help="model sizes (JSON file or object) for a checkpoint that is not the official size")
    r.set_defaults(func=cmd_reconstruct)

    e = sub.add_parser("eval", help="trajectory, video-depth and point-cloud metrics")
    esub = e.add_subparsers(dest="what", metavar="WHAT")
    t = esub.add_parser("trajectory", help="ATE and RPE of TUM trajectories with Sim(3) alignment")
    t.add_argument("est", metavar="EST", help="estimated TUM file (e.g. poses_tum.txt)")
    t.add_argument("gt", metavar="GT", help="ground-truth TUM file")
    t.add_argument("--align", choices=("sim3", "se3", "none"), default="sim3", help="default: %(default)s")
    t.add_argument("--match", choices=("timestamp", "order"), default="timestamp",
                   help="pair poses by nearest timestamp (default) or by row order")
    t.add_argument("--max-diff", type=float, default=0.01, help="timestamp tolerance in seconds (default: 0.01)")
    t.add_argument("--delta", type=int, default=1, help="RPE frame distance (default: 1)")
    t.add_argument("--json", action="store_true", help="print one JSON object")
    t.set_defaults(func=cmd_eval_trajectory)
    dp = esub.add_parser("depth", help="video depth Abs Rel and δ<1.25 with per-sequence scale (and shift)")
    dp.add_argument("pred", metavar="PRED", help="folder of .npy depth maps (e.g. OUT/depth) or a (T,H,W) .npy")
    dp.add_argument("gt", metavar="GT", help="folder of .npy (or 16-bit .png with --png-scale) or a (T,H,W) .npy")
    dp.add_argument("--max-depth", type=float, default=None, help="ignore GT at or beyond this depth")
    dp.add_argument("--png-scale", type=float, default=None, help="GT PNG units per metre (TUM: 5000)")
    dp.add_argument("--json", action="store_true", help="print one JSON object")
    dp.set_defaults(func=cmd_eval_depth)
    pt = esub.add_parser("points", help="Accuracy, Completion, Normal Consistency of two PLY point clouds")
    pt.add_argument("pred", metavar="PRED.ply")
    pt.add_argument("gt", metavar="GT.ply")
    pt.add_argument("--k", type=int, default=30, help="neighbours for normal estimation (default: 30)")
    pt.add_argument("--max-points", type=int, default=None, help="random subset of each cloud, for speed")
    pt.add_argument("--json", action="store_true", help="print one JSON object")
    pt.set_defaults(func=cmd_eval_points)

    b = sub.add_parser("bench", help="kernel microbenchmarks (needs a GPU)")
    b.add_argument("--only", choices=tuple(BENCHES), default=None,
                   help="one benchmark; 'stream' (whole model over many frames) runs only when named")
    b.add_argument("--csv-dir", default=None, help="write each benchmark's CSV here")
    b.add_argument("--cpu", action="store_true", help="run even without a GPU")
    b.add_argument("extra", nargs=argparse.REMAINDER, help="after --: arguments passed to the scripts")
    b.set_defaults(func=cmd_bench)

    i = sub.add_parser("info", help="versions, backends, GPU")
    i.set_defaults(func=cmd_info)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``regvggt`` and ``python -m regvggt``; returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse exits on -h and on usage errors
        return int(e.code or 0)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    if args.command == "eval" and args.what is None:
        print("regvggt: error: eval needs one of: trajectory, depth, points", file=sys.stderr)
        return 2
    args._argv = argv
    try:
        return int(args.func(args) or 0)
    except InputError as e:
        print(f"regvggt: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("regvggt: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `regvggt eval ... | head`
        return 0
