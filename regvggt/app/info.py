"""Versions, devices and which kernel backends run here (and why the others do not).

:func:`report` is what ``python -m regvggt.info`` and ``regvggt info``
print; :func:`versions` and :func:`device_info` go into ``run.json``.
"""

from __future__ import annotations

import json
import os
import platform
import sys

import torch

from .. import __version__, settings
from ..ops import gather_append
from ..ops.dispatch import AUTO_ORDER, BACKENDS, select_backend


def _version(module: str) -> str:
    try:
        return __import__(module).__version__
    except Exception as exc:
        return f"not installed ({type(exc).__name__})"


def versions() -> dict:
    """Versions of regvggt, torch, CUDA, numpy, python and, where installed, Pillow and Triton."""
    import numpy

    out = {"regvggt": __version__, "torch": torch.__version__, "cuda": torch.version.cuda,
           "numpy": numpy.__version__, "python": platform.python_version()}
    for mod, name in (("PIL", "pillow"), ("triton", "triton")):
        try:
            out[name] = __import__(mod).__version__
        except Exception:
            pass
    return out


def device_info(device: torch.device) -> dict:
    """The device a run uses: name, memory or threads, and the backend bfloat16 ops get there."""
    d = {"device": str(device)}
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        d.update(name=p.name, total_memory_bytes=p.total_memory, capability=f"{p.major}.{p.minor}")
    else:
        d.update(name=platform.processor() or platform.machine(), threads=torch.get_num_threads())
    try:
        d["backend"] = select_backend(device, torch.bfloat16).name
    except (RuntimeError, ValueError):
        pass
    return d


def extension_ops() -> dict[str, list[str]]:
    """Each C++ op of ``regvggt._C`` -> the dispatch keys it has kernels for, e.g. ``["CPU", "CUDA"]``."""
    if not gather_append.available():
        return {}
    ops = {}
    for qualified in sorted(n for n in torch._C._dispatch_get_all_op_names() if n.startswith("regvggt::")):
        name = qualified.split("::", 1)[1]
        keys = [k for k in ("CPU", "CUDA") if torch._C._dispatch_has_kernel_for_dispatch_key(qualified, k)]
        if keys:  # ops registered from Python (Triton, reference) have CompositeExplicitAutograd kernels only
            ops[name] = keys
    return ops


def _extension_lines() -> list[str]:
    if not gather_append.available():
        return [f"extension regvggt._C: not built ({gather_append.unavailable_reason()})"]
    ext = gather_append._C
    built = ext.torch_version() if hasattr(ext, "torch_version") else "unknown"
    running = torch.__version__.split("+")[0]
    lines = [f"extension regvggt._C: built against torch {built}, CUDA ops "
             + ("yes" if ext.has_cuda() else "no (built without CUDA)")
             + ("" if built in ("unknown", running) else f"; torch {running} runs it: rebuild against it")]
    if ext.has_cuda():
        archs = ext.cuda_archs() if hasattr(ext, "cuda_archs") else ""
        shown = ", ".join(f"sm_{a[:-1]}" for a in archs.split(",") if a) or "unknown"
        lines.append(f"  compiled for {shown}" + ("" if torch.cuda.is_available() else "; no GPU visible"))
        lines.append("  native launches (repeated public calls replayed with cuLaunchKernel): "
                     + ("yes" if hasattr(ext, "KernelProgram") else "no (an older build: reinstall)"))
    for name, keys in extension_ops().items():
        lines.append(f"  op regvggt::{name}: {', '.join(keys)}")
    return lines


def _backend_lines(device: torch.device) -> list[str]:
    lines = [f"backends for {device.type} tensors (bfloat16):"]
    for name in AUTO_ORDER:
        reasons = BACKENDS[name].not_supported_reasons(device, torch.bfloat16)
        lines.append(f"  {name:<10} " + ("available" if not reasons else "unavailable: " + "; ".join(reasons)))
    try:
        chosen = select_backend(device, torch.bfloat16).name
    except (RuntimeError, ValueError) as exc:
        chosen = f"none ({exc})"
    lines.append(f"  -> selected: {chosen}")
    return lines


def _processes(n: int) -> str:
    return f"{n} worker process" + ("" if n == 1 else "es")


