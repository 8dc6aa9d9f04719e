"""``python -m regvggt.info``: versions, devices, and which backends run here and why not."""

from __future__ import annotations

import os
import platform
import sys

import torch

from .backends import AUTO_ORDER, BACKEND_ENV, BACKENDS, select_backend


def _version(module: str) -> str:
    try:
        return __import__(module).__version__
    except Exception as exc:
        return f"not installed ({type(exc).__name__})"


def report() -> str:
    from . import __version__, _ext

    lines = [
        f"regvggt {__version__}",
        f"python {platform.python_version()} ({sys.executable})",
        f"torch {torch.__version__} (CUDA {torch.version.cuda or 'none'})",
        f"triton {_version('triton')}",
        f"extension regvggt._C: "
        + (("built, CUDA ops " + ("yes" if _ext.cuda_available() else "no")) if _ext.available()
           else f"not built ({_ext.unavailable_reason()})"),
    ]
    devices = [torch.device("cpu")]
    if torch.cuda.is_available():
        for i in range(torch.cuda.device_count()):
            p = torch.cuda.get_device_properties(i)
            lines.append(f"cuda:{i} {p.name}, {p.total_memory / 2**30:.1f} GiB, sm_{p.major}{p.minor}, {p.multi_processor_count} SMs")
        devices.append(torch.device("cuda", 0))
    else:
        lines.append("GPU: none visible (torch.cuda.is_available() is False)")
    lines.append(f"{BACKEND_ENV}={os.environ.get(BACKEND_ENV, '') or '(unset: best available)'}"
                 f"  TRITON_INTERPRET={os.environ.get('TRITON_INTERPRET', '0')}")
    for device in devices:
        lines.append(f"backends for {device.type} tensors (bfloat16):")
        for name in AUTO_ORDER:
            reasons = BACKENDS[name].not_supported_reasons(device, torch.bfloat16)
            lines.append(f"  {name:<10} " + ("available" if not reasons else "unavailable: " + "; ".join(reasons)))
        try:
            chosen = select_backend(device, torch.bfloat16).name
        except (RuntimeError, ValueError) as exc:
            chosen = f"none ({exc})"
        lines.append(f"  -> selected: {chosen}")
    return "\n".join(lines)


def main() -> int:
    print(report())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
