"""The shipped variants' kernels: compiled when the package is built, copied into Triton's cache at a stream's start.

A process with an empty Triton cache compiles every kernel variant it launches (``precompile`` moves that
into worker processes; it still costs a cold start several seconds). ``build(dest)`` compiles the variants
of ``variants.json`` for the target they were recorded for into an empty Triton cache when the package is
built (``setup.py``), and keeps of each kernel what a launch loads: its metadata and cubin (the
intermediate IRs stay behind). ``seed()`` copies them into this process's Triton cache where it lacks them,
but only when the installed Triton is the one that compiled them: a kernel's cache key begins with the hash
of Triton's installation (``triton_key``), so an entry seeded under its key is the one this machine's JIT
would have written there. The C launchers are not shipped: they are compiled against this machine's CUDA
driver and Python, by ``precompile``'s workers, which find the seeded kernels and build only those.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from unittest import mock

SHIPPED_CACHE = Path(__file__).with_name("compiled")  # built beside this module (setup.py), with an index.json
SWITCH = "REGVGGT_SHIPPED_KERNELS"  # 0: streams leave the shipped kernels out
_INDEX = "index.json"
_KEPT_SUFFIXES = (".json", ".cubin", ".hsaco")  # what a launch loads; the __grp__ files are rewritten when seeded


def enabled() -> bool:
    """Whether streams copy the shipped kernels into Triton's cache (``REGVGGT_SHIPPED_KERNELS`` is not 0)."""
    return os.environ.get(SWITCH, "1") != "0"


def installation_hash() -> str:
    """sha256 of Triton's ``triton_key()``: what begins every kernel's key in its cache (0.3 to 0.7 s at the
    first call of a process; ``precompile.hash_triton_installation`` computes it ahead)."""
    from triton.runtime.cache import triton_key

    return hashlib.sha256(triton_key().encode("utf-8")).hexdigest()


def build(dest: Path, specs, target, workers: int | None = None) -> dict:
    """Compile ``specs`` for ``target`` into an empty Triton cache (``precompile`` in spawned workers) and
    keep its kernels under ``dest`` (replaced) -> the index written to ``dest/index.json``. Raises
    RuntimeError when a variant does not compile."""
    from . import precompile

    dest = Path(dest)
    if dest.exists() and not (dest / _INDEX).exists():
        raise RuntimeError(f"{dest} exists and is not a shipped kernel cache: not replacing it")
    with tempfile.TemporaryDirectory(prefix="regvggt-kernels-") as tmp:
        cache = Path(tmp) / "cache"
        env = {"TRITON_CACHE_DIR": str(cache), "TRITON_INTERPRET": "0"}
        # read by the spawned workers and by the key computation here
        with mock.patch.dict(os.environ, env):
            # each spawned worker imports torch (~0.4 GB): at most 8 of them, however many CPUs the build has
            job = precompile.precompile(specs, target=target, workers=workers or min(8, os.cpu_count() or 1))
            failed = job.wait()
        if failed or job.unknown:
            raise RuntimeError(f"not compiled: {failed or job.unknown}")
        entries = []
        staged = Path(tmp) / "compiled"
        for entry in sorted(p for p in cache.iterdir() if p.is_dir()):
            groups = sorted(f.name[len("__grp__"):] for f in entry.glob("__grp__*"))
            if len(groups) != 1:  # not a kernel (a launcher, the driver's module)
                continue
            files = sorted(f.name for f in entry.iterdir() if f.is_file() and f.suffix in _KEPT_SUFFIXES
                           and not f.name.startswith("__grp__"))
            (staged / entry.name).mkdir(parents=True)
            for name in files:
                shutil.copy2(entry / name, staged / entry.name / name)
            # the key as get_cache_manager takes it (hex; the folder is named by its base32)
            key = base64.b32decode(entry.name + "=" * (-len(entry.name) % 8)).hex()
            entries.append({"key": key, "folder": entry.name, "group": groups[0], "files": files})
        index = {"triton": _triton_version(), "installation": installation_hash(),
                 "target": [target.backend, target.arch, target.warp_size], "entries": entries}
        (staged / _INDEX).write_text(json.dumps(index, indent=1) + "\n")
        if dest.exists():
            shutil.rmtree(dest)
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copytree(staged, dest)
    return index