def _precompile_lines() -> list[str]:
    """The shipped Triton variants (``regvggt.kernels.precompile``): for which Triton and cards, whether this
    Triton uses them, how many of this GPU's are in Triton's cache, and ``REGVGGT_PRECOMPILE``."""
    try:
        import triton

        from ..kernels import precompile
    except Exception:  # no Triton: nothing is compiled at all
        return []
    if not precompile.SHIPPED.exists():
        return ["shipped Triton variants: none in this installation (launches compile their own)"]
    recorded = json.loads(precompile.SHIPPED.read_text())
    specs = recorded.get("variants", [])
    archs = sorted({json.loads(spec)["options"].get("arch", "?") for spec in specs})
    line = f"shipped Triton variants: {len(specs)} for Triton {recorded.get('triton')} ({', '.join(archs)})"
    usable = precompile.read_variants(precompile.SHIPPED)
    if not usable:
        line += f"; not used with Triton {triton.__version__} (launches compile their own)"
    elif torch.cuda.is_available():
        target = precompile.current_target()
        mine = precompile.for_target(usable, target)
        try:
            cached = sum(precompile.is_cached(spec, target) for spec in mine)
            line += f"; {cached} of the {len(mine)} for sm{target.arch} in Triton's cache"
        except Exception as exc:  # a variant no kernel of this installation matches
            line += f"; Triton's cache not read ({type(exc).__name__}: {exc})"
    setting, workers = precompile.workers_setting()
    if workers == 0:
        when = "no (REGVGGT_PRECOMPILE=0)"
    elif os.environ.get("TRITON_INTERPRET", "0") == "1":
        when = "no (TRITON_INTERPRET=1: nothing is compiled)"
    elif not hasattr(os, "fork"):
        when = "no (no fork on this platform)"
    elif workers is not None:
        when = f"in {_processes(workers)} (REGVGGT_PRECOMPILE={setting})"
    else:
        when = f"in {_processes(precompile.default_workers())} (the CPUs less one)" + (
            f"; REGVGGT_PRECOMPILE={setting!r} is not a number, ignored" if setting else "")
    return [line, _compiled_line(), f"  precompiled when a CUDA stream opens: {when}"]


def _compiled_line() -> str:
    """The kernels compiled when the package was built (``regvggt.kernels.compiled_cache``), and whether this
    Triton can load them."""
    from ..kernels import compiled_cache

    index = compiled_cache.read_index()
    if index is None:
        return "  compiled with the package: none (built without Triton, or REGVGGT_SKIP_KERNEL_CACHE=1)"
    line = (f"  compiled with the package: {len(index['entries'])} kernels for sm{index['target'][1]}, "
            f"Triton {index['triton']}")
    if not compiled_cache.enabled():
        return line + f"; not used ({compiled_cache.SWITCH}=0)"
    try:
        usable = index.get("installation") == compiled_cache.installation_hash()
    except Exception as exc:
        return line + f"; Triton's installation not hashed ({type(exc).__name__}: {exc})"
    return line + ("; copied into Triton's cache when a stream opens" if usable
                   else "; not used: this Triton installation is not the one that built them")


def report() -> str:
    """The whole report, one fact per line."""
    lines = [
        f"regvggt {__version__}",
        f"python {platform.python_version()} ({sys.executable})",
        f"torch {torch.__version__} (CUDA {torch.version.cuda or 'none'})",
        f"triton {_version('triton')}",
        *_extension_lines(),
        *_precompile_lines(),
    ]
    devices = [torch.device("cpu")]
    if torch.cuda.is_available():
        for i in range(torch.cuda.device_count()):
            p = torch.cuda.get_device_properties(i)
            lines.append(f"cuda:{i} {p.name}, {p.total_memory / 2**30:.1f} GiB, sm_{p.major}{p.minor}, "
                         f"{p.multi_processor_count} SMs")
        devices.append(torch.device("cuda", 0))
    else:
        lines.append("GPU: none visible (torch.cuda.is_available() is False)")
    lines.append(settings.describe())
    for device in devices:
        lines += _backend_lines(device)
    return "\n".join(lines)


def main() -> int:
    print(report())
    return 0
