"""One stream's memory spread over the ranks of a process group, exactly.

For disjoint key sets A and B, attention over ``A ∪ B`` is the LSE-weighted
merge of the attention over each (per query row and head, in float32):

    lse = logaddexp(lse_A, lse_B)
    out = exp(lse_A - lse) * out_A + exp(lse_B - lse) * out_B

So every rank runs the same frame (the model's weights and the frame are
replicated), keeps a disjoint shard of each layer's memory, attends the
frame's queries to its shard, and one all-gather per layer brings every
shard's ``(out, lse)`` to every rank, which merges them in rank order: each
rank then holds the same output and the same merged LSE, bit for bit, so the
saliency (which needs only the merged LSE and the frame's own keys) picks
the same rows on every rank as on one GPU.

Layout of a sharded layer's arena on rank r: the rows every rank holds
(``replicated``: the anchor frame of a policy that keeps one) first, then
the rows of the frames this rank owns. Frame t's new rows go to one rank,
round robin, so the shards stay balanced. Layers whose memory never grows
past the replicated rows (RegVGGT's anchor-only layers) attend locally, with
no communication, exactly as on one GPU.

``ShardedMemory(policy, group)`` wraps an append-only policy (``FullCache``,
``RegVGGT``); a policy that evicts rows by scores over the whole memory is
refused. ``model.stream(policy, shard_memory=group)`` builds it.

Communication per sharded layer and frame: every rank sends its partial
``(out, lse)`` in float32, ``B·N·H·(D+1)·4`` bytes (4.3 MB at StreamVGGT's
N = 1041, H = 16, D = 64), and receives that from every other rank.
"""

from __future__ import annotations


import torch
import torch.distributed as dist

from ..ops.attention import flash_attn_with_saliency
from .policy import FullCache, LayerMemory, MemoryPolicy, RegVGGT, _attention

__all__ = ["ShardedMemory", "merge_partials", "sharded_attention"]

SHARDABLE = (FullCache, RegVGGT)


