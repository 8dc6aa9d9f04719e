"""``regvggt reconstruct``: cameras, depth and a point cloud of an image folder, glob or video, streamed to disk.

The run in steps: check the arguments and the input, load the model,
prepare the output folder, then stream the frames (:class:`Reconstruction`):
the first readable frame opens the session with its policy, every frame is
predicted and written to all files at once, and the end (completed,
interrupted or failed) is recorded in ``run.json``.
"""

from __future__ import annotations

import os
import shlex
import time
import warnings

import numpy as np
import torch

from ..errors import InputError, info, require_pil, warn
from ..intrinsics import as_vector, parse_intrinsics, preprocess_transform, scale_intrinsics, unproject_depth
from ..export import parse_exports
from ..inputs import Preprocessor, RawFrame, discover, iter_frames
from ..ply import background_mask, select_points
from ..runtime import dtype_name, load_config_arg, model_config, resolve_device, resolve_dtype, tokens_per_frame
from ...model.config import StreamVGGTConfig
from ...model.streamvggt import hash_triton_early, precompile_kernels
from .model import RANDOM, load_model, make_policy, policy_notes
from .outputs import RunOutputs, check_out_dir, new_run_record, now, os_error_text, prepare_out_dir, written_record
from .progress import DeferSigint, Progress


def _check_args(args) -> None:
    if args.stride < 1:
        raise InputError(f"--stride must be >= 1, got {args.stride}")
    if args.max_frames is not None and args.max_frames < 1:
        raise InputError(f"--max-frames must be >= 1, got {args.max_frames}")
    if not 0 < args.retention <= 1:
        raise InputError(f"--retention must be in (0, 1], got {args.retention}")
    if not 0 <= args.conf_percentile <= 100:
        raise InputError(f"--conf-percentile must be in [0, 100], got {args.conf_percentile}")
    for name in ("points_per_frame", "max_points"):
        if getattr(args, name) < 0:
            raise InputError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
        if getattr(args, name) == 0:
            warn(f"--{name.replace('_', '-')} 0: points.ply (and the point clouds of the exports) will hold no points")
    if args.query_stride is not None and args.query_stride < 1:
        raise InputError(f"--query-stride must be >= 1, got {args.query_stride}")
    if args.image_size is not None and args.image_size < 1:
        raise InputError(f"--image-size must be a positive multiple of the patch size (14), got {args.image_size}")
    args.intrinsics_k = None
    if getattr(args, "intrinsics", None) is not None:
        try:
            args.intrinsics_k = parse_intrinsics(args.intrinsics)
        except ValueError as e:
            raise InputError(f"--intrinsics: {e}") from None
    args.export = parse_exports(getattr(args, "export", None))
    points = getattr(args, "points", None)
    if points == "pointmap" and args.intrinsics_k is not None:
        raise InputError("--points pointmap: the point head ignores --intrinsics; with --intrinsics the points are "
                         "the depth map unprojected through that camera (--points depth, the default then)")
    args.points = points or ("depth" if args.intrinsics_k is not None else "pointmap")
    for flag, value, default in (("--colmap-camera", getattr(args, "colmap_camera", None), "per-frame"),
                                 ("--colmap-resolution", getattr(args, "colmap_resolution", None), "original")):
        if value not in (None, default) and "colmap" not in args.export:
            warn(f"{flag} {value} has no effect without --export colmap (--export is {','.join(args.export)})")
    if getattr(args, "fps", None) is not None and (not args.fps > 0 or args.stride != 1):
        raise InputError(f"--fps must be > 0 and is not combined with --stride, got --fps {args.fps} "
                         f"--stride {args.stride}")
    if getattr(args, "live_view", None) is not None:
        from ..viewer import check_listen, check_live_view

        check_live_view(args.live_view)
        check_listen(args.view_host, "--view-host")


