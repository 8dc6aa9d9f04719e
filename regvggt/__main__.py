"""``python -m regvggt`` runs the ``regvggt`` command."""

import sys

if __name__ == "__main__":
    try:
        from .app.cli.main import main
    except KeyboardInterrupt:  # Ctrl-C while the command's modules import
        print("regvggt: interrupted", file=sys.stderr)
        sys.exit(130)
    sys.exit(main())
