"""The model and the memory policy of a ``reconstruct`` run."""

from __future__ import annotations

import torch

from ...memory import FullCache, RegVGGT
from ...memory.budget import budget_caveat, budget_shortfall, equal_budget, policy_at_equal_budget
from ...memory.policy import least_retention, regulated_layers_for, retained_per_frame
from ...model import CheckpointMismatchError, StreamVGGT, StreamVGGTConfig
from ..errors import InputError, info, warn
from ..runtime import OFFICIAL_DEPTH, make_regvggt

POLICIES = ("regvggt", "full", "xstream", "infinite", "evict3r")
BUDGETED = ("xstream", "infinite", "evict3r")  # get RegVGGT's total for the sequence (regvggt.memory.budget)
RANDOM = "random"  # --checkpoint random: a randomly initialised model
RANDOM_SEED = 0

_MAX_LINES, _MAX_LINE = 12, 600  # bound on the loader's message


def random_model(config: dict | None = None, sizes: str | None = None) -> StreamVGGT:
    """``--checkpoint random``: a model with random weights (seed 0), of ``config``'s sizes, else the tiny ones
    (``StreamVGGTConfig.tiny()``, seconds per frame on a CPU). It says once that the predictions mean nothing,
    naming the sizes: ``sizes``, for a ``config`` the caller chose rather than ``--config``."""
    cfg = StreamVGGTConfig.tiny() if config is None else config
    with torch.random.fork_rng(devices=[]):  # the same weights every run, the caller's RNG untouched
        torch.manual_seed(RANDOM_SEED)
        try:
            model = StreamVGGT.from_config(cfg)
        except (TypeError, ValueError) as e:
            raise InputError(f"--config: {e}") from None
    if sizes is None:
        sizes = "the tiny test sizes (StreamVGGTConfig.tiny())" if config is None else "the --config sizes"
    warn(f"--checkpoint random: randomly initialised weights of {sizes}; the predictions are meaningless "
         "(this only tries the pipeline)")
    return model


def load_model(checkpoint: str, config: dict | None = None, sizes: str | None = None) -> StreamVGGT:
    """``StreamVGGT.from_pretrained(checkpoint, config=config)`` (or :func:`random_model` for ``random``);
    any failure becomes an :class:`InputError`.

    The loader's message keeps its line structure (one line per kind of
    mismatch), bounded in size, and names the checkpoint. ``sizes``: see :func:`random_model`.
    """
    if checkpoint == RANDOM:
        return random_model(config, sizes)
    try:
        return StreamVGGT.from_pretrained(checkpoint, config=config)
    except Exception as e:  # file not found, unreadable, mismatched, hub unreachable, bad config ...
        lines = [ln.rstrip() for ln in str(e).splitlines() if ln.strip()] or [type(e).__name__]
        lines = [ln if len(ln) <= _MAX_LINE else ln[:_MAX_LINE] + " ..." for ln in lines[:_MAX_LINES]]
        if isinstance(e, CheckpointMismatchError):
            lines.append("  (a checkpoint that is not the official size needs --config with its sizes, "
                         "or a 'config' dict saved in the checkpoint)")
        msg = "\n".join(lines)
        if checkpoint not in lines[0]:
            msg = f"cannot load checkpoint {checkpoint}: {msg}"
        raise InputError(msg) from None


def make_policy(name: str, retention: float, num_tokens: int, num_frames: int | None,
                query_stride: int | None = None, depth: int = 24):
    """The memory policy for ``--policy``; budgeted baselines get RegVGGT's total for the sequence
    (``equal_budget``: ``L·N + R·(T−1)·floor(γN)`` rows per head over all global layers) on their own knob.

    Returns:
        ``(policy, budget)``: budget the ``EqualBudget.as_dict()`` of a baseline, None for ``full`` and ``regvggt``.
    """
    if name == "full":
        return FullCache(), None
    if name == "regvggt":
        return make_regvggt(retention, depth, query_stride), None
    if num_frames is None:
        raise InputError(
            f"--policy {name} needs the sequence length for its equal token budget, "
            "which this video does not report: pass --max-frames"
        )
    try:
        budget = equal_budget(num_tokens, num_frames, retention, num_layers=depth,
                              regulated_layers=regulated_layers_for(depth))
        policy = policy_at_equal_budget(name, budget)
    except (TypeError, ValueError) as e:
        raise InputError(f"--policy {name}: {e}") from None
    short = budget_shortfall(name, budget)
    if short is not None:
        raise InputError(f"--policy {name}: {short}; use a longer sequence or a larger --retention")
    caveat = budget_caveat(name, budget)
    if caveat is not None:
        warn(f"--policy {name}: {caveat}")
    return policy, budget.as_dict()


def _spans(layers: list[int]) -> str:
    """[2, 3, 4, 7] -> "2-4, 7"."""
    out, start = [], None
    for i, x in enumerate(layers):
        if start is None:
            start = x
        if i + 1 == len(layers) or layers[i + 1] != x + 1:
            out.append(f"{start}" if start == x else f"{start}-{x}")
            start = None
    return ", ".join(out)


def policy_notes(policy, num_tokens: int, depth: int) -> None:
    """What a RegVGGT run does that its options do not show: which layers it regulates (one info line) and,
    when floor(γN) is 0, that it keeps only the first frame (a warning)."""
    if not isinstance(policy, RegVGGT):
        return
    if policy.regulated_layers == "all":
        layers = f"all {depth} global layers"
    else:
        chosen = sorted(i for i in policy.regulated_layers if i < depth)
        layers = f"global layer{'s' if len(chosen) != 1 else ''} {_spans(chosen) or 'none'} of 0-{depth - 1}"
    scaled = "" if depth == OFFICIAL_DEPTH else " (the official model's 10-16 of 24, scaled to this depth)"
    info(f"RegVGGT regulates {layers}{scaled}; the others keep the first frame only")
    if retained_per_frame(policy.retention, num_tokens) == 0:
        warn(f"floor(retention x N) = floor({policy.retention} x {num_tokens}) = 0 tokens per frame: RegVGGT "
             f"keeps only the first frame; --retention {least_retention(num_tokens):g} or more keeps one token per frame")