def cmd_reconstruct(args) -> int:
    if not str(args.device).startswith("cpu"):
        hash_triton_early()  # while the inputs are checked
    specs, listed = expand_inputs(args.input)
    if listed or len(specs) > 1:
        from .reconstruct_many import reconstruct_many

        return reconstruct_many(args, specs)
    args.input = specs[0]
    # Everything that can be wrong with the input is checked before the (slow) model load.
    _check_args(args)
    require_pil()
    src = discover(args.input)
    fps = getattr(args, "fps", None)
    planned = src.planned_frames(args.stride, args.max_frames, fps=fps)
    written = written_record(args.export, not args.no_depth_png)
    check_out_dir(args.out, args.overwrite, written)
    config, device, dtype = model_setup(args)
    info(f"input: {src.describe()}; {planned if planned is not None else 'unknown number of'} frames to process")
    precompile_kernels(device)  # compiling in workers while the checkpoint loads
    model, cfg, width = load_checked(args, config)
    live = None
    if getattr(args, "live_view", None) is not None:
        from ..viewer import LiveView

        live = LiveView(args.live_view, host=args.view_host)
    try:
        code = reconstruct_one(args, src, planned, model, cfg, width, device, dtype, sinks=(live,) if live else ())
        if live is not None and code == 0:
            live.wait()  # the finished scene stays in the browser until Ctrl-C
    finally:
        if live is not None:
            live.stop()
    return code


def expand_inputs(given) -> tuple[list[str], bool]:
    """``INPUT ...`` with each ``@FILE`` replaced by the inputs it lists -> (inputs, whether a list was given).

    A list file holds one input a line; blank lines and ``#`` comments are skipped, and a relative path
    is taken from the list file's folder.
    """
    specs, listed = [], False
    for arg in [given] if isinstance(given, str) else given:
        if not arg.startswith("@"):
            specs.append(arg)
            continue
        listed, path = True, arg[1:]
        try:
            with open(path, encoding="utf-8") as f:
                lines = [ln.strip() for ln in f]
        except (OSError, UnicodeDecodeError) as e:
            raise InputError(f"INPUT {arg}: cannot read the list file ({getattr(e, 'strerror', None) or e})") from None
        entries = [ln for ln in lines if ln and not ln.startswith("#")]
        if not entries:
            raise InputError(f"INPUT {arg}: the list file names no input (one a line; # starts a comment)")
        base = os.path.dirname(path)
        specs += [e if os.path.isabs(e) or "://" in e else os.path.join(base, e) for e in entries]
    return specs, listed


def model_setup(args) -> tuple[dict | None, torch.device, torch.dtype]:
    """``--config``, ``--image-size``, ``--device``, ``--dtype``, ``--half-heads``, checked before the model load."""
    config = load_config_arg(args.config)
    if args.checkpoint == RANDOM and config is None:
        config = RANDOM_CONFIG
        info(f"--checkpoint random: the tiny sizes at {RANDOM_CONFIG['img_size']}-wide frames, so that RegVGGT "
             "keeps tokens of every frame and memory.png shows the regulation (pass --config for other sizes)")
    if args.image_size is not None and (config is not None or args.checkpoint == RANDOM):
        known = StreamVGGTConfig.from_dict(config).to_dict() if config else StreamVGGTConfig.tiny().to_dict()
        _check_image_size(args.image_size, known)  # known before the load
    device = resolve_device(args.device)
    dtype = resolve_dtype(args.dtype, device)
    if args.half_heads and dtype not in (torch.bfloat16, torch.float16):
        raise InputError(f"--half-heads runs the heads in --dtype's half precision; the run is {dtype_name(dtype)} "
                         "(pass --dtype bfloat16 or float16, the default on a GPU)")
    return config, device, dtype


def load_checked(args, config: dict | None):
    """The model, its config and the preprocessed width (``--image-size`` checked against the loaded sizes)."""
    sizes = RANDOM_SIZES if args.checkpoint == RANDOM and args.config is None else None
    model = load_model(args.checkpoint, config, sizes=sizes)
    cfg = model_config(model)
    width = args.image_size or int(cfg["img_size"])
    _check_image_size(width, cfg, say=True)
    return model, cfg, width


