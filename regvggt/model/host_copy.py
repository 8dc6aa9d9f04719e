"""``to_host``: copies of GPU tensors in ordinary (pageable) CPU memory, staged through pinned buffers.

A copy from the GPU straight into pageable memory runs at the driver's staging rate (~1.3 GB/s
for the 3.4 GB of a StreamVGGT aggregator's matmul weights on an H100 host, 2.7 s). Here the GPU
writes chunks into two small pinned buffers at the link's rate while the CPU copies the other
buffer out on all its cores, so the slow part, touching fresh pageable pages, runs in parallel.
"""

from __future__ import annotations

from typing import Sequence

import torch

CHUNK_BYTES = 64 << 20  # per pinned buffer (two of them)


def to_host(tensors: Sequence[torch.Tensor], chunk_bytes: int = CHUNK_BYTES) -> list[torch.Tensor]:
    """tensors (any shapes, dtypes, devices) -> detached copies of the same shapes and dtypes on the
    CPU, in pageable memory; the values bit for bit. Blocks until every copy is done. The pinned
    buffers go back to PyTorch's pinned-memory cache, which keeps them for later pinned tensors."""
    outs = [torch.empty(t.shape, dtype=t.dtype, device="cpu") for t in tensors]
    chunks = []  # (GPU source bytes, CPU destination bytes), at most chunk_bytes each
    for t, out in zip(tensors, outs):
        if t.device.type != "cuda":
            out.copy_(t.detach())
            continue
        src, dst = t.detach().contiguous().reshape(-1).view(torch.uint8), out.reshape(-1).view(torch.uint8)
        chunks += [(src[i:i + chunk_bytes], dst[i:i + chunk_bytes]) for i in range(0, src.numel(), chunk_bytes)]
    if not chunks:
        return outs
    staging = [torch.empty(min(chunk_bytes, max(s.numel() for s, _ in chunks)), dtype=torch.uint8, pin_memory=True)
               for _ in range(min(2, len(chunks)))]
    in_flight: list = [None] * len(staging)  # per buffer: (its copy's event, destination) while the GPU writes it
    for k, (src, dst) in enumerate(chunks):
        slot = k % len(staging)
        _drain(staging[slot], in_flight[slot])
        staging[slot][:src.numel()].copy_(src, non_blocking=True)
        done = torch.cuda.Event()
        done.record()
        in_flight[slot] = (done, dst)
    for k in range(len(chunks), len(chunks) + len(staging)):  # in the order they were written
        _drain(staging[k % len(staging)], in_flight[k % len(staging)])
    return outs


def _drain(buffer: torch.Tensor, pending) -> None:
    """Wait for the GPU's copy into ``buffer``, then copy it out to its destination (on the CPU's threads)."""
    if pending is None:
        return
    done, dst = pending
    done.synchronize()
    dst.copy_(buffer[:dst.numel()])