def merge_partials(outs: torch.Tensor, lses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Attention over the union of disjoint key sets, from each set's result.

    outs (P, B, S, H, D), lses (P, B, H, S) float32 (lse ``-inf`` where a part
    has no key) -> out (B, S, H, D) float32, lse (B, H, S). Parts merge in
    order; a row whose every part is empty gets out 0 and lse ``-inf``; a NaN
    in any part makes the row NaN.
    """
    lse = torch.logsumexp(lses, dim=0)  # -inf only where every part is empty
    weights = torch.exp(lses - lse).nan_to_num(nan=0.0, posinf=float("nan"))  # (-inf) - (-inf): an empty row
    weights = torch.where(lses.isnan(), lses, weights)  # NaN in is NaN out
    out = (weights.permute(0, 1, 3, 2)[..., None] * outs).sum(dim=0)
    return out, lse


def _merge_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def _partial(q: torch.Tensor, k_rows: torch.Tensor, v_rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """q (B, S, H, D) over rows (B, Hk, L, D) -> out (B, S, H, D), lse (B, H, S) in the merge's dtype (float32,
    float64 for float64 inputs); no rows: 0 and -inf."""
    b, s, h, d = q.shape
    acc = _merge_dtype(q.dtype)
    if k_rows.shape[2] == 0:
        return q.new_zeros((b, s, h, d), dtype=acc), q.new_full((b, h, s), float("-inf"), dtype=acc)
    res = flash_attn_with_saliency(q, k_rows.transpose(1, 2), v_rows.transpose(1, 2), return_lse=True)
    return res.out.to(acc), res.lse.to(acc)


def sharded_attention(q, k, v, arena, replicated: int, group, return_lse: bool = True):
    """The frame q/k/v (B, N, H, D) over ``[memory ; frame]`` where the memory is spread over ``group``.

    ``arena`` holds this rank's rows: ``replicated`` rows every rank holds,
    then its shard. -> out (B, N, H, D) in q's dtype, lse (B, H, N) or None,
    the same on every rank. One all-gather of ``(out, lse)`` in float32 (float64 for float64 inputs).
    """
    local = flash_attn_with_saliency(q, k, v, k_cache=arena.k[:, :, :replicated],
                                     v_cache=arena.v[:, :, :replicated], return_lse=True)
    shard_out, shard_lse = _partial(q, arena.k[:, :, replicated:], arena.v[:, :, replicated:])
    b, s, h, d = q.shape
    packed = torch.cat((shard_out.reshape(-1), shard_lse.reshape(-1)))
    gathered = [torch.empty_like(packed) for _ in range(dist.get_world_size(group))]
    dist.all_gather(gathered, packed, group=group)
    n_out = shard_out.numel()
    acc = packed.dtype
    outs = torch.stack([local.out.to(acc)] + [p[:n_out].view(b, s, h, d) for p in gathered])
    lses = torch.stack([local.lse.to(acc)] + [p[n_out:].view(b, h, s) for p in gathered])
    out, lse = merge_partials(outs, lses)
    return out.to(q.dtype), (lse if return_lse else None)


class ShardedMemory(MemoryPolicy):
    """``policy``'s memory spread over the ranks of ``group`` (see the module docstring).

    Every rank of ``group`` runs the same stream (same model, frames and
    order). Outputs and the rows kept equal an unsharded stream's, to float32
    rounding of the merge. ``session.memory()`` reports this rank's rows (its
    shard and the replicated first frame): the memory each GPU holds.
    """

    def __init__(self, policy: MemoryPolicy, group=None):
        if not isinstance(policy, SHARDABLE):
            raise ValueError(
                f"shard_memory works with append-only policies ({', '.join(p.__name__ for p in SHARDABLE)}); "
                f"{type(policy).__name__} evicts rows by scores over the whole memory"
            )
        if not dist.is_available() or not dist.is_initialized():
            raise RuntimeError("shard_memory needs an initialized process group (torch.distributed.init_process_group)")
        self.policy = policy
        self.group = group
        self.rank = dist.get_rank(group)
        self.world_size = dist.get_world_size(group)

    # the wrapped policy's decisions
    def new_memory(self, num_layers):
        return self.policy.new_memory(num_layers)

    def new_camera_memory(self, num_blocks):
        return self.policy.new_camera_memory(num_blocks)

    def needs_lse(self, mem, frame):
        return self.policy.needs_lse(mem, frame)

    def rows_after(self, layer, frame, num_frames):
        return None  # a shard's length depends on the rank: arenas grow as rows come

    def camera_rows_after(self, num_frames, iterations):
        return None

    def end_frame(self, memory, camera_memory, frame):
        self.policy.end_frame(memory, camera_memory, frame)

    # where rows live
    def owner(self, frame_index: int) -> int:
        """The rank that keeps frame ``frame_index``'s new rows (frame 0 of a global layer: every rank)."""
        return (frame_index - 1) % self.world_size

    def attend(self, mem: LayerMemory, q, k, v, frame):
        if frame.index == 0:  # the first frame's rows are replicated: every rank keeps them
            return self.policy.attend(mem, q, k, v, frame)
        arena = mem.arena_for(k)
        need_lse = self.policy.needs_lse(mem, frame)
        # the wrapped policy's growth is a function of the frame count, so every rank knows how many rows
        # the first frame left (replicated) and whether any shard holds a row yet
        replicated = self.policy.rows_after(mem.layer, frame, 1)
        if self.policy.rows_after(mem.layer, frame, frame.index) == replicated:
            out, lse = _attention(q, k, v, arena, need_lse)  # every rank holds the same rows: no communication
        else:
            out, lse = sharded_attention(q, k, v, arena, replicated, self.group, need_lse)
        if self.owner(frame.index) == self.rank:
            self.policy.update(mem, q, k, v, lse, frame)
        return out

    def camera_attend(self, mem: LayerMemory, q, k, v, frame, iteration: int):
        arena = mem.arena_for(k, capacity=64)
        out, _ = sharded_attention(q, k, v, arena, 0, self.group, return_lse=False)
        if frame.index % self.world_size == self.rank:  # the camera trunk keeps no replicated rows
            arena.append(k, v)
            mem.record(frame.index, range(iteration, iteration + 1))
        return out

    def __repr__(self):
        return f"ShardedMemory({self.policy!r}, ranks={self.world_size})"
