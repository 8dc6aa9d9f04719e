"""Compile Triton kernel variants before their first launch, in parallel worker processes.

A process with an empty Triton cache compiles each kernel variant at its first launch, one after
another on the launching thread (Triton holds the GIL while it compiles, so threads would not
overlap them). ``precompile(specs)`` compiles the variants a run will launch in worker processes
into Triton's disk cache instead, while the caller does other work (building the model, loading
weights); each launch then finds its variant there.

A variant is the JIT's own ``specialization_data`` (the JSON ``JITFunction.preload`` reads):
the kernel's full name, argument types, constexprs, alignment attributes and compile options.
``recording()`` collects it from the compiles a run makes. Workers compile for a given target
without touching the GPU, and rebuild the compile exactly as the JIT does
(``ASTSource`` + ``compile``), so the cache keys are the JIT's. They also build what a cold process
otherwise compiles with the host's C compiler at its first launches, into the same cache: each
variant's launcher and the CUDA driver's own C module.

``warm_start()`` precompiles the variants a default stream launches where a package ships them
beside this module (``variants.json``, as ``benchmarks/bench_start.py`` records them on a GPU for one
Triton version), in forked workers, once per process; a stream waits for it before its first frame.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import os
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Iterable, Sequence

from triton import knobs

# Options that ``parse_options`` derives from the target and the installation (libdevice's path):
# left out of a spec, so one recorded elsewhere compiles here as this machine's JIT would.
_DERIVED = ("arch", "extern_libs")
SHIPPED = Path(__file__).with_name("variants.json")
_RECORD = "precompiled: "  # a worker's line per variant on stdout


@contextlib.contextmanager
def recording():
    """``with recording() as specs:`` -> the ``specialization_data`` of every kernel variant the JIT
    compiles or loads from its cache inside, in order, each once (other post-compile hooks still run)."""
    specs: list[str] = []
    previous = knobs.runtime.jit_post_compile_hook

    def record(**kwargs):
        spec = kwargs["compile"]["specialization_data"]
        if spec not in specs:
            specs.append(spec)
        if previous is not None:
            previous(**kwargs)

    knobs.runtime.jit_post_compile_hook = record
    try:
        yield specs
    finally:
        knobs.runtime.jit_post_compile_hook = previous


def current_target():
    """The current CUDA device's Triton target (``GPUTarget``), as Triton's driver names it. On NVIDIA
    cards it is read from torch, so that the driver's C module (``cuda_utils``, compiled at the driver's
    first use in a cold cache) is left to a worker instead of the caller's thread."""
    import torch
    from triton.backends.compiler import GPUTarget

    if torch.version.hip is None:
        major, minor = torch.cuda.get_device_capability()
        return GPUTarget("cuda", major * 10 + minor, 32)
    from triton.runtime import driver

    return driver.active.get_current_target()


def for_target(specs: Iterable[str], target) -> list[str]:
    """The specs recorded for ``target``'s architecture (a list may hold several cards')."""
    arch = f"sm{target.arch}"  # as parse_options names it
    return [s for s in specs if json.loads(s)["options"].get("arch", arch) == arch]


def _source(spec: str, target):
    """spec -> (``ASTSource``, parsed options, backend): what ``JITFunction._do_compile`` passes to ``compile``."""
    import triton.language as tl
    from triton.compiler import ASTSource, make_backend

    data = json.loads(spec)
    module, _, name = data["name"].rpartition(".")
    fn = getattr(importlib.import_module(module), name)
    constexprs = {
        tuple(path): tl.dtype(value) if tl.dtype.is_dtype(value)
        else tl.constexpr(value["constexpr"]) if isinstance(value, dict) and "constexpr" in value else value
        for path, value in zip(data["constant_keys"], data["constant_vals"])
    }
    attrs = {tuple(path): value for path, value in zip(data["attrs_keys"], data["attrs_vals"])}
    signature = {k: _tuples(v) for k, v in data["signature"].items()}
    options = {k: tuple(v) if isinstance(v, list) else v for k, v in data["options"].items() if k not in _DERIVED}
    backend = make_backend(target)
    return ASTSource(fn, signature, constexprs, attrs), backend.parse_options(options), backend


def _tuples(value):
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def cache_key(spec: str, target) -> tuple[str, str]:
    """``spec``'s variant for ``target`` -> (its key in Triton's disk cache, its metadata file there), as
    ``compile`` computes them."""
    from triton.compiler.compiler import get_cache_key
    from triton.runtime.jit import get_cache_invalidating_env_vars

    src, options, backend = _source(spec, target)
    options = backend.parse_options(dict(options.__dict__, **src.parse_options()))
    key = get_cache_key(src, backend, options, env_vars=get_cache_invalidating_env_vars())
    return hashlib.sha256(key.encode("utf-8")).hexdigest(), f"{src.name[:150]}.json"


