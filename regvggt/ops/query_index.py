"""``grid_query_index``: the sampled query rows of a patch grid."""

from __future__ import annotations

import torch

from .checks import check_positive_int


def grid_query_index(h: int, w: int, stride: int = 2, offset: int = 5, device=None) -> torch.Tensor:
    """Rows of the top-left patch of each ``stride x stride`` window of an h x w grid.

    Tokens are ``offset`` special tokens followed by the patch grid in row-major
    order, so patch (y, x) is row ``offset + y * w + x``. Windows cut by an odd
    border still contribute their top-left patch.

    -> int64 (ceil(h/stride) * ceil(w/stride),), ascending.
    """
    check_positive_int("h", h)
    check_positive_int("w", w)
    check_positive_int("stride", stride)
    check_positive_int("offset", offset, minimum=0)
    ys = torch.arange(0, h, stride, device=device)
    xs = torch.arange(0, w, stride, device=device)
    return (offset + ys[:, None] * w + xs[None, :]).reshape(-1)
