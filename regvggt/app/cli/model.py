"""The model and the memory policy of a ``reconstruct`` run."""

from __future__ import annotations

from ...memory import Evict3R, FullCache, InfiniteVGGT, XStreamVGGT, regvggt_budget
from ...model import CheckpointMismatchError, StreamVGGT
from ..errors import InputError
from ..runtime import make_regvggt

POLICIES = ("regvggt", "full", "xstream", "infinite", "evict3r")
BUDGETED = {"xstream": XStreamVGGT, "infinite": InfiniteVGGT, "evict3r": Evict3R}

_MAX_LINES, _MAX_LINE = 12, 600  # bound on the loader's message


def load_model(checkpoint: str, config: dict | None = None) -> StreamVGGT:
    """``StreamVGGT.from_pretrained(checkpoint, config=config)``; any failure becomes an :class:`InputError`.

    The loader's message keeps its line structure (one line per kind of
    mismatch), bounded in size, and names the checkpoint.
    """
    try:
        return StreamVGGT.from_pretrained(checkpoint, config=config)
    except Exception as e:  # file not found, unreadable, mismatched, hub unreachable, bad config ...
        lines = [ln.rstrip() for ln in str(e).splitlines() if ln.strip()] or [type(e).__name__]
        lines = [ln if len(ln) <= _MAX_LINE else ln[:_MAX_LINE] + " ..." for ln in lines[:_MAX_LINES]]
        if isinstance(e, CheckpointMismatchError):
            lines.append("  (a checkpoint that is not the official size needs --config with its sizes)")
        msg = "\n".join(lines)
        if checkpoint not in lines[0]:
            msg = f"cannot load checkpoint {checkpoint}: {msg}"
        raise InputError(msg) from None


def make_policy(name: str, retention: float, num_tokens: int, num_frames: int | None,
                query_stride: int | None = None, depth: int = 24):
    """The memory policy for ``--policy``; budgeted baselines get RegVGGT's token budget for the sequence.

    Returns:
        ``(policy, budget)``, budget None for ``full`` and ``regvggt``.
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
    budget = regvggt_budget(num_tokens, num_frames, retention)
    policy = BUDGETED[name](budget)
    need = policy.min_budget(num_tokens)
    if budget < need:
        raise InputError(
            f"--policy {name} needs a budget of at least {need} tokens per head (N = {num_tokens} tokens per frame), "
            f"but RegVGGT's budget for {num_frames} frames at --retention {retention} is {budget}; "
            "use a longer sequence or a larger --retention"
        )
    return policy, budget
