"""regvggt: regulated KV memory for streaming 3D reconstruction.

Layers, each importing only those below it:

* ``regvggt.kernels`` -- Triton kernels (the top-level ``kernels/`` folder).
* ``regvggt.ops``     -- one file per op: checks, custom op, dispatch; ``ops.reference``.
* ``regvggt.memory``  -- ``KVArena``, the memory policies, ``regulated_attention``, ``arena_attention``.
* ``regvggt.model``   -- StreamVGGT, streaming through a policy.
* ``regvggt.app``     -- command line, demo, inputs/outputs, metrics.

Kernel API: ``flash_attn_with_saliency``, ``grid_query_index``, ``KVArena``,
``regulated_attention``, ``arena_attention``. Model API: ``StreamVGGT`` and the memory policies
(``FullCache``, ``RegVGGT`` and the baselines). Every name loads on first use.
"""

import importlib

__version__ = "0.1.0"

# Every public name loads on first use: ``import regvggt`` (and the ``regvggt`` command's start,
# where Ctrl-C must not print a traceback) does not import torch until something needs it.
_LAZY = {
    **dict.fromkeys(
        ("Evict3R", "FullCache", "InfiniteVGGT", "KVArena", "MemoryPolicy", "RegulatedEvict3R", "RegVGGT",
         "XStreamVGGT", "arena_attention", "regulated_attention", "regvggt_budget"),
        ".memory",
    ),
    "reference": ".ops.reference",
    "AttentionResult": ".ops.attention",
    "flash_attn_with_saliency": ".ops.attention",
    "grid_query_index": ".ops.query_index",
    "StreamVGGT": ".model",
}


def __getattr__(name):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'regvggt' has no attribute {name!r}")
    loaded = importlib.import_module(module, __name__)
    value = loaded if name == "reference" else getattr(loaded, name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "AttentionResult",
    "KVArena",
    "flash_attn_with_saliency",
    "grid_query_index",
    "regulated_attention",
    "arena_attention",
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