def read_index(path: Path = SHIPPED_CACHE) -> dict | None:
    """The shipped cache's index, or None where none was built."""
    try:
        return json.loads((Path(path) / _INDEX).read_text())
    except (OSError, ValueError):
        return None


def seed(path: Path = SHIPPED_CACHE, target=None) -> set[str]:
    """Copy the shipped kernels this process's Triton cache lacks into it -> the cache keys written (none when
    none ship, they were built for another ``target`` than the one given, the installed Triton is not the one
    that built them, or the cache holds them all)."""
    from triton.runtime.cache import get_cache_manager

    index = read_index(path)
    if (index is None or (target is not None and index.get("target") != [target.backend, target.arch,
                                                                          target.warp_size])
            or index.get("installation") != installation_hash()):
        return set()
    written = set()
    for entry in index["entries"]:
        manager, group = get_cache_manager(entry["key"]), entry["group"]
        if group in (manager.get_group(group) or {}):
            continue
        children = {name: manager.put((Path(path) / entry["folder"] / name).read_bytes(), name)
                    for name in entry["files"]}
        manager.put_group(group, children)  # last: a lookup finds the group only once its files are there
        written.add(entry["key"])
    return written


def _triton_version() -> str:
    import triton

    return triton.__version__


def build_for_package(kernels_dir: Path, dest: Path) -> str:
    """setup.py's step: ``build`` of the variants shipped in ``kernels_dir`` for the card they were recorded
    on, run in a fresh interpreter that imports them from there -> a line saying what was built or why not.
    Never raises: without Triton or shipped variants the package just ships no compiled kernels."""
    bootstrap = (
        "import importlib.util, sys, types\n"
        "sys.modules['regvggt'] = types.ModuleType('regvggt'); sys.modules['regvggt'].__path__ = []\n"
        "def package(name, path):\n"
        "    spec = importlib.util.spec_from_file_location(name, path + '/__init__.py', "
        "submodule_search_locations=[path])\n"
        "    module = importlib.util.module_from_spec(spec); sys.modules[name] = module; "
        "spec.loader.exec_module(module)\n"
        f"package('regvggt.kernels', {str(Path(kernels_dir).resolve())!r})\n"
        "from regvggt.kernels import compiled_cache\n"
        f"print(compiled_cache._build_shipped({str(Path(dest).resolve())!r}))\n"
    )
    done = subprocess.run([sys.executable, "-c", bootstrap], capture_output=True, text=True,
                          env=dict(os.environ, TRITON_INTERPRET="0"))
    lines = (done.stdout.strip() or done.stderr.strip() or f"exit {done.returncode}").splitlines()
    return lines[-1]


def _build_shipped(dest: str) -> str:
    """In ``build_for_package``'s interpreter: ``build`` the shipped variants, or say why not."""
    try:
        import triton  # noqa: F401
        from triton.backends.compiler import GPUTarget
    except ImportError:
        return "no compiled kernels: Triton is not importable at build time"
    from . import precompile

    specs = precompile.read_variants()
    if not specs:
        return f"no compiled kernels: no shipped variants for Triton {_triton_version()}"
    arches = sorted({json.loads(s)["options"].get("arch", "") for s in specs})
    if len(arches) != 1 or not arches[0].startswith("sm"):
        return f"no compiled kernels: the shipped variants are for {arches}, one CUDA target expected"
    target = GPUTarget("cuda", int(arches[0][2:]), 32)
    try:  # a wheel without compiled kernels still works: they compile at first use
        index = build(Path(dest), precompile.for_target(specs, target), target)
    except Exception as exc:
        return f"no compiled kernels: {type(exc).__name__}: {exc}"
    return f"compiled kernels: {len(index['entries'])} kernels for sm{target.arch} into {dest}"
