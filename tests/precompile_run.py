"""Run by test_precompile.py in a fresh process (Triton compiling, not interpreting):
``python tests/precompile_run.py CACHE_A CACHE_B CACHE_C`` -> one JSON line of what it saw.

A kernel variant is compiled by the JIT into cache A while recorded, then precompiled by
spawned workers into the empty cache B and by forked ones into the empty cache C; the JIT's
own compile path then finds it in each, and its launcher in B and C. Last it is built as the
package ships it (``compiled_cache.build``: the kernel, no launcher) and seeded into the empty cache
A-seeded, a worker builds its launcher there, and the JIT finds both. Without a GPU the JIT is given
a driver that only names an sm_90 target: it compiles, launches nothing; the launchers link against a
stand-in ``libcuda`` and are not loaded.
"""

import json
import os
import subprocess
import sys
import tempfile
from contextlib import nullcontext
from pathlib import Path
from unittest import mock

import torch
from triton import knobs
from triton.backends.compiler import GPUTarget
from triton.runtime import driver

if not torch.cuda.is_available():
    class TargetOnly:  # what the JIT asks the driver before it compiles
        def get_current_device(self):
            return 0

        def get_current_stream(self, device=None):
            return 0

        def get_current_target(self):
            return GPUTarget("cuda", 90, 32)

    driver.set_active(TargetOnly())
    stand_in = Path(tempfile.mkdtemp())  # a libcuda to link the launchers against (it is never loaded)
    (stand_in / "empty.c").write_text("")
    subprocess.run(["gcc", "-shared", "-o", str(stand_in / "libcuda.so.1"), str(stand_in / "empty.c")], check=True)
    (stand_in / "libcuda.so").symlink_to("libcuda.so.1")
    os.environ["TRITON_LIBCUDA_PATH"] = str(stand_in)

from regvggt.kernels import precompile  # noqa: E402
from regvggt.kernels.sum_relu import BLOCK, _sum_relu_kernel  # noqa: E402

cache_a, cache_b, cache_c = sys.argv[1:4]
target = precompile.current_target() if torch.cuda.is_available() else driver.active.get_current_target()
x = torch.zeros(3000, device="cuda" if torch.cuda.is_available() else "cpu")


def compile_in_jit():
    """The JIT's path for a launch's variant (warmup: compiled or loaded, not launched) -> its kernel."""
    _sum_relu_kernel.device_caches.clear()  # its in-memory cache: go to the disk's
    return _sum_relu_kernel.warmup(x, x, x, x, x, x.numel(), 0, HAS_BIAS=False, BLOCK=BLOCK, grid=(3,), num_warps=4,
                                   num_stages=1)


def launchers_built(kernel):
    """How many C modules the first launch of ``kernel`` compiles (0: its launcher and the driver's
    module are in the disk cache), as ``CompiledKernel._init_handles`` and the driver build them."""
    from triton.backends.nvidia import driver as cuda_driver
    from triton.runtime import build

    built = []
    compile_from_cache = build._build
    with mock.patch.object(build, "_build", lambda *a, **kw: built.append(a[0]) or compile_from_cache(*a, **kw)):
        loader = nullcontext() if torch.cuda.is_available() else mock.patch.object(
            build, "_load_module_from_path", lambda name, path: mock.MagicMock())  # the stand-in does not load
        with loader:
            cuda_driver.CudaLauncher(kernel.src, kernel.metadata)
            if hasattr(cuda_driver.CudaUtils, "instance"):
                del cuda_driver.CudaUtils.instance
            cuda_driver.CudaUtils()
    return len(built)


def jit_from_cache(name):
    """The JIT's compile of the variant, from the disk cache now set: ``seen[name + "jit_cache_hits"]`` (whether
    each compile was a cache hit) and ``seen[name + "launchers_built"]``."""
    hits = []
    knobs.compilation.listener = lambda **kw: hits.append(kw["cache_hit"])
    kernel = compile_in_jit()
    knobs.compilation.listener = None
    seen[name + "jit_cache_hits"] = hits
    seen[name + "launchers_built"] = launchers_built(kernel)


os.environ["TRITON_CACHE_DIR"] = cache_a
with precompile.recording() as specs:
    compile_in_jit()
    compile_in_jit()
os.environ["TRITON_CACHE_DIR"] = cache_b
seen = {"recorded": len(specs), "cached_before": precompile.is_cached(specs[0], target)}
job = precompile.precompile(specs, target=target, workers=2)
seen.update(started=len(job.specs), failed=job.wait(timeout=600), cached_after=precompile.is_cached(specs[0], target))
jit_from_cache("")
if hasattr(os, "fork"):
    os.environ["TRITON_CACHE_DIR"] = cache_c
    job = precompile.precompile(specs, target=target, workers=2, start="fork")
    seen["forked_failed"] = job.wait(timeout=600)
    jit_from_cache("forked_")
    os.environ["TRITON_CACHE_DIR"] = cache_b
seen["started_when_warm"] = len(precompile.precompile(specs, target=target).specs)
other_card = json.loads(specs[0])
other_card["options"]["arch"] = "sm80"
seen["for_other_card"] = len(precompile.for_target([json.dumps(other_card)], target))
renamed = json.loads(specs[0])
renamed["name"] = renamed["name"] + "_renamed"
job = precompile.precompile([json.dumps(renamed)], target=target)
seen["renamed"] = [len(job.specs), len(job.unknown)]
broken = json.loads(specs[0])
broken["constant_vals"] = [1000]  # BLOCK must be a power of two: the compile fails in the worker
job = precompile.precompile([json.dumps(broken)], target=target, workers=1)
seen["broken_failed"] = len(job.wait(timeout=600))

# the shipped compiled kernels: built into a folder, seeded into an empty cache, their launchers built by a
# worker (as warm_start runs them), then found there by the JIT
from regvggt.kernels import compiled_cache  # noqa: E402

shipped, cache_d = Path(cache_a + "-shipped"), cache_a + "-seeded"
index = compiled_cache.build(shipped, specs, target, workers=1)
os.environ["TRITON_CACHE_DIR"] = cache_d
seen["shipped_groups"] = [e["group"] for e in index["entries"]]
seen["shipped_suffixes"] = sorted({Path(f).suffix for e in index["entries"] for f in e["files"]})
seeded = compiled_cache.seed(shipped)
seen["seeded"] = [len(seeded), len(compiled_cache.seed(shipped))]  # the second finds them all there
seen["seeded_cached"] = precompile.is_cached(specs[0], target)
seen["seeded_started_without_launchers_for"] = len(precompile.precompile(specs, target=target).specs)
job = precompile.precompile(specs, target=target, workers=1, launchers_for=seeded)
seen["seeded_started"], seen["seeded_failed"] = len(job.specs), job.wait(timeout=600)
jit_from_cache("seeded_")
print(json.dumps(seen))
