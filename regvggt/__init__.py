"""regvggt: regulated KV memory for streaming 3D reconstruction.

Kernel API (DESIGN §3): ``flash_attn_with_saliency``, ``grid_query_index``,
``KVArena``, ``regulated_attention``. Model API: ``StreamVGGT`` and the memory
policies (``FullCache``, ``RegVGGT`` and the baselines), loaded on first use.
"""

from .arena import KVArena
from .attention import AttentionResult, flash_attn_with_saliency
from .query_index import grid_query_index
from .regulated import regulated_attention

__version__ = "0.1.0"

_MODEL_NAMES = {"StreamVGGT": "regvggt.model"}
_POLICY_NAMES = (
    "MemoryPolicy",
    "FullCache",
    "RegVGGT",
    "XStreamVGGT",
    "InfiniteVGGT",
    "Evict3R",
    "RegulatedEvict3R",
    "regvggt_budget",
)


def __getattr__(name):
    # The model and policies import lazily so that the kernel API stays light.
    import importlib

    if name in _MODEL_NAMES:
        return getattr(importlib.import_module(_MODEL_NAMES[name]), name)
    if name in _POLICY_NAMES:
        return getattr(importlib.import_module("regvggt.policies"), name)
    raise AttributeError(f"module 'regvggt' has no attribute {name!r}")


__all__ = [
    "AttentionResult",
    "KVArena",
    "flash_attn_with_saliency",
    "grid_query_index",
    "regulated_attention",
    "StreamVGGT",
    *_POLICY_NAMES,
]
