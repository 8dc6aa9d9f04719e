"""``python -m regvggt.info``: versions, devices, and which backends run here and why not."""

from .app.info import main

if __name__ == "__main__":
    raise SystemExit(main())
