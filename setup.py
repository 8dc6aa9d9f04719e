"""Build of regvggt: Python package + optional C++/CUDA extension ``regvggt._C``.

The C++ CPU ops are always built when PyTorch is importable at build time.
The CUDA ops are added when torch has CUDA and nvcc is found (CUDA_HOME).
Environment flags:
  REGVGGT_SKIP_CUDA_BUILD=1   never build the CUDA part
  REGVGGT_FORCE_CUDA_BUILD=1  build the CUDA part even without a visible GPU
                              (still needs a CUDA-enabled torch and nvcc)
  REGVGGT_SKIP_EXT=1          build no extension at all (pure Python)
  REGVGGT_CUDA_ARCH           e.g. "9.0" (default "8.0;9.0+PTX": A100, H100/H200, newer cards
                              through the PTX; TORCH_CUDA_ARCH_LIST is not read)
  REGVGGT_SKIP_KERNEL_CACHE=1 ship no compiled Triton kernels (below)
Where Triton is importable at build time, the Triton variants a default stream launches
(kernels/variants.json) are compiled for their card and shipped (regvggt/kernels/compiled/,
``regvggt.kernels.compiled_cache``): a cold start on a machine with the same Triton then loads them
instead of compiling them.
A machine without CUDA never fails the install: the extension falls back to
CPU only, and without torch at build time to pure Python. The extension is
built against the torch found at build time, so build without isolation
(``pip install --no-build-isolation .``, ``python -m build --no-isolation``)
to build it against the torch that will run it.
"""

import glob
import importlib.util
import os
import warnings

from pathlib import Path

from setuptools import find_packages, setup
from setuptools.command.build_py import build_py

# Every package under regvggt/, plus the Triton kernels, which live in the top-level kernels/
PACKAGES = find_packages(include=["regvggt", "regvggt.*"]) + ["regvggt.kernels"]
PACKAGE_DIR = {"regvggt.kernels": "kernels"}
DEFAULT_CUDA_ARCHS = "8.0;9.0+PTX"


def _flag(name: str) -> bool:
    return os.environ.get(name, "0").lower() in ("1", "true", "yes", "on")


def extensions():
    if _flag("REGVGGT_SKIP_EXT"):
        return [], {}
    try:
        import torch
        from torch.utils import cpp_extension
    except ImportError:
        warnings.warn("regvggt: torch not importable at build time; installing without the C++ extension")
        return [], {}

    cpp_sources = sorted(glob.glob("csrc/*.cpp"))
    cu_sources = sorted(glob.glob("csrc/*.cu"))
    if not cpp_sources:
        return [], {}
    with_cuda = (
        not _flag("REGVGGT_SKIP_CUDA_BUILD")
        and torch.version.cuda is not None
        and cpp_extension.CUDA_HOME is not None
        and (torch.cuda.is_available() or _flag("REGVGGT_FORCE_CUDA_BUILD"))
    )
    if not with_cuda and cu_sources:
        why = (
            "REGVGGT_SKIP_CUDA_BUILD is set" if _flag("REGVGGT_SKIP_CUDA_BUILD")
            else "torch has no CUDA" if torch.version.cuda is None
            else "nvcc not found (CUDA_HOME)" if cpp_extension.CUDA_HOME is None
            else "no GPU visible (set REGVGGT_FORCE_CUDA_BUILD=1 to build anyway)"
        )
        warnings.warn(f"regvggt: building the CPU ops only: {why}")

    cxx = ["-O3"]
    if with_cuda:
        # TORCH_CUDA_ARCH_LIST is a machine's setting for its own JIT builds; a wheel gets the release's archs
        os.environ["TORCH_CUDA_ARCH_LIST"] = os.environ.get("REGVGGT_CUDA_ARCH") or DEFAULT_CUDA_ARCHS
        ext = cpp_extension.CUDAExtension(
            "regvggt._C",
            cpp_sources + cu_sources,
            define_macros=[("REGVGGT_WITH_CUDA", None)],
            extra_compile_args={"cxx": cxx, "nvcc": ["-O3", "--use_fast_math"]},
        )
    else:
        ext = cpp_extension.CppExtension("regvggt._C", cpp_sources, extra_compile_args={"cxx": cxx})
    cmdclass = {"build_ext": cpp_extension.BuildExtension.with_options(use_ninja=True)}
    return [ext], cmdclass


class build_py_with_kernels(build_py):
    """build_py, then the compiled Triton kernels into the built package (the source tree's kernels/ when
    installed editable)."""

    def run(self):
        super().run()
        if _flag("REGVGGT_SKIP_KERNEL_CACHE"):
            return
        here = Path(__file__).resolve().parent
        built = here / "kernels" if getattr(self, "editable_mode", False) else Path(self.build_lib) / "regvggt/kernels"
        # the module by its path (the package is not importable while it builds); it runs the compiles in a
        # fresh interpreter
        spec = importlib.util.spec_from_file_location("_regvggt_compiled_cache", here / "kernels/compiled_cache.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        print("regvggt: " + module.build_for_package(here / "kernels", built / "compiled"))


ext_modules, cmdclass = extensions()
cmdclass["build_py"] = build_py_with_kernels
# the Triton variants a default stream launches, precompiled at start (regvggt.kernels.precompile), where recorded
PACKAGE_DATA = {"regvggt.kernels": ["variants.json"]}

setup(packages=PACKAGES, package_dir=PACKAGE_DIR, package_data=PACKAGE_DATA, ext_modules=ext_modules,
      cmdclass=cmdclass)