def reconstruct_one(args, src, planned: int | None, model, cfg: dict, width: int, device, dtype, sinks=(),
                    extra: dict | None = None, progress: bool = True, hints: bool = True) -> int:
    """Stream ``src`` into ``args.out`` (prepared here); ``extra`` goes into ``run.json``. Returns the exit code."""
    written = written_record(args.export, not args.no_depth_png)
    prepare_out_dir(args.out, args.overwrite, written)
    run = new_run_record(args, src, planned, dtype, width, cfg, device)
    if args.intrinsics_k is not None:
        run["settings"]["intrinsics"] = {"given": args.intrinsics, "fx_fy_cx_cy": as_vector(args.intrinsics_k).tolist()}
    run.update(extra or {})
    try:
        outputs = RunOutputs(args.out, run, not args.no_depth_png, exports=args.export, sinks=sinks,
                             colmap={"resolution": getattr(args, "colmap_resolution", "original"),
                                     "camera": getattr(args, "colmap_camera", "per-frame")})
    except OSError as e:  # e.g. the disk is full, or the folder was made read-only meanwhile
        raise InputError(f"--out {args.out}: cannot write the output files: {os_error_text(e, args.out)}") from None
    rec = Reconstruction(args, model, cfg, device, dtype, planned, outputs, src, progress=progress)
    code = rec.stream(iter_frames(src, args.stride, args.max_frames, fps=getattr(args, "fps", None)),
                      Preprocessor(width, int(cfg["patch_size"])))
    return rec.report(code, hints=hints)


MAX_SIZE_FACTOR = 4  # --image-size above this many times the trained width is refused
# --checkpoint random without --config: 252-wide frames are 18 x 14 patches + 5 = 257 tokens, so floor(0.01 x 257)
# = 2 tokens per frame are kept (the 56-wide tiny default has 17 tokens and keeps none: flat memory lines)
RANDOM_CONFIG = StreamVGGTConfig.tiny(img_size=252).to_dict()
RANDOM_SIZES = (f"the tiny test sizes at {RANDOM_CONFIG['img_size']}-wide frames "
                f"(StreamVGGTConfig.tiny(img_size={RANDOM_CONFIG['img_size']}))")


