"""Shared test data, tolerances and the golden fixtures."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from regvggt.ops.dispatch import BACKENDS

# Tolerances per dtype for outputs in that dtype, against the reference run on the same inputs.
OUT_TOL = {
    torch.float64: dict(atol=1e-10, rtol=1e-10),
    torch.float32: dict(atol=2e-5, rtol=2e-5),
    torch.float16: dict(atol=2e-3, rtol=2e-3),
    torch.bfloat16: dict(atol=1.6e-2, rtol=1.6e-2),
}
# LSE and saliency are accumulated in float32 by every backend.
STAT_TOL = {
    torch.float64: dict(atol=1e-10, rtol=1e-10),
    torch.float32: dict(atol=2e-5, rtol=2e-5),
    torch.float16: dict(atol=2e-4, rtol=2e-4),
    torch.bfloat16: dict(atol=2e-4, rtol=2e-4),
}


def backends_to_test(device: torch.device, dtype: torch.dtype) -> list[str]:
    """Backends to run API-level tests on; the slow Triton interpreter only for float32
    (its dtypes are covered in depth by the kernel tests)."""
    names = [n for n, b in BACKENDS.items() if not b.not_supported_reasons(device, dtype)]
    if device.type == "cpu" and dtype != torch.float32:
        names = [n for n in names if n != "triton"]
    return names


def qkv(b, sq, sk, h, d, dtype, device, cache_len=None):
    """Random q (B,Sq,H,D), k/v (B,Sk,H,D) and optionally a cache (B,H,L,D)."""
    make = lambda *shape: torch.randn(*shape, device=device).to(dtype)  # noqa: E731
    q, k, v = make(b, sq, h, d), make(b, sk, h, d), make(b, sk, h, d)
    if cache_len is None:
        return q, k, v
    return q, k, v, make(b, h, cache_len, d), make(b, h, cache_len, d)


def separated_qkv(b, sq, sk, h, d, dtype, device, salient=8, boost=3.0):
    """q, k, v where a random subset of keys per head gets far more attention.

    Saliency values then differ by large gaps, so top-k choices cannot flip with rounding.
    """
    q, k, v = qkv(b, sq, sk, h, d, dtype, device)
    direction = torch.randn(b, 1, h, d, device=device)
    q = (q.float() * 0.3 + direction).to(dtype)
    k = k.float() * 0.3
    for bi in range(b):
        for hi in range(h):
            rows = torch.randperm(sk, device=device)[:salient]
            weights = torch.linspace(1.0, 2.0, salient, device=device)[:, None]
            k[bi, rows, hi] += boost * weights * direction[bi, 0, hi] / direction[bi, 0, hi].norm()
    return q, k.to(dtype), v


# ----------------------------------------------------------------------------- golden fixtures

DATA = Path(__file__).resolve().parent / "data"
GOLDEN_RTOL = 1e-6
GOLDEN_OUTPUTS = ["pose_enc", "depth", "depth_conf", "world_points", "world_points_conf", "last_tokens"]


def load_golden(*names: str) -> dict:
    """The golden fixtures ``tests/data/<name>`` merged into one dict. A missing one skips the test, except
    under CI: the golden comparison is the proof of the model and of each baseline, so CI never skips it."""
    paths = [DATA / n for n in names]
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        (pytest.fail if os.environ.get("CI") else pytest.skip)(f"golden fixture not found: {missing}")
    merged: dict = {}
    for p in paths:
        merged.update(torch.load(p, weights_only=True))  # fixtures are data: tensors, numbers, strings
    return merged


def golden_model(fixture: dict):
    """The fixture's model: built from its config, its official-named state_dict loaded strictly."""
    from regvggt.model import StreamVGGT

    model = StreamVGGT.from_config(fixture["config"])
    model.load_state_dict(fixture["state_dict"], strict=True)
    return model


def assert_matches_golden(pred: dict, ref: dict, name: str, frame: int) -> None:
    """One output of one frame against the reference code's, to GOLDEN_RTOL of each value (plus 1e-12 of
    the largest); the reference keeps depth's trailing channel, (H, W, 1)."""
    ours = pred[name][0][..., None] if name == "depth" else pred[name][0]
    theirs = ref[name]
    assert ours.dtype == torch.float64, f"frame {frame} {name}: {ours.dtype}"
    assert ours.shape == theirs.shape, f"frame {frame} {name}: shape {tuple(ours.shape)} vs {tuple(theirs.shape)}"
    err = (ours - theirs).abs()
    bound = GOLDEN_RTOL * theirs.abs() + 1e-12 * theirs.abs().max()
    worst = (err / theirs.abs().max()).max().item()
    assert bool((err <= bound).all()), f"frame {frame} {name}: max error {worst:.3e} relative to max |ref|"


def write_images(folder, n=2, size=(70, 56), seed=0, names=None, prefix="frame_", low=0, high=255, paint=None) -> str:
    """``n`` random RGB PNGs of ``size`` (w, h) in ``folder`` (made if missing) -> its path. ``names`` replaces
    ``<prefix><i>.png``; pixels in [low, high); ``paint(array)`` edits each frame before it is saved."""
    from PIL import Image

    os.makedirs(folder, exist_ok=True)
    rng = np.random.default_rng(seed)
    for name in names or [f"{prefix}{i}.png" for i in range(n)]:
        pixels = rng.integers(low, high, (size[1], size[0], 3), dtype=np.uint8)
        if paint is not None:
            paint(pixels)
        Image.fromarray(pixels).save(os.path.join(folder, name))
    return str(folder)


def reconstruct(capsys, ckpt, inp, out, *extra):
    """``regvggt reconstruct INP`` on the CPU with the tiny checkpoint ``ckpt`` (conftest's) -> (code, out, err)."""
    return run_cli(capsys, "reconstruct", inp, "--checkpoint", ckpt[0], "--config", ckpt[1], "--out", out,
                   "--device", "cpu", *extra)


def read_run_json(out) -> dict:
    return json.loads((Path(out) / "run.json").read_text())


def run_cli(capsys, *argv):
    """``regvggt ARGV`` in-process -> (exit code, stdout, stderr); no traceback may reach the user."""
    from regvggt.app.cli.main import main

    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return code, out, err


def random_model(cfg, seed=0):
    """A float64 model of sizes ``cfg`` whose every parameter matters (default init leaves tokens at 0 and
    layer scales small)."""
    from regvggt.model import StreamVGGT

    torch.manual_seed(seed)
    model = StreamVGGT.from_config(cfg)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("gamma"):
                p.uniform_(0.3, 1.0)
            elif "token" in name or name.endswith("pos_embed"):
                p.normal_(0.0, 0.5)
    return model.double()


def torchrun(ranks: int, *argv, cwd=None, timeout: float = 300) -> str:
    """``torchrun --standalone --nproc-per-node RANKS ARGV`` on CPU ranks -> its stderr; fails the test on a
    non-zero exit, and on a timeout kills the ranks too (each rank is its own process group's member)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", TRITON_INTERPRET="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(ranks),
           *map(str, argv)]
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)
    try:
        _, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        raise
    assert proc.returncode == 0, stderr[-4000:]
    return stderr
