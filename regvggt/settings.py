"""Process-wide settings from the environment, read once at import (never per call).

* ``REGVGGT_BACKEND``: ``reference`` | ``triton`` | ``cuda``; unset or ``auto``
  picks the first backend that supports the inputs.
* ``TRITON_INTERPRET=1``: Triton kernels run on CPU tensors in Triton's
  interpreter (a test tool; Triton itself reads it when it is imported).

A program that changes the environment after importing regvggt calls
``reload()``.
"""

from __future__ import annotations

import os

BACKEND_ENV = "REGVGGT_BACKEND"

backend: str | None = None
interpret: bool = False


def reload() -> None:
    """Read the environment again."""
    global backend, interpret
    backend = os.environ.get(BACKEND_ENV, "").strip().lower() or None
    interpret = os.environ.get("TRITON_INTERPRET", "0") == "1"


def describe() -> str:
    """One line for ``python -m regvggt.info``."""
    return (f"{BACKEND_ENV}={backend or '(unset: best available)'}  "
            f"TRITON_INTERPRET={'1' if interpret else '0'}")


reload()