def _check_image_size(width: int, cfg: dict, say: bool = False) -> None:
    """``--image-size``: a multiple of the patch size (whole patches), at most 4x the trained width.

    Above the trained width it is allowed, and (``say``) warned about with
    the cost: tokens grow with the square of the width, attention with the
    fourth power.
    """
    patch, trained = int(cfg.get("patch_size", 14)), int(cfg.get("img_size", 518))
    if width < patch or width % patch:
        lo = max(patch, width // patch * patch)
        hint = f"{lo} or {lo + patch}" if lo != width else f"{lo + patch}"
        raise InputError(f"--image-size must be a positive multiple of the model's patch size {patch} "
                         f"(e.g. {hint}), got {width}")
    if width <= trained:
        return
    cost = _size_cost(width, cfg)
    if width > MAX_SIZE_FACTOR * trained:
        raise InputError(f"--image-size {width} is more than {MAX_SIZE_FACTOR}x the width the model was trained at "
                         f"({trained}); {cost}. Use at most {MAX_SIZE_FACTOR * trained // patch * patch}")
    if say:
        warn(f"--image-size {width} is above the width the model was trained at ({trained}): predictions may be "
             f"worse, and {cost}")


def _size_cost(width: int, cfg: dict) -> str:
    """What a frame ``width`` pixels wide costs against the trained width, for 4:3 frames."""
    patch, trained = int(cfg.get("patch_size", 14)), int(cfg.get("img_size", 518))

    def tokens(w: int) -> int:
        return tokens_per_frame(cfg, w, max(patch, round(0.75 * w / patch) * patch))

    n, n0 = tokens(width), tokens(trained)
    # every global layer keeps the first frame's K and V (the anchor), 2 bytes a value in bf16
    anchor = 2 * n * int(cfg.get("embed_dim", 1024)) * int(cfg.get("depth", 24)) * 2
    return (f"a 4:3 frame is {n:,} tokens ({n0:,} at {trained}), {n / n0:.0f}x the memory and {(n / n0) ** 2:.0f}x "
            f"the attention time; the first frame's K/V alone take {anchor / 2**30:.1f} GiB")


class Reconstruction:
    """One ``reconstruct`` run: the session, the per-frame loop, and the bookkeeping around it."""

    def __init__(self, args, model, cfg: dict, device, dtype, planned: int | None, outputs: RunOutputs, src=None,
                 progress: bool = True):
        self.args, self.model, self.cfg, self.src = args, model, cfg, src
        self.show_progress = progress
        self.device, self.dtype, self.planned = device, dtype, planned
        self.out, self.run = outputs, outputs.run
        self.session, self.progress = None, None
        self.series = {"frame": [], "tokens": [], "kv_mib": [], "latency_ms": []}
        self.rng = np.random.default_rng(0)  # the random subset of points per frame
        self.points_full_warned = False
        self.k_used = None  # --intrinsics scaled to the preprocessed frame, (3, 3)
        self.pre = None
        self.t_start = time.perf_counter()

    # ------------------------------------------------------------------ the loop

    def stream(self, frames, pre: Preprocessor) -> int:
        """Predict and write every frame; returns 0, or 130 on Ctrl-C. ``run.json`` records how it ended."""
        run, code = self.run, 0
        self.pre = pre
        try:
            with warnings.catch_warnings():
                # the zero per-frame budget is said by policy_notes, with the CLI's options
                warnings.filterwarnings("ignore", message=r"RegVGGT: floor\(retention")
                for raw in frames:
                    if not self._readable(raw):
                        continue
                    img = pre(raw.image, raw.name)  # (3, H, W) float32 in [0, 1]
                    if self.session is None:
                        self._open_session(raw, img, pre)
                    self._process(raw, img)
            if run["frames_done"] == 0:
                raise InputError(f"no frame of {self.args.input} could be read")
            self._check_truncated()
            run["status"] = "completed"
        except KeyboardInterrupt:
            run["status"] = "interrupted"
            code = 130
        except InputError as e:
            run["status"], run["error"] = "failed", str(e)
            raise
        except OSError as e:  # a full disk, a folder removed meanwhile: said in one line, not a traceback
            run["status"], run["error"] = "failed", os_error_text(e, self.args.out)
            raise InputError(f"{os_error_text(e, self.args.out)}; stopped after {run['frames_done']} frames, the "
                             f"files in {self.args.out} hold those (run.json records the run as failed)") from None
        except torch.cuda.OutOfMemoryError as e:
            run["status"], run["error"] = "failed", f"out of memory: {' '.join(str(e).split())[:300]}"
            raise InputError(
                f"out of GPU memory after {run['frames_done']} frames (policy {self.args.policy}); "
                "try --policy regvggt, a lower --retention, or --max-frames"
            ) from None
        except BaseException as e:
            run["status"], run["error"] = "failed", f"{type(e).__name__}: {e}"
            raise
        finally:
            self._finish()
        return code

    def _check_truncated(self) -> None:
        """A video that decodes fewer frames than it says it has (a cut file): warned and recorded in run.json."""
        src = self.src
        decoded = getattr(src, "decoded", None)
        if decoded is None:
            return
        self.run["input"]["frames_decoded"] = decoded
        if src.length is None or decoded >= src.length - (0 if src.length_exact else max(2, src.length // 50)):
            return
        done = self.run["frames_done"]
        self.run["truncated_input"] = {"frames_in_source": src.length, "frames_decoded": decoded,
                                       "frames_planned": self.planned, "frames_processed": done}
        warn(f"video {src.spec} ended after {decoded} of the {src.length} frames its header announces (the file "
             f"may be truncated): {done} frames processed of {self.planned} planned (recorded in run.json as "
             "truncated_input)")

    def _readable(self, raw: RawFrame) -> bool:
        """False for an undecodable image that ``--on-bad-image skip`` skips; ``stop`` raises."""
        if raw.image is not None:
            return True
        if self.args.on_bad_image == "stop":
            raise InputError(f"cannot read image {raw.name}: {raw.error} (pass --on-bad-image skip to skip such files)")
        warn(f"skipping unreadable image {raw.name}: {raw.error}")
        self.run["frames_skipped"].append(raw.name)
        return False

    def _open_session(self, raw: RawFrame, img: torch.Tensor, pre: Preprocessor) -> None:
        """The first frame fixes the token count, hence the policy's budget: open the session now."""
        args = self.args
        h, w = img.shape[-2:]
        n_tok = tokens_per_frame(self.cfg, w, h)
        policy, budget = make_policy(args.policy, args.retention, n_tok, self.planned, args.query_stride,
                                     depth=int(self.cfg["depth"]))
        self.run["settings"].update(image_size=[w, h], tokens_per_frame=n_tok, budget=budget, policy_repr=repr(policy))
        info(f"frames {raw.image.shape[1]}x{raw.image.shape[0]} -> {w}x{h} ({n_tok} tokens); "
             f"policy {policy!r} on {self.device} ({dtype_name(self.dtype)})")
        policy_notes(policy, n_tok, int(self.cfg["depth"]))
        if args.intrinsics_k is not None:
            self._use_intrinsics(raw, (w, h), pre)
        self.session = self.model.stream(policy=policy, device=self.device, dtype=self.dtype, outputs_to_cpu=True,
                                         cuda_graphs=False if args.no_cuda_graphs else None, compile=args.compile,
                                         heads_dtype=self.dtype if args.half_heads else None,
                                         expected_frames=self.planned)
        self.progress = Progress(self.planned, "reconstruct") if self.show_progress else _NoProgress()
        if self.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.device)

    def _use_intrinsics(self, raw: RawFrame, size: tuple[int, int], pre: Preprocessor) -> None:
        """``--intrinsics`` (pixels of the input image) -> pixels of the preprocessed frame, said and recorded."""
        h0, w0 = raw.image.shape[:2]
        *_, expect = preprocess_transform(w0, h0, pre.target, pre.patch)
        if tuple(expect) != tuple(size):  # the preprocessing and the scaling must be one rule
            raise InputError(f"--intrinsics: internal size mismatch {expect} vs {size}; please report it")
        self.k_used = scale_intrinsics(self.args.intrinsics_k, w0, h0, pre.target, pre.patch)
        used = as_vector(self.k_used)
        self.run["settings"]["intrinsics"].update(input_size=[w0, h0], used=used.tolist(), points="depth")
        info(f"--intrinsics for {w0}x{h0} input -> fx {used[0]:.2f} fy {used[1]:.2f} cx {used[2]:.2f} "
             f"cy {used[3]:.2f} at {size[0]}x{size[1]}; points unprojected from the depth map")

    def _process(self, raw: RawFrame, img: torch.Tensor) -> None:
        """Predict one frame, then write it to every file (all together, see :class:`DeferSigint`)."""
        pred, latency = self._predict(img)
        if self.k_used is not None:
            pred["intrinsic"] = self.k_used  # calibrated: the given camera, in every file
        if self.args.points == "depth":
            # the depth map seen through the frame's camera at the predicted pose, ranked by the depth head's
            # confidence; the point head's own points stay in pred (the predictions export)
            cloud = (unproject_depth(pred["depth"], pred["intrinsic"], pred["extrinsic"]), pred["depth_conf"])
        else:
            cloud = (pred["world_points"], pred["world_points_conf"])
        rep = self.session.memory()
        k = self.run["frames_done"]
        rgb = (img.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
        keep = background_mask(rgb, self.args.mask_black_bg, self.args.mask_white_bg)
        points = select_points(*cloud, rgb, self._points_to_take(), self.args.conf_percentile, self.rng,
                               return_index=True, keep=keep)
        row = self._memory_row(k, raw, latency, rep)
        transform = self.pre.transform(raw.image.shape[1], raw.image.shape[0])
        with DeferSigint():
            self.out.write_frame(k, raw, (img.shape[-1], img.shape[-2]), pred, points, row, image=rgb, cloud=cloud,
                                 transform=transform, keep=keep)
        tokens = sum(rep.tokens_per_layer)
        self.series["frame"].append(k)
        self.series["tokens"].append(tokens)
        self.series["kv_mib"].append(rep.bytes / 2**20)
        self.series["latency_ms"].append(latency)
        self.progress.update(f"KV {rep.bytes / 2**20:.1f} MiB, {latency:.0f} ms")

    def _predict(self, img: torch.Tensor) -> tuple[dict, float]:
        """The frame's predictions (first batch item, float32 numpy) and the step's latency in ms."""
        t0 = time.perf_counter()
        with torch.no_grad():
            pred = self.session.step(img.to(self.device))
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        latency = (time.perf_counter() - t0) * 1e3
        keys = ("extrinsic", "intrinsic", "depth", "depth_conf", "world_points", "world_points_conf")
        out = {name: pred[name][0].detach().float().cpu().numpy() for name in keys}
        for name in ("depth", "depth_conf"):
            out[name] = out[name].reshape(out[name].shape[0], out[name].shape[1])
        return out, latency

    def _points_to_take(self) -> int:
        """``--points-per-frame``, less once ``points.ply`` nears ``--max-points`` (said once)."""
        take = max(0, min(self.args.points_per_frame, self.args.max_points - self.out.points_count))
        # a 0 given on the command line was said at the start; this is the cap being reached
        if take == 0 and self.args.points_per_frame > 0 and self.args.max_points > 0 and not self.points_full_warned:
            warn(f"points.ply reached --max-points {self.args.max_points}; later frames add no points")
            self.points_full_warned = True
        return take

    def _memory_row(self, k: int, raw: RawFrame, latency: float, rep) -> dict:
        tokens = list(rep.tokens_per_layer)
        row = {"frame": k, "source_index": raw.index, "name": os.path.basename(raw.name),
               "timestamp": f"{raw.timestamp:.6f}", "latency_ms": f"{latency:.3f}",
               "tokens_total": sum(tokens), "tokens_max": max(tokens) if tokens else 0, "kv_bytes": rep.bytes,
               "kv_used_bytes": rep.used_bytes}
        if self.device.type == "cuda":
            row["gpu_allocated_bytes"] = torch.cuda.memory_allocated(self.device)
            row["gpu_peak_bytes"] = torch.cuda.max_memory_allocated(self.device)
        return row

    # ------------------------------------------------------------------ the end

    def _finish(self) -> None:
        """Close every file and write the final ``run.json``, however the loop ended."""
        if self.progress is not None:
            self.progress.close()
        self.out.close(self.series, self.args.policy)
        self.run["finished"] = now()
        self.run["elapsed_s"] = round(time.perf_counter() - self.t_start, 3)
        if self.pre is not None and self.pre.reshaped:
            self.run["frames_reshaped"] = self.pre.reshaped
        try:
            self.out.save_run()
        except OSError as e:  # best effort: the run's real error (e.g. a full disk) is what the user must see
            warn(f"run.json not updated: {os_error_text(e, self.args.out)}")

    def report(self, code: int, hints: bool = True) -> int:
        """The closing message (``hints``: with what to do with the folder); returns the exit code."""
        run, out = self.run, self.args.out
        done = run["frames_done"]
        if code == 130:
            if done == 0:
                info(f"interrupted before the first frame; nothing was reconstructed (run.json in {out} "
                     "records the run as interrupted)")
            else:
                info(f"interrupted after {done} frames; the files in {out} are complete up to frame {done - 1} "
                     "(see run.json)")
            return code
        fps = done / max(run["elapsed_s"], 1e-9)
        info(f"done: {done} frames in {run['elapsed_s']:.1f} s ({fps:.2f} frames/s), "
             f"{self.out.points_count} points; KV memory at the end {self.series['kv_mib'][-1]:.1f} MiB; "
             f"outputs in {out}")
        if run["frames_skipped"]:
            warn(f"{len(run['frames_skipped'])} unreadable image(s) were skipped (listed in run.json)")
        if hints:
            info(next_steps(out, self.args.export))
        return 0


class _NoProgress:
    """The per-frame progress of a rank other than 0: rank 0's job line speaks for the job."""

    def update(self, status: str) -> None:
        pass

    def close(self) -> None:
        pass


def next_steps(out: str, exports) -> str:
    """What to do with a finished run's folder: the viewer, a splatting trainer on the COLMAP model, the arrays."""
    q = shlex.quote(str(out))
    lines = ["next:", f"  browse it:          regvggt view {q}"]
    if "colmap" in exports:
        colmap = shlex.quote(os.path.join(str(out), "colmap"))
        lines += [f"  Gaussian splatting: python train.py -s {colmap}",
                  "                      (an example: graphdeco-inria/gaussian-splatting; or nerfstudio:",
                  f"                      ns-train splatfacto --data {colmap} colmap --colmap-path sparse/0)"]
    if "predictions" in exports:
        lines.append(f"  the predictions:    {os.path.join(str(out), 'predictions')}/*.npy  (np.load(..., "
                     "mmap_mode='r'); docs/cli.md, 'predictions/')")
    else:
        lines.append("  per-frame arrays:   rerun with --export predictions for VGGT-named .npy files")
    return "\n".join(lines)
