"""``regvggt view OUT``: the reconstruction of a ``reconstruct`` run in the browser, until Ctrl-C."""

from __future__ import annotations

from .. import viewer
from ..errors import info


def cmd_view(args) -> int:
    server, scene = viewer.serve(args.out, args.host, args.port, args.max_points)
    try:
        n = len(scene.frames)
        info(f"{n} frames of {args.out} at {viewer.url_of(server, args.host)}; press Ctrl-C to quit")
        viewer.wait_for_interrupt()
    finally:
        server.stop()
    return 0
