"""``regvggt bench``: run the benchmark scripts of a source checkout's ``benchmarks/`` folder.

The scripts are not part of the installed package: they live next to it in
a checkout (or an editable install), or in ``./benchmarks``, or in the
folder ``--dir`` names. Each runs in its own Python process, with the
arguments after ``--`` and, with ``--csv-dir``, ``--csv DIR/NAME.csv``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

from ..errors import InputError, info, warn

BENCHES = {"attention": "bench_attention.py", "regulate": "bench_regulate.py", "stream": "bench_stream.py"}
DEFAULT_BENCHES = ("attention", "regulate")  # the kernel microbenchmarks; "stream" is the whole model

_CHECKOUT_ROOT = Path(__file__).resolve().parents[3]  # regvggt/app/cli/bench.py -> the checkout


def _candidates() -> list[Path]:
    return [_CHECKOUT_ROOT / "benchmarks", Path.cwd() / "benchmarks"]


def _holds_benchmarks(folder: Path) -> bool:
    return folder.is_dir() and any((folder / script).is_file() for script in BENCHES.values())


def benchmarks_dir() -> str | None:
    """The first ``benchmarks/`` folder holding any of the scripts, or None."""
    for cand in _candidates():
        if _holds_benchmarks(cand):
            return str(cand)
    return None


def _find_folder(explicit: str | None) -> str:
    if explicit is not None:
        if not os.path.isdir(explicit):
            raise InputError(f"--dir {explicit}: no such folder")
        return explicit
    folder = benchmarks_dir()
    if folder is None:
        looked = ", ".join(str(c) for c in _candidates())
        raise InputError(
            f"benchmarks/ not found (looked in {looked}): the benchmark scripts ship with the source checkout "
            "of regvggt, not with the installed package; run 'regvggt bench' from a checkout, "
            "or pass --dir with the folder holding bench_attention.py"
        )
    return folder


def _run_script(cmd: list[str]) -> int:
    info(f"running {' '.join(cmd)}")
    try:
        rc = subprocess.call(cmd)
    except OSError as e:
        warn(f"could not start {cmd[1]}: {e}")
        return 1
    if rc < 0:  # killed by a signal
        warn(f"{os.path.basename(cmd[1])} was killed by signal {-rc}")
        return 1
    return rc


def cmd_bench(args) -> int:
    if not torch.cuda.is_available() and not args.cpu:
        raise InputError(
            "the kernel benchmarks need a CUDA GPU and none is visible "
            "(pass --cpu to run them on CPU anyway, where the numbers mean little)"
        )
    folder = _find_folder(args.dir)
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
        worst = max(worst, _run_script(cmd))
    return worst
