"""The paper's baselines as memory policies, each following its authors' code (one module each).

``XStreamVGGT``, ``InfiniteVGGT``, ``Evict3R`` and ``RegulatedEvict3R`` (Evict3R's
scoring under RegVGGT's per-frame regulation). ``regvggt.memory.budget`` maps
RegVGGT's total token budget onto each one's own knob.
"""

from .evict3r import Evict3R, RegulatedEvict3R
from .infinitevggt import InfiniteVGGT
from .xstreamvggt import XStreamVGGT

__all__ = ["XStreamVGGT", "InfiniteVGGT", "Evict3R", "RegulatedEvict3R"]
