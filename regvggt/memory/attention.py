"""``arena_attention``: a frame's attention over ``[arena ; frame]``, one plan for a stream's growing memory.

``flash_attn_with_saliency`` keys its plans on the memory's shape, which a growing arena changes at every
call: each call of a stream checked its arguments again and recorded a program never replayed, and those
plans filled the cache, which starts over when full (a camera trunk's 64 calls a frame emptied it every 64
frames, so every other plan of the stream was rebuilt in that frame). Here the arena's length is no part of the
key: kernel 1's programs take it, and the KV tiles per split it gives, as integer arguments, as
``regulated_attention``'s do.
"""

from __future__ import annotations

import functools
from typing import Optional

import torch

from ..ops import checks
from ..ops.attention import attend
from ..ops.dispatch import call_features, calls_backend_directly, select_backend
from ..ops.plans import NativeReplay, PlanCache, call_key
from ..ops.reference import default_scale
from .arena import KVArena


def arena_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    arena: KVArena,
    *,
    return_lse: bool = False,
    softmax_scale: Optional[float] = None,
    backend: Optional[str] = None,
):
    """The current frame's attention over the arena's rows and its own keys; the arena is read, not changed.

    q (B,Sq,H,D), k/v (B,Sk,Hk,D) (Hk: the arena's heads, dividing H) -> out (B,Sq,H,D) in q's dtype, or with
    ``return_lse`` (out, lse (B,H,Sq) float32, natural log): what ``flash_attn_with_saliency(q, k, v,
    k_cache=arena.k, v_cache=arena.v, softmax_scale=softmax_scale, return_lse=return_lse)`` returns.
    """
    if not isinstance(arena, KVArena):
        raise TypeError(f"arena must be a KVArena, got {type(arena).__name__}")
    key = arena._plan_key(q, k, v, softmax_scale, backend)
    plan = _PLANS.get(key)
    if plan is None:
        plan = _PLANS.lookup(key, lambda: _plan_call(q, k, v, arena, softmax_scale, backend))
    out, lse = plan(arena, q, k, v)
    return (out, lse) if return_lse else out


# a call's key -> its plan: (arena, q, k, v) -> (out, lse)
_PLANS = PlanCache()

# the kernel parameters a program takes per call: the memory length, then the KV tiles per split it gives
# (kernel 1's of the full query tiles and of the last one; the single-query kernel's)
_INTEGERS = ("L", "tiles_main", "tiles_tail")
_DECODE_INTEGERS = ("L", "tiles_per_split")


def _plan_call(q, k, v, arena, softmax_scale, backend):
    """Every argument check of ``arena_attention`` -> the plan that runs such calls."""
    checks.check_qkv(q, k, v)
    arena.check_fits(k, v)
    impl = select_backend(q.device, q.dtype, backend, headdim=q.shape[-1],
                          features=call_features(False, q.shape[2] != k.shape[2])).name
    scale = default_scale(q.shape[-1], softmax_scale)
    direct = calls_backend_directly(q, k, v)
    native = impl == "triton" and q.device.type == "cuda" and direct
    # by the launch's splits and the arena's storage (its capacity sets the strides)
    replays = PlanCache(limit=64)
    if native:
        from ..kernels.attention import launch_plan
        from ..kernels.attention_decode import decode_plan
    step = functools.partial(_triton_attention, scale)

    def run(arena, q, k, v):
        length = arena._length
        if not native or length == 0:  # an empty arena: the frame attends to itself
            return attend(impl, q, k, v, arena.k, arena.v, scale, False, direct=direct)
        if q.shape[1] == 1:  # kernel 1's single-query launch
            splits, per_split = decode_plan(q, k, length)
            replay = replays.lookup(call_key(splits, arena._k, arena._v),
                                    lambda: NativeReplay(step, num_inputs=5, integers=_DECODE_INTEGERS))
            return replay.run(q, k, v, arena._k, arena._v, length, per_split)
        launch = launch_plan(q, k, length)
        replay = replays.lookup(call_key(*launch[:5], launch.splits_tail, arena._k, arena._v),
                                lambda: NativeReplay(step, num_inputs=5, integers=_INTEGERS))
        return replay.run(q, k, v, arena._k, arena._v, length, launch.tiles_main, launch.tiles_tail)

    run.replays = replays  # for tests and benchmarks: whether the plan runs natively
    return run


def _triton_attention(scale: float, q, k, v, arena_k, arena_v, length: int, *tiles_per_split):
    """A call's GPU work on the Triton backend (replayed natively, ``NativeReplay``) -> (out, lse): kernel 1
    over [arena rows [0, length) ; frame]. ``tiles_per_split`` (for the program's integer arguments) follow
    from the length."""
    from ..kernels.attention import attention_with_lse

    return attention_with_lse(q, k, v, arena_k[:, :, :length], arena_v[:, :, :length], softmax_scale=scale)
