"""User-facing errors and the ``regvggt: ...`` lines on stderr.

An :class:`InputError` is a problem with what the user asked for (a missing
file, a bad option, a checkpoint that does not fit); the command prints it
as one ``regvggt: error: ...`` line, without a traceback, and exits with 2.
"""

from __future__ import annotations

import sys


class InputError(Exception):
    """A problem with the user's input, reported as one line without a traceback."""


class MissingExtra(InputError):
    """An optional dependency is not installed."""

    def __init__(self, module: str, purpose: str, extra: str = "cli"):
        super().__init__(
            f"{purpose} needs the '{module}' package, which is not installed: "
            f"pip install {module if module != 'PIL' else 'pillow'}  (or: pip install regvggt[{extra}])"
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


def warn(msg: str) -> None:
    print(f"regvggt: warning: {msg}", file=sys.stderr, flush=True)


def info(msg: str) -> None:
    print(f"regvggt: {msg}", file=sys.stderr, flush=True)
