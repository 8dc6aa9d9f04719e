"""``regvggt info``: the report of ``python -m regvggt.info``."""

from __future__ import annotations

from .. import info


def cmd_info(args) -> int:
    return info.main()
