"""The paper's evaluation: dataset readers, the equal-budget runner, its tables, and the saliency trace.

* ``datasets``       -- TUM dynamics, ScanNet, 7-Scenes, NRGBD and Bonn in their on-disk layouts
* ``protocol``       -- policy specs (baselines, RegVGGT's ablations) and the evaluation settings
* ``tasks``          -- what each task keeps of a frame and its metrics (pose, 3D reconstruction, video depth)
* ``runner``         -- :func:`run_evaluation`: every sequence x length x policy, resumable
* ``results``        -- ``results.jsonl``; ``tables`` -- CSV, Markdown and PNG from it
* ``saliency_trace`` -- :func:`saliency_trace`: a frame's token saliency followed through later frames
* ``replica``        -- tiny synthetic datasets in each layout (``regvggt eval make-replica``)
"""

from .datasets import DATASETS, EvalDataset, Sequence, open_dataset
from .protocol import DEFAULT_POLICIES, PolicySpec, ablation_policies, parse_policy
from .runner import run_evaluation
from .saliency_trace import SaliencyTrace, saliency_trace, spearman
from .tables import summarize, write_tables

__all__ = [
    "DATASETS", "EvalDataset", "Sequence", "open_dataset", "DEFAULT_POLICIES", "PolicySpec", "ablation_policies",
    "parse_policy", "run_evaluation", "SaliencyTrace", "saliency_trace", "spearman", "summarize", "write_tables",
]
