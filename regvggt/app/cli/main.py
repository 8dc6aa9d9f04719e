"""Entry point of ``regvggt`` and ``python -m regvggt``."""

from __future__ import annotations

import sys
import warnings


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``regvggt`` and ``python -m regvggt``; returns the exit code.

    Ctrl-C at any point from here on, the imports of the command modules
    included, ends with ``regvggt: interrupted`` and 130, without a
    traceback (``import regvggt`` loads nothing heavy: its names load on first use).
    """
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print("regvggt: interrupted", file=sys.stderr)
        return 130


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Python warnings of the library (a checkpoint's dropped keys, a policy's note) as ``regvggt: warning:`` lines."""
    from ..errors import warn

    warn(str(message))


def _main(argv: list[str] | None) -> int:
    # The command modules import torch (seconds): inside main, so that a Ctrl-C meanwhile is handled.
    from ..errors import InputError
    from .parser import build_parser

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse exits on -h and on usage errors
        return int(e.code or 0)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    if args.command == "eval" and args.what is None:
        print("regvggt: error: eval needs one of: trajectory, depth, points, run, saliency-rank, make-replica", file=sys.stderr)
        return 2
    args._argv = argv
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            return int(args.func(args) or 0)
    except InputError as e:
        print(f"regvggt: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("regvggt: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `regvggt eval ... | head`
        return 0
