"""KV memory: the growable arena, the policies that decide what it keeps, one regulated layer step, and a frame's
attention over an arena."""

from .arena import KVArena
from .attention import arena_attention
from .baselines import Evict3R, InfiniteVGGT, RegulatedEvict3R, XStreamVGGT
from .policy import (
    DEFAULT_REGULATED_LAYERS,
    FrameInfo,
    FullCache,
    LayerMemory,
    MemoryPolicy,
    RegVGGT,
    regulated_layers_for,
    regvggt_budget,
    retained_per_frame,
)
from .budget import EqualBudget, equal_budget, policy_at_equal_budget
from .regulated import regulated_attention

__all__ = [
    "KVArena",
    "regulated_attention",
    "arena_attention",
    "DEFAULT_REGULATED_LAYERS",
    "FrameInfo",
    "LayerMemory",
    "MemoryPolicy",
    "FullCache",
    "RegVGGT",
    "XStreamVGGT",
    "InfiniteVGGT",
    "Evict3R",
    "RegulatedEvict3R",
    "regulated_layers_for",
    "regvggt_budget",
    "retained_per_frame",
    "EqualBudget",
    "equal_budget",
    "policy_at_equal_budget",
]