def is_cached(spec: str, target) -> bool:
    """Whether Triton's disk cache holds ``spec``'s variant compiled for ``target`` (a launch would load it)."""
    return _in_cache(*cache_key(spec, target))


def _in_cache(key: str, metadata: str) -> bool:
    from triton.runtime.cache import get_cache_manager

    return (get_cache_manager(key).get_group(metadata) or {}).get(metadata) is not None


def _compile(spec: str, target) -> None:
    """Compile ``spec`` for ``target`` into the disk cache, with its launcher (``_build_launcher``)."""
    from triton.compiler import compile

    src, options, _ = _source(spec, target)
    kernel = compile(src, target=target, options=options.__dict__)
    if target.backend == "cuda":
        _build_launcher(src, kernel.metadata)


def _build_launcher(src, metadata) -> None:
    """Build into the disk cache the C launcher that a variant's first launch compiles with the host's C
    compiler (a fraction of a second per kernel signature, on the launching thread). Best effort: where
    it cannot be built here (no ``libcuda`` on this machine), the first launch builds it, as without this."""
    from triton.backends.nvidia.driver import CudaLauncher

    with contextlib.suppress(Exception):
        CudaLauncher(src, metadata)


def _build_driver_module() -> None:
    """Build into the disk cache the C module Triton's CUDA driver compiles at its first use. Best effort."""
    from triton.backends.nvidia.driver import CudaUtils

    with contextlib.suppress(Exception):
        CudaUtils()


class Precompile:
    """Variants compiling in worker processes (``precompile``'s result); ``wait()`` for them.
    ``specs``: those started; ``unknown``: those left out because no kernel of this installation
    matches them (renamed, or another version's).

    ``start="spawn"``: workers are fresh interpreters (``python -m regvggt.kernels.precompile``), not
    multiprocessing's, which would import the caller's main script again (it need not guard its top
    level); each imports torch and the kernels first. ``start="fork"`` (POSIX): copies of this process,
    its modules already imported, forked from the calling thread; they only compile (no CUDA call) and
    leave with ``os._exit``. Either way they run ``WORKER_NICENESS`` below the caller's CPU priority."""

    seeded = 0  # variants ``warm_start`` copied into Triton's cache from the shipped compiled kernels

    def __init__(self, specs: Sequence[str], target, workers: int, unknown: Sequence[str] = (),
                 start: str = "spawn"):
        if start not in ("spawn", "fork"):
            raise ValueError(f"start must be 'spawn' or 'fork', got {start!r}")
        self.specs = list(specs)
        self.unknown = list(unknown)
        self.started = time.perf_counter()
        # per worker: its specs, its output once it ended, how to stop it
        self._workers: list[dict] = [{"specs": self.specs[i::workers], "stdout": "", "why": ""}
                                     for i in range(min(workers, len(self.specs)))]
        if self._workers and getattr(target, "backend", None) == "cuda":
            self._workers[0]["driver_module"] = True  # one worker builds the driver's C module too
        if start == "fork":
            for worker in self._workers:
                self._fork(worker, target)
        run = self._spawned if start == "spawn" else self._forked
        self._threads = [threading.Thread(target=run, args=(w, target), daemon=True) for w in self._workers]
        for thread in self._threads:
            thread.start()

    @staticmethod
    def _spawned(worker: dict, target) -> None:
        env = dict(os.environ, TRITON_INTERPRET="0")  # workers compile; they launch nothing
        argv = [sys.executable, "-m", __name__, json.dumps([target.backend, target.arch, target.warp_size]),
                json.dumps(worker.get("driver_module", False))]
        proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                env=env, text=True)
        worker["stop"] = proc.kill
        worker["stdout"], stderr = proc.communicate(json.dumps(worker["specs"]))
        worker["why"] = (stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1]
        worker["ended"] = time.perf_counter()

    @staticmethod
    def _fork(worker: dict, target) -> None:
        """Fork a worker from the calling thread; its reader thread (``_forked``) collects its output."""
        read, write = os.pipe()
        with warnings.catch_warnings():  # 3.12+ warns of forking a threaded process: the copy only compiles
            warnings.simplefilter("ignore", DeprecationWarning)
            pid = os.fork()
        if pid == 0:  # the copy: compile, report, leave without running this process's exit handlers
            try:
                os.close(read)
                with os.fdopen(write, "w") as out:
                    _compile_all(worker["specs"], target, out, worker.get("driver_module", False))
            finally:
                os._exit(0)
        os.close(write)
        worker["pid"], worker["read"] = pid, read
        worker["stop"] = lambda: os.kill(pid, 9)

    @staticmethod
    def _forked(worker: dict, target) -> None:
        with os.fdopen(worker["read"]) as out:
            worker["stdout"] = out.read()
        try:
            worker["why"] = f"exit status {os.waitpid(worker['pid'], 0)[1]}"
        except ChildProcessError:  # reaped by the caller's own handler (SIGCHLD ignored, a wait() elsewhere)
            worker["why"] = "its exit status was taken elsewhere"
        worker["ended"] = time.perf_counter()

    @property
    def seconds(self) -> float | None:
        """From the start to the last worker's end; None while one runs (0.0 with none)."""
        ends = [w.get("ended") for w in self._workers]
        return None if None in ends else max(ends, default=self.started) - self.started

    def wait(self, timeout: float | None = None) -> list[tuple[str, str]]:
        """Block until every worker ended -> [(spec, error)] for the variants that did not compile
        (a launch compiles those itself, as without precompiling). After ``timeout`` seconds the
        workers are stopped and TimeoutError raised."""
        deadline = None if timeout is None else time.monotonic() + timeout
        for thread in self._threads:
            thread.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
            if thread.is_alive():
                for worker in self._workers:
                    if "stop" in worker:
                        worker["stop"]()
                raise TimeoutError(f"precompile: {len(self.specs)} variants not compiled in {timeout} s")
        failed = []
        for worker in self._workers:
            done = set()
            for line in worker["stdout"].splitlines():
                if not line.startswith(_RECORD):  # something a compile printed
                    continue
                record = json.loads(line[len(_RECORD):])
                done.add(record["spec"])
                if "error" in record:
                    failed.append((record["spec"], record["error"]))
            failed += [(spec, f"worker ended before it: {worker['why']}") for spec in worker["specs"]
                       if spec not in done]
        return failed


