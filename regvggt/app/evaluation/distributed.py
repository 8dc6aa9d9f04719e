"""Many videos over many GPUs: the ranks of a ``torchrun`` job share ``eval run``'s items.

An item is one sequence through one policy (with its lengths). Every rank computes the same split
(:func:`assign`) from the same rows on disk, without communication; each appends its rows to its own
file and rank 0 merges them at the end (:mod:`.results`). The process group (gloo, with or without
GPUs) only carries the barriers around the reads and the merge.
"""

from __future__ import annotations

import contextlib
import os
import sys
from datetime import timedelta
from typing import Sequence

from ..errors import InputError

__all__ = ["assign", "job", "world_size"]

# ranks wait at the last barrier for the slowest one, which may be hours; torchrun ends the job when a rank dies
_TIMEOUT = timedelta(days=7)


def assign(costs: Sequence[int], keys: Sequence, ranks: int) -> list[list[int]]:
    """Longest processing time first: the items (their indices) of each rank.

    Items by cost descending (ties by key), each to the rank with the least total so far (ties: the lowest
    rank), so the ranks finish close together; each rank's items in the order it runs them.
    """
    loads, out = [0] * ranks, [[] for _ in range(ranks)]
    for i in sorted(range(len(costs)), key=lambda i: (-costs[i], keys[i])):
        r = min(range(ranks), key=lambda r: (loads[r], r))
        out[r].append(i)
        loads[r] += costs[i]
    return out


def world_size() -> int:
    return int(os.environ.get("WORLD_SIZE", "1"))


class _RankLines:
    """stderr of a rank other than 0: its warnings, errors and tracebacks, each line prefixed with the rank;
    its ``regvggt:`` information lines dropped (rank 0 speaks for the job)."""

    def __init__(self, stream, rank: int):
        self.stream, self.prefix, self.pending = stream, f"[rank {rank}] ", ""

    def write(self, text: str) -> int:
        self.pending += text
        *lines, self.pending = self.pending.split("\n")
        for line in lines:
            if line.startswith("regvggt: ") and not line.startswith(("regvggt: warning:", "regvggt: error:")):
                continue
            self.stream.write(self.prefix + line + "\n")
        return len(text)

    def flush(self) -> None:
        self.stream.flush()

    def isatty(self) -> bool:
        return False

    def __getattr__(self, name):
        return getattr(self.stream, name)


@contextlib.contextmanager
def job(device: str):
    """Under ``torchrun`` (``WORLD_SIZE`` > 1): a gloo process group, and each rank's device -> (group, device).

    ``auto`` and ``cuda`` become ``cuda:LOCAL_RANK`` where CUDA is available (one GPU a rank). Outside a job
    -> ``(None, device)`` and nothing changes. A rank other than 0 keeps its stderr filtered (:class:`_RankLines`)
    also when an error ends it, so that the error line names the rank.
    """
    if world_size() <= 1:
        yield None, device
        return
    import torch
    import torch.distributed as dist

    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    stderr = sys.stderr
    if rank != 0:
        sys.stderr = _RankLines(stderr, rank)
    if device in ("auto", "cuda") and torch.cuda.is_available():
        gpus = torch.cuda.device_count()
        if local >= gpus:
            raise InputError(f"rank {rank} (local rank {local}) has no GPU of its own: {gpus} visible on this node; "
                             f"start at most {gpus} processes per node (--nproc-per-node) or pass --device cpu")
        device = f"cuda:{local}"
        torch.cuda.set_device(local)
    dist.init_process_group("gloo", timeout=_TIMEOUT)
    try:
        yield dist.group.WORLD, device
    finally:
        dist.destroy_process_group()
    sys.stderr = stderr
