"""Entry point of ``regvggt`` and ``python -m regvggt``."""

from __future__ import annotations

import sys

from ..errors import InputError
from .parser import build_parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``regvggt`` and ``python -m regvggt``; returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse exits on -h and on usage errors
        return int(e.code or 0)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    if args.command == "eval" and args.what is None:
        print("regvggt: error: eval needs one of: trajectory, depth, points", file=sys.stderr)
        return 2
    args._argv = argv
    try:
        return int(args.func(args) or 0)
    except InputError as e:
        print(f"regvggt: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("regvggt: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `regvggt eval ... | head`
        return 0