def default_workers() -> int:
    """The CPUs less one, at most 16, shared among the processes torchrun starts on this host
    (``LOCAL_WORLD_SIZE``: every rank precompiles the same variants into one cache)."""
    try:
        local = max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    except ValueError:
        local = 1
    return max(1, min(16, (os.cpu_count() or 2) - 1) // local)


def workers_setting() -> tuple[str, int | None]:
    """``REGVGGT_PRECOMPILE`` as set and as read: 0 turns precompiling off, a number is that many
    workers, None (unset, or not a number) ``default_workers()``. Read at each call: a program may set it
    after importing regvggt."""
    setting = os.environ.get("REGVGGT_PRECOMPILE", "")
    return setting, int(setting) if setting.isdigit() else None


_hashing: threading.Thread | None = None  # hash_triton_installation's thread, once per process


def hash_triton_installation() -> None:
    """Start computing, in a daemon thread (once per process), the hash of Triton's installation that
    begins every key of its disk cache (``triton_key``: its compiler's sources and the 415 MB
    ``libtriton``; 0.3 to 0.7 s). A process otherwise computes it at its first cache lookup, on that
    thread: a stream's start (``precompile`` checks the cache) or its first launch. Reading and hashing
    release the GIL, so the thread overlaps what the caller does meanwhile (building the model, loading
    a checkpoint). ``precompile`` waits for it, so that its workers fork with the hash computed."""
    global _hashing
    if _hashing is None and os.environ.get("TRITON_INTERPRET", "0") != "1":
        from triton.runtime.cache import triton_key

        _hashing = threading.Thread(target=triton_key, name="regvggt-triton-key", daemon=True)
        _hashing.start()


def precompile(specs: Iterable[str], *, target=None, workers: int | None = None, start: str = "spawn",
               launchers_for: Iterable[str] = ()) -> Precompile:
    """Start compiling, in ``workers`` processes (default: ``default_workers()``) started as
    ``start`` says (``Precompile``), those of ``specs`` recorded for ``target`` (default: the current
    CUDA device's) that Triton's disk cache lacks; returns at once. Nothing starts when the cache holds
    them all (a warm start), nor in Triton's interpreter. ``launchers_for``: cache keys of variants the
    cache holds without their launchers (just seeded, ``seed_shipped``): their workers find the kernel
    and build the launcher."""
    if os.environ.get("TRITON_INTERPRET", "0") == "1":
        return Precompile([], None, 0)
    if _hashing is not None:
        _hashing.join()
    target = current_target() if target is None else target
    missing, unknown = [], []
    launchers_for = set(launchers_for)
    for spec in for_target(specs, target):
        try:
            key, metadata = cache_key(spec, target)
            if key in launchers_for or not _in_cache(key, metadata):
                missing.append(spec)
        except Exception:  # its kernel is not in this installation (or not as recorded)
            unknown.append(spec)
    if workers is None:
        workers = default_workers()
    return Precompile(missing, target, workers, unknown, start)


def read_variants(path: Path = SHIPPED) -> list[str]:
    """The specs of a variants file (``{"triton": version, "variants": [spec, ...]}``, as
    ``benchmarks/bench_start.py`` records them; default: the one shipped beside this module) when
    recorded with the Triton installed here, else [] (another version's kernels need not be the ones
    it JITs); [] where there is none."""
    import triton

    if not Path(path).exists():
        return []
    recorded = json.loads(Path(path).read_text())
    return list(recorded["variants"]) if recorded.get("triton") == triton.__version__ else []


_warm_starts: dict = {}  # target -> the Precompile of its shipped variants


def warm_start(device=None) -> Precompile:
    """``precompile(read_variants(), start="fork")`` for ``device``'s target (a CUDA device, default
    the current one), once per process and target: later calls get the same job. It first copies the
    kernels compiled when the package was built into Triton's cache (``seed_shipped``): the workers then
    only build those variants' launchers. An empty one for a device of another type, in the interpreter, with
    ``REGVGGT_PRECOMPILE=0`` (a positive number: that many workers instead of ``precompile``'s default),
    where processes cannot fork (spawned workers, each importing torch first, finish later than compiling
    at first launch), or where it cannot start (a warning says why); launches then compile their variants
    themselves, as without it. Never raises."""
    import torch

    device = torch.device("cuda") if device is None else torch.device(device)
    setting, workers = workers_setting()
    if (device.type != "cuda" or os.environ.get("TRITON_INTERPRET", "0") == "1" or not hasattr(os, "fork")
            or workers == 0):
        return Precompile([], None, 0)
    if setting and workers is None:
        warnings.warn(f"REGVGGT_PRECOMPILE must be 0 (off) or a number of workers, got {setting!r}: "
                      "using the default", stacklevel=2)
    try:
        specs = read_variants()
        if not specs:  # none ship for this Triton: nothing to ask the driver
            return Precompile([], None, 0)
        with torch.cuda.device(device):
            target = current_target()
        if target not in _warm_starts:
            seeded = seed_shipped(target)
            _warm_starts[target] = precompile(specs, target=target, start="fork", workers=workers,
                                              launchers_for=seeded)
            _warm_starts[target].seeded = len(seeded)
        return _warm_starts[target]
    except Exception as exc:
        warnings.warn(f"precompiling the shipped Triton kernels failed, they compile at first launch: {exc}",
                      stacklevel=2)
        return Precompile([], None, 0)


def seed_shipped(target) -> set[str]:
    """``compiled_cache.seed()`` where the shipped compiled kernels are for ``target`` and
    ``REGVGGT_SHIPPED_KERNELS`` is not 0 -> the cache keys written (a warning, and none, where seeding fails)."""
    from . import compiled_cache

    if _hashing is not None:  # the installation's hash, which the seeding compares, is being computed
        _hashing.join()
    if not compiled_cache.enabled():
        return set()
    try:
        return compiled_cache.seed(target=target)
    except Exception as exc:  # a cache that cannot be written: the workers compile everything, as without it
        warnings.warn(f"the shipped compiled kernels were not copied into Triton's cache: {exc}", stacklevel=3)
        return set()


WORKER_NICENESS = 10  # the workers' CPU yields to the process they compile for (its session, its first frame)


def _compile_all(specs: Sequence[str], target, out, driver_module: bool = False) -> None:
    """In a worker: compile each spec, writing a ``_RECORD`` line per spec to ``out`` as each ends;
    with ``driver_module``, first build the driver's C module (``_build_driver_module``)."""
    with contextlib.suppress(OSError, AttributeError):  # no nice() on this platform: as fast as the caller
        os.nice(WORKER_NICENESS)
    if driver_module:
        _build_driver_module()
    for spec in specs:
        try:
            _compile(spec, target)
            record = {"spec": spec}
        except Exception as exc:
            record = {"spec": spec, "error": f"{type(exc).__name__}: {exc}"}
        out.write(_RECORD + json.dumps(record) + "\n")
        out.flush()


def _worker(target_fields: str, driver_module: str) -> None:
    """A spawned worker: the JSON list of specs on stdin, its records on stdout."""
    from triton.backends.compiler import GPUTarget

    _compile_all(json.load(sys.stdin), GPUTarget(*json.loads(target_fields)), sys.stdout, json.loads(driver_module))


__all__ = ["Precompile", "cache_key", "current_target", "default_workers", "for_target", "hash_triton_installation",
           "is_cached", "precompile", "read_variants", "recording", "seed_shipped", "warm_start", "workers_setting"]

if __name__ == "__main__":
    _worker(sys.argv[1], sys.argv[2])
