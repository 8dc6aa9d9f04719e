"""Start-up benchmark: how long a fresh process takes to its first frames, with empty caches and warm ones.

Per policy setting (``bench_stream.py``'s keys: ``regvggt`` is what ``reconstruct`` runs with no
flags, ``regvggt-compile`` adds ``--compile``), two fresh Python processes in turn each build the
full-size model (random weights) and stream random 518x392 frames. Both use one set of cache folders
that starts empty (Triton's compiled kernels, inductor's, the CUDA driver's JIT cache), so the first
process is the cold start and the second the warm one; a stream precompiles the Triton variants the
package ships (``regvggt/kernels/variants.json``) in forked workers before its first frame. A third
(``cold-no-precompile``) starts cold with cache folders of its own and ``REGVGGT_PRECOMPILE=0``:
each variant compiles at its first launch; a fourth (``cold-unshipped``) starts cold with
``REGVGGT_SHIPPED_KERNELS=0``: the kernels the package built (``regvggt/kernels/compiled/``) are not copied
into the empty cache, the workers compile them all; ``--workers 4,8`` adds cold starts with that many
precompiling workers. ``--cache-probe`` adds, after the cold start, one start per cache folder in
folders of its own holding only that folder, copied from the cold start's (``cold-with-its-triton-cache``
and so on): which cache a cold start's extra time is in. The cold start's variants are written beside the CSV, as
``variants_<policy>.json``, in the form the package ships them.

Each process reports, in seconds: ``import_s`` (torch and regvggt), ``build_s`` (the model on the
device), ``session_s`` (``model.stream``), ``frame1_s`` (the eager first frame: it waits for the
precompiling workers, its kernels compile or load here), ``frame2_s`` (the CUDA-graph capture),
``steady_ms`` (median of the frames after the third), and from the process's spawn
``to_first_frame_s`` and ``to_steady_s`` (the end of frame 2, after which frames run at speed);
``triton_compile_s`` / ``triton_kernels``: the time and count of the Triton JIT's compiles (or loads
from its disk cache, when warm), ``triton_slowest`` the kernels that took longest in total (``name
seconds xcount``, at most five); ``seeded``: the variants copied from the kernels compiled with the package;
``precompiled`` / ``precompile_s``: the variants the session precompiled and the seconds from its start to
the last worker's end. Frames are timed on the host,
synchronized.

    python benchmarks/bench_start.py [--policies regvggt,regvggt-compile] [--frames 10] [--workers 4,8]
        [--cache-probe] [--csv benchmarks/out/start.csv]
    python benchmarks/bench_start.py --tiny   # a tiny model on any device: checks the script
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

FIELDS = ["policy", "start", "import_s", "build_s", "session_s", "frame1_s", "frame2_s", "steady_ms", "to_first_frame_s",
          "to_steady_s", "triton_compile_s", "triton_kernels", "triton_slowest", "seeded",
          "precompiled", "precompile_s", "status"]
RESULT = "bench_start result: "  # the child's one line of JSON on stdout
CACHES = {"TRITON_CACHE_DIR": "triton", "TORCHINDUCTOR_CACHE_DIR": "inductor", "CUDA_CACHE_PATH": "cuda"}
SCRIPT = Path(__file__).resolve()


def _bench_stream():
    """bench_stream.py beside this script (benchmarks/ is no package): its settings and model."""
    if str(SCRIPT.parent) not in sys.path:
        sys.path.insert(0, str(SCRIPT.parent))
    import bench_stream

    return bench_stream


def time_triton_compiles() -> dict:
    """Count the Triton JIT's compiles from now on, through its hooks: -> a dict whose ``seconds`` (from the
    hook before each compile to the one after: compiling, or loading from the disk cache) and ``kernels``
    grow, and ``by_kernel`` maps each kernel's name to [seconds, compiles]. Inductor's kernels
    (``compile=True``) do not go through these hooks."""
    stats = {"seconds": 0.0, "kernels": 0, "by_kernel": {}}
    try:
        from triton import knobs
    except ImportError:
        return stats
    started = []

    def before(**_):
        started.append(time.perf_counter())

    def after(fn=None, **_):
        seconds = time.perf_counter() - started.pop()
        stats["seconds"] += seconds
        stats["kernels"] += 1
        total = stats["by_kernel"].setdefault(getattr(fn, "name", "?"), [0.0, 0])
        total[0] += seconds
        total[1] += 1

    knobs.runtime.jit_cache_hook, knobs.runtime.jit_post_compile_hook = before, after
    return stats


def child(policy_key: str, frames: int, tiny: bool, spawned: float, record: str | None = None) -> dict:
    """One fresh process's start: -> the times of ``FIELDS`` (seconds, ``steady_ms`` in ms). ``record``:
    a path to write the Triton variants the frames compile or load (``{"triton": version, "variants":
    [spec, ...]}``, as ``regvggt.kernels.precompile.read_variants`` reads them)."""
    t0 = time.perf_counter()
    import torch

    bench_stream = _bench_stream()
    compiles = time_triton_compiles()
    imported = time.perf_counter()
    device, (height, width) = bench_stream.bench_device("bench_start", tiny)
    model = bench_stream.build_model(tiny, device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    sync()
    built = time.perf_counter()
    recorder = contextlib.nullcontext([])
    if record and device.type == "cuda":
        from regvggt.kernels.precompile import recording

        recorder = recording()
    _, make, stream_kw = bench_stream.POLICIES[policy_key]
    stream_kw = dict(stream_kw)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    with bench_stream.without(stream_kw.pop("without", ())), recorder as specs:
        opened = time.perf_counter()
        session = model.stream(policy=make(), device=device, dtype=dtype, expected_frames=frames, **stream_kw)
        sync()
        session_s = time.perf_counter() - opened
        gen = torch.Generator(device=device).manual_seed(0)
        ends, seconds = [], []  # ends: the clock (shared with the parent) at the end of frames 1 and 2
        for frame in range(frames):
            image = torch.rand(1, 3, height, width, device=device, generator=gen)
            begin = time.perf_counter()
            session.step(image)
            sync()
            seconds.append(time.perf_counter() - begin)
            if frame < 2:
                ends.append(time.time())
    precompiled = {}
    if device.type == "cuda":
        from regvggt.kernels.precompile import warm_start

        job = warm_start(device)  # the session's, once per process
        precompiled = dict(seeded=job.seeded)
        if job.specs:
            precompiled.update(precompiled=len(job.specs), precompile_s=job.seconds)
    if record:
        triton_version = sys.modules["triton"].__version__ if specs else None  # specs: Triton ran
        Path(record).write_text(json.dumps({"triton": triton_version, "variants": specs}, indent=0))
    return dict(**precompiled, import_s=imported - t0, build_s=built - imported, session_s=session_s,
                frame1_s=seconds[0], frame2_s=seconds[1],
                steady_ms=statistics.median(seconds[3:]) * 1e3, to_first_frame_s=ends[0] - spawned,
                to_steady_s=ends[1] - spawned, triton_compile_s=compiles["seconds"],
                triton_kernels=compiles["kernels"], triton_slowest=slowest(compiles["by_kernel"]))


def slowest(by_kernel: dict, count: int = 5) -> str:
    """``{name: [seconds, compiles]}`` -> ``"name 3.1 x4, ..."``, the ``count`` longest in total."""
    ranked = sorted(by_kernel.items(), key=lambda item: -item[1][0])[:count]
    return ", ".join(f"{name} {seconds:.1f} x{n}" for name, (seconds, n) in ranked)


def run_start(policy_key: str, frames: int, tiny: bool, caches: Path, timeout: float, extra=(), env=None) -> dict:
    """Spawn one process with the cache folders under ``caches``, the child's ``extra`` arguments and
    ``env``'s variables -> its times, or a status saying why none."""
    inherited = {k: v for k, v in os.environ.items()  # each start sets its own
                 if k not in ("REGVGGT_PRECOMPILE", "REGVGGT_SHIPPED_KERNELS")}
    env = dict(inherited, **(env or {}), **{name: str(caches / sub) for name, sub in CACHES.items()})
    cmd = [sys.executable, str(SCRIPT), "--child", policy_key, "--frames", str(frames), *extra]
    cmd += ["--tiny"] if tiny else []
    spawned = time.time()
    try:
        done = subprocess.run(cmd + ["--spawned", repr(spawned)], env=env, capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired:
        return dict(status=f"timed_out_after_{timeout:g}s")
    lines = [line for line in done.stdout.splitlines() if line.startswith(RESULT)]
    if done.returncode != 0 or not lines:
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
        return dict(status=f"failed (exit {done.returncode}): {tail[0][:200]}")
    return dict(json.loads(lines[-1][len(RESULT):]), status="ok")


def report(row: dict) -> None:
    """One start's line."""
    if row["status"] != "ok":
        print(f"  {row['policy']} {row['start']}: {row['status']}")
        return
    print(f"  {row['policy']:<22} {row['start']}: first frame {row['to_first_frame_s']:.1f} s after spawn (import "
          f"{row['import_s']:.1f}, build {row['build_s']:.1f}, session {row['session_s']:.1f}, frame 1 "
          f"{row['frame1_s']:.1f}), at speed after "
          f"{row['to_steady_s']:.1f} s (capture {row['frame2_s']:.1f}), then {row['steady_ms']:.1f} ms per frame; "
          f"Triton: {row['triton_kernels']} kernels compiled or loaded in {row['triton_compile_s']:.1f} s"
          + (f" ({row['triton_slowest']})" if row.get("triton_slowest") else "")
          + (f"; {row['seeded']} seeded from the package's compiled kernels" if row.get("seeded") else "")
          + (f"; {row['precompiled']} precompiled in {row['precompile_s']:.1f} s from the session's start"
             if row.get("precompiled") else ""))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", default="regvggt,regvggt-compile",
                    help="comma list of bench_stream.py's policy keys (default: regvggt,regvggt-compile)")
    ap.add_argument("--frames", type=int, default=10, help="frames per process, at least 4 (default 10)")
    ap.add_argument("--csv", default="benchmarks/out/start.csv")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds one process may take (default 300)")
    ap.add_argument("--tiny", action="store_true", help="tiny random model: a functional check on any device")
    ap.add_argument("--no-baseline", action="store_true",
                    help="leave out the cold starts without precompiling (REGVGGT_PRECOMPILE=0) and without the "
                         "compiled kernels (REGVGGT_SHIPPED_KERNELS=0)")
    ap.add_argument("--workers", default="",
                    help="comma list of precompile worker counts, a cold start each (REGVGGT_PRECOMPILE=n)")
    ap.add_argument("--cache-probe", action="store_true",
                    help="after the cold start, a start per cache folder with only that one, copied from the cold start's")
    ap.add_argument("--child", metavar="POLICY", help=argparse.SUPPRESS)
    ap.add_argument("--record", help=argparse.SUPPRESS)  # the child writes its Triton variants here
    ap.add_argument("--spawned", type=float, help=argparse.SUPPRESS)  # the parent's clock at the spawn
    args = ap.parse_args(argv)
    if args.frames < 4:
        ap.error(f"--frames must be at least 4 (frame 1, the capture, and steady frames), got {args.frames}")
    if args.child:
        spawned = time.time() if args.spawned is None else args.spawned
        print(RESULT + json.dumps(child(args.child, args.frames, args.tiny, spawned, args.record)))
        return 0

    import torch

    bench_stream = _bench_stream()
    keys = [k.strip() for k in args.policies.split(",") if k.strip()]
    # the settings of RegVGGT(), not the equal-budget baselines (their knob needs a stream length)
    settings = [k for k, (_, make, _) in bench_stream.POLICIES.items() if callable(make)]
    unknown = [k for k in keys if k not in settings]
    if unknown:
        ap.error(f"--policies: unknown {unknown}; choose from {settings}")
    if bench_stream.bench_device("bench_start", args.tiny) is None:
        return 0
    gpu = torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu"
    print(f"bench_start: {gpu}, torch {torch.__version__}, {args.frames} frames per process"
          + (" (tiny model)" if args.tiny else ""))
    out = Path(args.csv)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=FIELDS)
        writer.writeheader()
        for key in keys:
            with tempfile.TemporaryDirectory(prefix="regvggt-start-") as folder:  # ours: removed after
                variants = Path(folder) / "variants.json"  # what the cold start compiled
                # (start, its cache folders, the child's arguments, its environment, the one cache folder it
                # starts with, copied from the cold start's, or None)
                starts = [("cold", "shared", ["--record", str(variants)], {}, None)]
                if args.cache_probe:
                    starts += [(f"cold-with-its-{sub}-cache", f"probe-{sub}", [], {}, sub) for sub in CACHES.values()]
                starts.append(("warm", "shared", [], {}, None))
                if not args.no_baseline:
                    starts.append(("cold-no-precompile", "baseline", [], {"REGVGGT_PRECOMPILE": "0"}, None))
                    starts.append(("cold-unshipped", "unshipped", [], {"REGVGGT_SHIPPED_KERNELS": "0"}, None))
                for n in filter(None, args.workers.split(",")):
                    starts.append((f"cold-{n}-workers", f"workers{n}", [], {"REGVGGT_PRECOMPILE": n}, None))
                for start, caches, extra, env, seed in starts:
                    if seed is not None and (Path(folder) / "shared" / seed).exists():
                        shutil.copytree(Path(folder) / "shared" / seed, Path(folder) / caches / seed)
                    times = run_start(key, args.frames, args.tiny, Path(folder) / caches, args.timeout, extra, env)
                    row = dict(policy=bench_stream.POLICIES[key][0], start=start,
                               **{k: round(v, 3) if isinstance(v, float) else v for k, v in times.items()})
                    writer.writerow(row)
                    fh.flush()
                    report(row)
                    if start == "cold" and variants.exists():  # kept beside the CSV: a list to ship
                        (out.parent / f"variants_{key}.json").write_text(variants.read_text())
    print(f"rows: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
