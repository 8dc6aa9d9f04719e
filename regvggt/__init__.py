"""regvggt: regulated KV memory for streaming 3D reconstruction.

Layers, each importing only those below it:

* ``regvggt.kernels`` -- Triton kernels (the top-level ``kernels/`` folder).
* ``regvggt.ops``     -- one file per op: checks, custom op, dispatch; ``ops.reference``.
* ``regvggt.memory``  -- ``KVArena``, the memory policies, ``regulated_attention``.
* ``regvggt.model``   -- StreamVGGT, streaming through a policy.
* ``regvggt.app``     -- command line, demo, inputs/outputs, metrics.

Kernel API: ``flash_attn_with_saliency``, ``grid_query_index``, ``KVArena``,
``regulated_attention``. Model API: ``StreamVGGT`` and the memory policies
(``FullCache``, ``RegVGGT`` and the baselines); the model loads on first use.
"""

from .memory import (
    Evict3R,
    FullCache,
    InfiniteVGGT,
    KVArena,
    MemoryPolicy,
    RegulatedEvict3R,
    RegVGGT,
    XStreamVGGT,
    regulated_attention,
    regvggt_budget,
)
from .ops import reference
from .ops.attention import AttentionResult, flash_attn_with_saliency
from .ops.query_index import grid_query_index

__version__ = "0.1.0"


def __getattr__(name):
    # The model imports lazily so that the kernel API stays light.
    if name == "StreamVGGT":
        from .model import StreamVGGT

        return StreamVGGT
    raise AttributeError(f"module 'regvggt' has no attribute {name!r}")


__all__ = [
    "AttentionResult",
    "KVArena",
    "flash_attn_with_saliency",
    "grid_query_index",
    "regulated_attention",
    "reference",
    "StreamVGGT",
    "MemoryPolicy",
    "FullCache",
    "RegVGGT",
    "XStreamVGGT",
    "InfiniteVGGT",
    "Evict3R",
    "RegulatedEvict3R",
    "regvggt_budget",
]
