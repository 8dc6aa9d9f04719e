"""User-facing errors and the ``regvggt: ...`` lines on stderr.

An :class:`InputError` is a problem with what the user asked for (a missing
file, a bad option, a checkpoint that does not fit); the command prints it
as one ``regvggt: error: ...`` line, without a traceback, and exits with 2.

Every message line starts on a line of its own, also while a progress bar
is drawn on stderr: the bar registers a guard (:func:`set_message_guard`)
that ends or clears its line before a message and redraws it afterwards.
"""

from __future__ import annotations

import contextlib
import sys
from typing import Callable, ContextManager, Optional


class InputError(Exception):
    """A problem with the user's input, reported as one line without a traceback."""


class MissingExtra(InputError):
    """An optional dependency is not installed."""

    def __init__(self, module: str, purpose: str, extra: str = "cli"):
        super().__init__(
            f"{purpose} needs the '{module}' package, which is not installed: "
            f"pip install {module if module != 'PIL' else 'pillow'}  (part of regvggt's '{extra}' extra)"
        )


def require_pil():
    """Import Pillow's ``Image`` or raise :class:`MissingExtra`."""
    try:
        from PIL import Image
    except ImportError:
        raise MissingExtra("PIL", "reading and writing images") from None
    return Image


def one_line(e: BaseException) -> str:
    """An exception's message with its whitespace (newlines included) collapsed."""
    return " ".join(str(e).split())


_guard: Optional[Callable[[], ContextManager]] = None


def set_message_guard(guard: Optional[Callable[[], ContextManager]]) -> None:
    """Install (or, with None, remove) the context manager every message line is printed inside."""
    global _guard
    _guard = guard


def _print(line: str) -> None:
    with (_guard() if _guard is not None else contextlib.nullcontext()):
        print(line, file=sys.stderr, flush=True)


def warn(msg: str) -> None:
    _print(f"regvggt: warning: {msg}")


def info(msg: str) -> None:
    _print(f"regvggt: {msg}")
