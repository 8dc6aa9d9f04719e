"""``regvggt demo``: memory and latency of FullCache vs RegVGGT, with no checkpoint and no download.

The demo renders its own sequence — a camera moving through a textured box
("a room"), with parallax and rotation — and streams every frame through two
sessions of one randomly initialised StreamVGGT, one per memory policy, side
by side. It reports KV tokens, KV bytes and latency per frame as a table, a
CSV and a PNG plot. With random weights the predictions are meaningless: the
demo measures memory and speed, it does not reconstruct anything.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from ..memory import FullCache, regvggt_budget
from ..model import StreamVGGT, StreamVGGTConfig
from .errors import InputError, info, require_pil, warn
from .inputs import preprocessed_size
from .plots import plot_memory
from .runtime import (
    dtype_name,
    load_config_arg,
    make_regvggt,
    model_config,
    resolve_device,
    resolve_dtype,
    tokens_per_frame,
)
from .writers import CsvWriter

# A reduced model for the CPU: the official 24 global layers (so the regulated
# layers 10..16 exist) at width 64, with a 2-block DINO and small DPT heads.
SMALL_CONFIG = StreamVGGTConfig.tiny(img_size=252, depth=24).to_dict()

RANDOM_WEIGHTS_NOTE = (
    "NOTE: the model has RANDOM weights. This demo measures KV memory and latency only; "
    "its outputs are not a reconstruction. For real results run "
    "'regvggt reconstruct INPUT --checkpoint lch01/StreamVGGT --out DIR'."
)

# --------------------------------------------------------------------------- #
# Synthetic sequence
# --------------------------------------------------------------------------- #

def _value_noise(gen: torch.Generator, size: int, octaves: int = 6) -> torch.Tensor:
    """``(3, size, size)`` smooth colour noise in [0, 1] (sum of upsampled random grids)."""
    out = torch.zeros(1, 3, size, size)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 2 ** (o + 2)
        grid = torch.rand(1, 3, cells, cells, generator=gen)
        out += amp * F.interpolate(grid, size=(size, size), mode="bicubic", align_corners=False)
        total += amp
        amp *= 0.6
    out = out / total
    out = (out - out.amin()) / (out.amax() - out.amin() + 1e-8)
    return out[0]


class SyntheticScene:
    """A camera flying through a textured box, rendered by ray casting.

    Each of the 6 walls has its own procedural texture (colour noise, grid
    lines, a tint), so consecutive frames overlap with real parallax.

    Args:
        width, height: frame size in pixels.
        frames: sequence length (the camera path is one loop over it).
        seed: texture seed.
    """

    def __init__(self, width: int, height: int, frames: int, seed: int = 0, texture_size: int = 256,
                 device: torch.device | str = "cpu"):
        self.w, self.h, self.n = width, height, max(frames, 1)
        gen = torch.Generator().manual_seed(seed)
        faces = []
        for f in range(6):
            tex = _value_noise(gen, texture_size)
            hue = torch.tensor([math.cos(f * 1.05), math.cos(f * 1.05 + 2.1), math.cos(f * 1.05 + 4.2)])
            tex = 0.55 * tex + 0.45 * (0.5 + 0.5 * hue)[:, None, None]
            lines = torch.zeros(texture_size)
            lines[:: texture_size // 8] = 1.0
            lines[1 :: texture_size // 8] = 1.0
            mask = torch.maximum(lines[None, :], lines[:, None])
            faces.append(tex * (1 - 0.6 * mask))
        self.device = torch.device(device)
        self.atlas = torch.cat(faces, dim=2)[None].clamp(0, 1).to(self.device)  # (1, 3, S, 6S)
        self.half = torch.tensor([3.0, 2.0, 4.0], device=self.device)  # box half-extent (x, y, z)
        self._other = torch.tensor([[1, 2], [0, 2], [0, 1]], device=self.device)
        f = 0.9 * width
        v, u = torch.meshgrid(torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij")
        rays = torch.stack([(u - width / 2) / f, (v - height / 2) / f, torch.ones_like(u)], -1)
        self.rays = rays.to(self.device)  # (H, W, 3) camera ray directions

    def pose(self, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Camera-to-world rotation ``(3, 3)`` and centre ``(3,)`` of frame ``t``."""
        s = 2 * math.pi * t / self.n
        yaw, pitch = 0.9 * s + 0.4 * math.sin(3 * s), 0.15 * math.sin(2 * s)
        cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
        r_yaw = torch.tensor([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        r_pitch = torch.tensor([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
        centre = torch.tensor([1.2 * math.sin(s), 0.3 * math.sin(2 * s), 1.5 * math.sin(s) * math.cos(s)])
        return r_yaw @ r_pitch, centre

    def frame(self, t: int) -> torch.Tensor:
        """Frame ``t`` as ``(3, H, W)`` float32 in [0, 1]."""
        r, c = (x.to(self.device) for x in self.pose(t))
        d = self.rays @ r.T  # (H, W, 3) world ray directions
        safe = torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
        t_hit = (torch.sign(safe) * self.half - c) / safe  # distance to each axis' wall, > 0 inside
        dist, axis = t_hit.min(dim=-1)  # (H, W)
        p = c + dist[..., None] * d
        positive = torch.gather(d, -1, axis[..., None])[..., 0] > 0
        face = 2 * axis + positive.long()
        # The two coordinates on the hit wall, scaled to [-1, 1].
        other = self._other[axis]  # (H, W, 2)
        uv = torch.gather(p, -1, other) / self.half[other]
        x = ((face.float() + (uv[..., 0].clamp(-1, 1) + 1) / 2) / 6) * 2 - 1
        grid = torch.stack([x, uv[..., 1].clamp(-1, 1)], -1)[None]
        img = F.grid_sample(self.atlas, grid, mode="bilinear", padding_mode="border", align_corners=False)[0]
        shade = 1.0 / (1.0 + 0.08 * dist)  # farther walls darker, a cue the eye reads as depth
        return (img * shade).clamp(0, 1).float().contiguous()


# --------------------------------------------------------------------------- #
# The demo command
# --------------------------------------------------------------------------- #

def _series() -> dict:
    return {"frame": [], "tokens": [], "kv_mib": [], "latency_ms": []}


def _timed_step(session, img, device) -> float:
    """One frame through ``session``; its latency in ms (the GPU synchronised before and after)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t0 = time.perf_counter()
    with torch.no_grad():
        session.step(img)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return (time.perf_counter() - t0) * 1e3


class _Race:
    """The sessions streaming side by side, their per-frame series, and the ones that ran out of memory."""

    def __init__(self, model, policies: dict, device, dtype):
        self.device = device
        self.sessions = {name: model.stream(policy=p, device=device, dtype=dtype, outputs_to_cpu=False)
                         for name, p in policies.items()}
        self.series = {name: _series() for name in policies}
        self.stopped: dict[str, str] = {}
        self.last_rep: dict = {}

    def step(self, t: int, img) -> tuple[dict, list[str]]:
        """Frame ``t`` through every session still running: its CSV row and table cells."""
        row, cells = {"frame": t}, []
        for name, sess in self.sessions.items():
            if name in self.stopped:
                cells.append(f"{self.stopped[name]:>36}")
                continue
            try:
                ms = _timed_step(sess, img, self.device)
            except torch.cuda.OutOfMemoryError:
                self.stopped[name] = f"out of memory at frame {t}"
                self.sessions[name] = None
                torch.cuda.empty_cache()
                warn(f"{name}: out of GPU memory at frame {t}; continuing with the other policy")
                cells.append(f"{self.stopped[name]:>36}")
                continue
            rep = sess.memory()
            self.last_rep[name] = rep
            tokens = int(sum(rep.tokens_per_layer))
            s = self.series[name]
            s["frame"].append(t)
            s["tokens"].append(tokens)
            s["kv_mib"].append(rep.bytes / 2**20)
            s["latency_ms"].append(ms)
            row.update({f"{name}_tokens": tokens, f"{name}_kv_bytes": rep.bytes, f"{name}_latency_ms": f"{ms:.3f}"})
            cells.append(f"{tokens:>17d} {rep.bytes / 2**20:>9.2f} {ms:>8.1f}")
        return row, cells

    @property
    def all_stopped(self) -> bool:
        return len(self.stopped) == len(self.sessions)


def _build_model(args, device):
    """The randomly initialised model: ``--config``, else the official size or :data:`SMALL_CONFIG`."""
    size = args.size if args.size != "auto" else ("full" if device.type == "cuda" else "small")
    cfg = load_config_arg(getattr(args, "config", None))
    if cfg is None:
        cfg = {} if size == "full" else dict(SMALL_CONFIG)
    torch.manual_seed(args.seed)
    # Build the weights straight on the GPU: initialising 1B parameters on the CPU is slow.
    with torch.device(device) if device.type == "cuda" else contextlib.nullcontext():
        model = StreamVGGT.from_config(cfg)
    official = size == "full" and not getattr(args, "config", None)
    return model, official


def _summary(race: _Race, n_tok: int, retention: float) -> str | None:
    """The closing lines: memory ratio, later-frame latency, RegVGGT's memory against its formula."""
    full, reg = race.series["FullCache"], race.series["RegVGGT"]
    if not reg["frame"]:
        return None
    last = reg["frame"][-1]
    lines = [f"after {last + 1} frames:"]
    if full["frame"] and full["frame"][-1] == last:
        ratio = full["kv_mib"][-1] / max(reg["kv_mib"][-1], 1e-12)
        lines.append(f"  KV memory  FullCache {full['kv_mib'][-1]:.2f} MiB   RegVGGT {reg['kv_mib'][-1]:.2f} MiB"
                     f"   ({ratio:.1f}x smaller)")
    half = len(reg["latency_ms"]) // 2
    for name, s in race.series.items():
        if len(s["latency_ms"]) > 1:
            tail = s["latency_ms"][max(1, half):]
            lines.append(f"  {name:<9}  median latency of the later frames {np.median(tail):.1f} ms")
    if "RegVGGT" in race.last_rep:
        # The paper's memory formula for regulated layers, against what the session reports.
        expect = regvggt_budget(n_tok, last + 1, retention)
        got = max(race.last_rep["RegVGGT"].tokens_per_layer)
        mark = "as expected" if got == expect else "UNEXPECTED"
        lines.append(f"  RegVGGT    largest layer memory {got} tokens per head; N + (t-1)*floor(γN) = {expect} "
                     f"({mark})")
    for name, why in race.stopped.items():
        lines.append(f"  {name}: {why}")
    return "\n".join(lines)


def run(args) -> int:
    """Run the demo for parsed ``regvggt demo`` arguments; returns the exit code."""
    print(RANDOM_WEIGHTS_NOTE, file=sys.stderr, flush=True)
    device = resolve_device(args.device)
    dtype = resolve_dtype(args.dtype, device)
    frames = args.frames if args.frames is not None else (200 if device.type == "cuda" else 30)
    if frames < 1:
        raise InputError(f"--frames must be >= 1, got {frames}")
    if not 0 < args.retention <= 1:
        raise InputError(f"--retention must be in (0, 1], got {args.retention}")

    model, official = _build_model(args, device)
    mcfg = model_config(model)
    width = args.width or int(mcfg["img_size"])
    w, h = preprocessed_size(640, 480, target=width, patch=int(mcfg["patch_size"]))
    n_tok = tokens_per_frame(mcfg, w, h)
    scene = SyntheticScene(w, h, frames, seed=args.seed, device=device)
    n_params = sum(p.numel() for p in model.parameters())
    info(f"model: {'official StreamVGGT size' if official else 'reduced'}"
         f" ({n_params / 1e6:.1f}M parameters, random weights) on {device} ({dtype_name(dtype)})")
    info(f"sequence: {frames} synthetic frames of {w}x{h} ({n_tok} tokens per frame)")

    policies = {"FullCache": FullCache(), "RegVGGT": make_regvggt(args.retention, int(mcfg["depth"]))}
    race = _Race(model, policies, device, dtype)
    os.makedirs(args.out, exist_ok=True)
    csv_path = os.path.join(args.out, "demo_memory.csv")
    png_path = os.path.join(args.out, "demo_memory.png")
    cols = ["frame"] + [f"{n}_{c}" for n in policies for c in ("tokens", "kv_bytes", "latency_ms")]
    writer = CsvWriter(csv_path, cols)
    every = max(1, frames // 10)
    header = f"{'frame':>6} | " + " | ".join(f"{n + ' tokens':>17} {'KV MiB':>9} {'ms':>8}" for n in policies)
    print(header)
    print("-" * len(header))
    save_dir = getattr(args, "save_frames", None)
    if save_dir:
        os.makedirs(save_dir, exist_ok=True)
        Image = require_pil()
    interrupted = False
    try:
        for t in range(frames):
            img = scene.frame(t).to(device)
            if save_dir:
                arr = (img.permute(1, 2, 0).cpu().numpy() * 255 + 0.5).astype(np.uint8)
                Image.fromarray(arr).save(os.path.join(save_dir, f"{t:06d}.png"))
            row, cells = race.step(t, img)
            writer.write(row)
            if t < 2 or (t + 1) % every == 0 or t == frames - 1:
                print(f"{t:>6} | " + " | ".join(cells), flush=True)
            if race.all_stopped:
                break
    except KeyboardInterrupt:
        interrupted = True
        warn("interrupted; summarizing the frames done so far")
    finally:
        writer.close()

    print()
    summary = _summary(race, n_tok, args.retention)
    if summary:
        print(summary)
    try:
        plot_memory(race.series, png_path,
                    f"regvggt demo: FullCache vs RegVGGT (γ={args.retention}), random weights, {w}x{h}, {device}")
        info(f"wrote {csv_path} and {png_path}")
    except InputError as e:
        warn(f"{png_path} not written: {e}")
        info(f"wrote {csv_path}")
    print(RANDOM_WEIGHTS_NOTE, file=sys.stderr)
    return 130 if interrupted else 0
