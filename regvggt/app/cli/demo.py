"""``regvggt demo``: see :mod:`regvggt.app.demo`."""

from __future__ import annotations

from .. import demo


def cmd_demo(args) -> int:
    return demo.run(args)
