"""``flash_attn_with_saliency``: attention over ``[memory ; current frame]`` with LSE and saliency.

A drop-in for flash-attn's ``flash_attn_func`` (same positional arguments and
meaning) that can also attend to a KV memory (``k_cache``/``v_cache``, e.g.
``arena.k``/``arena.v``) without concatenating it, and return the per-query
log-sum-exp and the per-key saliency of sampled queries -- the two things
RegVGGT's regulation needs.

Layers: ``attend`` (checked inputs, a chosen backend) -> the ``regvggt::attention_lse``
custom op (autograd, torch.compile and fake tensors see it) or, in plain eager
inference, the backend's implementation directly.
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import torch

from .. import settings
from . import checks
from .dispatch import call_features, calls_backend_directly, select_backend
from .plans import NativeReplay, PlanCache, call_key
from .reference import attention_backward_reference, attention_reference, default_scale, stats_dtype
from .saliency import saliency_of


class AttentionResult(NamedTuple):
    """out (B,Sq,H,D) in q.dtype; lse (B,H,Sq) float32; saliency (B,Hk,Sk) float32 (or None)."""

    out: torch.Tensor
    lse: Optional[torch.Tensor]
    saliency: Optional[torch.Tensor]


def _triton_attention(q, k, v, k_cache, v_cache, softmax_scale, causal, window_size, softcap, alibi_slopes):
    from ..kernels.attention import attention_with_lse

    return attention_with_lse(q, k, v, k_cache, v_cache, softmax_scale=softmax_scale, causal=causal,
                              window_size=window_size, softcap=softcap, alibi_slopes=alibi_slopes)


# backend -> (q, k, v, k_cache, v_cache, softmax_scale, causal, window_size, softcap, alibi_slopes) -> (out, lse)
IMPLEMENTATIONS = {"triton": _triton_attention, "cuda": attention_reference, "reference": attention_reference}


@torch.library.custom_op("regvggt::attention_lse", mutates_args=())
def attention_lse(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    k_cache: Optional[torch.Tensor],
    v_cache: Optional[torch.Tensor],
    softmax_scale: float,
    causal: bool,
    window_left: int,
    window_right: int,
    softcap: float,
    alibi_slopes: Optional[torch.Tensor],
    backend: str,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Checked-input attention op: -> out (B,Sq,H,D), lse (B,H,Sq). Visible to autograd and torch.compile."""
    out, lse = IMPLEMENTATIONS[backend](q, k, v, k_cache, v_cache, softmax_scale, causal,
                                        (window_left, window_right), softcap, alibi_slopes)
    return out, lse


@attention_lse.register_fake
def _(q, k, v, k_cache, v_cache, softmax_scale, causal, window_left, window_right, softcap, alibi_slopes, backend):
    b, sq, h, _ = q.shape
    return torch.empty_like(q), q.new_empty((b, h, sq), dtype=stats_dtype(q.dtype))


def _triton_backward(grad_out, grad_lse, q, k, v, k_cache, v_cache, out, lse, softmax_scale, causal, window_size,
                     softcap, alibi_slopes):
    from ..kernels.attention_bwd import attention_backward

    return attention_backward(grad_out, grad_lse, q, k, v, k_cache, v_cache, out, lse, softmax_scale=softmax_scale,
                              causal=causal, window_size=window_size, softcap=softcap, alibi_slopes=alibi_slopes)


def _reference_backward(grad_out, grad_lse, q, k, v, k_cache, v_cache, out, lse, *options):
    return attention_backward_reference(grad_out, grad_lse, q, k, v, k_cache, v_cache, *options)


# backend -> (grad_out, grad_lse, q, k, v, k_cache, v_cache, out, lse, softmax_scale, causal, window_size, softcap,
#             alibi_slopes) -> (dq, dk, dv, dk_cache, dv_cache)
BACKWARD = {"triton": _triton_backward, "cuda": _reference_backward, "reference": _reference_backward}


def _setup_context(ctx, inputs, output):
    q, k, v, k_cache, v_cache, scale, causal, left, right, softcap, alibi, backend = inputs
    ctx.save_for_backward(q, k, v, k_cache, v_cache, *output, alibi)
    ctx.options = (scale, causal, (left, right), softcap)
    ctx.backend = backend


def _backward(ctx, grad_out, grad_lse):
    q, k, v, k_cache, v_cache, out, lse, alibi = ctx.saved_tensors
    grads = BACKWARD[ctx.backend](grad_out, grad_lse, q, k, v, k_cache, v_cache, out, lse, *ctx.options, alibi)
    return (*grads, None, None, None, None, None, None, None)


attention_lse.register_autograd(_backward, setup_context=_setup_context)


def attend(backend: str, q, k, v, k_cache, v_cache, softmax_scale: float, causal: bool = False,
           window_size=(-1, -1), softcap: float = 0.0, alibi_slopes=None, direct=None):
    """Checked inputs, a chosen backend -> (out, lse); the memory is None or (B,Hk,L,D), L may be 0.
    ``direct``: ``calls_backend_directly`` of the inputs, when the caller knows it."""
    if calls_backend_directly(q, k, v, k_cache, v_cache) if direct is None else direct:
        return IMPLEMENTATIONS[backend](q, k, v, k_cache, v_cache, softmax_scale, causal, window_size, softcap,
                                        alibi_slopes)
    return attention_lse(q, k, v, k_cache, v_cache, softmax_scale, causal, window_size[0], window_size[1],
                         softcap, alibi_slopes, backend)


def flash_attn_with_saliency(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    dropout_p: float = 0.0,
    softmax_scale: Optional[float] = None,
    causal: bool = False,
    window_size: tuple[int, int] = (-1, -1),
    softcap: float = 0.0,
    alibi_slopes: Optional[torch.Tensor] = None,
    deterministic: bool = False,
    return_attn_probs: bool = False,
    *,
    k_cache: Optional[torch.Tensor] = None,
    v_cache: Optional[torch.Tensor] = None,
    cache_layout: str = "bhld",
    saliency_queries=None,
    return_lse: bool = False,
    backend: Optional[str] = None,
):
    """Attention of ``q`` over ``[k_cache ; k]``: ``flash_attn_func``'s arguments, then ours keyword-only.

    Args:
        q: (batch, seqlen_q, nheads, headdim), float16 / bfloat16 / float32
            (float64 on the reference backend).
        k, v: (batch, seqlen_k, nheads_k, headdim), the current frame's keys/values;
            nheads_k divides nheads (GQA / MQA: query head h reads K/V head h // (nheads // nheads_k)).
        dropout_p: must be 0 (no dropout).
        softmax_scale: a finite real number; defaults to 1/sqrt(headdim).
        causal: mask bottom-right aligned over the whole context ``[k_cache ; k]`` (as flash-attn
            aligns it over its cache): query i sees key j iff j <= i + Lk - Sq.
        window_size: (left, right); query i sees keys j with i + Lk - Sq - left <= j <= i + Lk - Sq + right,
            -1 unlimited.
        softcap: finite; > 0 caps the scaled scores s as ``softcap * tanh(s / softcap)``.
        alibi_slopes: float32 (nheads,) or (batch, nheads); adds ``-slope * |i + Lk - Sq - j|`` to the scores.
        deterministic: accepted; every backward here is deterministic.
        return_attn_probs: return ``(out, lse, None)`` as flash-attn does without dropout
            (the third field holds the saliency when ``saliency_queries`` is given).
        k_cache, v_cache: the memory, or None; length may be 0; read through strides, never copied.
            Layout by ``cache_layout``: ``"bhld"`` (default, the arena's: (batch, nheads_k, length,
            headdim)) or ``"blhd"`` (flash-attn's kv-cache: (batch, length, nheads_k, headdim)).
        saliency_queries: rows of ``q`` (1-D ints) whose normalized attention to the current keys
            is summed into the saliency, or None. Needs plain attention (no mask, softcap or ALiBi).
            A row outside [0, seqlen_q) raises ValueError; one written in place without a version
            bump (``.data``, NumPy) after its check is left out of the saliency, never read.
        return_lse: also return the log-sum-exp over the whole context.
        backend: "reference" | "triton" | "cuda"; default ``$REGVGGT_BACKEND`` or the best available.

    Returns:
        ``out`` (batch, seqlen_q, nheads, headdim) when neither LSE nor saliency is asked for,
        else ``AttentionResult(out, lse, saliency)`` with lse (batch, nheads, seqlen_q) float32,
        natural log, and saliency (batch, nheads_k, seqlen_k) float32 (summed over each K/V
        head's query heads); unrequested fields are None. float64 inputs give float64 lse and
        saliency. ``out`` and ``lse`` are differentiable with respect to q, k, v, k_cache and
        v_cache; saliency is not. NaN in, NaN out (``reference.py`` says where); a query
        that sees no key gets out 0 and lse -inf.
    """
    if torch.compiler.is_compiling():  # traced once per graph: the checks run, nothing is cached
        key = None
    else:
        try:
            key = call_key(q, k, v, k_cache, v_cache, alibi_slopes, dropout_p, softmax_scale, causal, window_size,
                           softcap, cache_layout, saliency_queries is None, return_lse, return_attn_probs, backend,
                           settings.backend)
        except TypeError:  # a value of another type: the checks say what is wrong, or it runs without a plan
            key = None
    plan = _PLANS.get(key)
    if plan is None:  # a lookup that builds: its closure is made on a miss only
        plan = _PLANS.lookup(key, lambda: _plan_call(
            q, k, v, dropout_p, softmax_scale, causal, window_size, softcap, alibi_slopes, k_cache, v_cache,
            cache_layout, saliency_queries is not None, return_lse or return_attn_probs, backend))
    return plan(q, k, v, k_cache, v_cache, alibi_slopes, saliency_queries)


# a call's key (``flash_attn_with_saliency``) -> its plan: (q, k, v, k_cache, v_cache, alibi, queries) -> the result
_PLANS = PlanCache()


def _plan_call(q, k, v, dropout_p, softmax_scale, causal, window_size, softcap, alibi_slopes, k_cache, v_cache,
               cache_layout, want_saliency, want_stats, backend):
    """Every argument check of ``flash_attn_with_saliency``, then the plan that runs such calls."""
    checks.check_qkv(q, k, v)
    k_cache, v_cache = checks.check_cache(k_cache, v_cache, k, cache_layout)
    if dropout_p != 0.0:
        raise ValueError(f"dropout_p must be 0.0 (no dropout), got {dropout_p}")
    window_size = checks.check_window(window_size)
    checks.check_alibi(alibi_slopes, q)
    softcap = checks.check_real("softcap", softcap)
    if softcap < 0.0:
        raise ValueError(f"softcap must be >= 0 (0 disables it), got {softcap}")
    scale = default_scale(q.shape[-1], softmax_scale)
    causal = bool(causal)
    features = call_features(causal, k.shape[2] != q.shape[2], window_size, softcap, alibi_slopes is not None)
    if want_saliency and set(features) - {"gqa"}:
        raise ValueError(
            f"saliency_queries needs plain attention (no causal, window_size, softcap or alibi_slopes), "
            f"got {', '.join(f for f in features if f != 'gqa')}: saliency is defined over the unmasked frame"
        )
    impl = select_backend(q.device, q.dtype, backend, headdim=q.shape[-1], features=features).name
    cache_mode = None if k_cache is None else cache_layout
    seqlen_q, device = q.shape[1], q.device
    direct = calls_backend_directly(q, k, v, k_cache, v_cache)  # also False under torch.compile

    def result(out, lse, sal=None):
        return out if sal is None and not want_stats else AttentionResult(out, lse if want_stats else None, sal)

    if direct and impl == "triton" and device.type == "cuda":
        launches = functools.partial(_triton_launches, scale, causal, window_size, softcap, cache_mode)
        plain = NativeReplay(launches, num_inputs=7)
        replays = PlanCache(limit=64)  # with saliency: by the query index's size and layout, which the key leaves open

        # one closure per result form: the call that returns ``out`` alone runs one Python frame
        if want_saliency:
            def run(q, k, v, k_cache, v_cache, alibi_slopes, queries):
                index = checks.check_query_index(queries, seqlen_q, device)
                replay = replays.lookup(call_key(index), lambda: NativeReplay(launches, num_inputs=7))
                out, lse, sal = replay.run(q, k, v, k_cache, v_cache, alibi_slopes, index)
                return AttentionResult(out, lse if want_stats else None, sal)
        elif want_stats:
            def run(q, k, v, k_cache, v_cache, alibi_slopes, queries):
                return AttentionResult(*plain.run(q, k, v, k_cache, v_cache, alibi_slopes, None), None)
        else:
            def run(q, k, v, k_cache, v_cache, alibi_slopes, queries):
                return plain.run(q, k, v, k_cache, v_cache, alibi_slopes, None)[0]

        run.plain, run.replays = plain, replays  # for tests and benchmarks: whether the plan runs natively

        return run

    def run(q, k, v, k_cache, v_cache, alibi_slopes, queries):
        k_cache, v_cache = _memory_view(cache_mode, k_cache, v_cache)
        index = checks.check_query_index(queries, seqlen_q, device) if want_saliency else None
        out, lse = attend(impl, q, k, v, k_cache, v_cache, scale, causal, window_size, softcap, alibi_slopes,
                          direct=direct)
        sal = None if index is None else saliency_of(impl, q, k, lse.detach() if lse.requires_grad else lse, index,
                                                     scale, direct=direct)
        return result(out, lse, sal)

    return run


def _memory_view(cache_mode, k_cache, v_cache):
    """The memory as the kernels take it, (B,Hk,L,D) views, or (None, None)."""
    if cache_mode is None:
        return None, None
    if cache_mode == "blhd":
        return k_cache.transpose(1, 2), v_cache.transpose(1, 2)
    return k_cache, v_cache


def _triton_launches(scale, causal, window_size, softcap, cache_mode, q, k, v, k_cache, v_cache, alibi_slopes, index):
    """A plan's GPU work on the Triton backend (replayed natively, ``NativeReplay``) -> (out, lse[, saliency])."""
    k_cache, v_cache = _memory_view(cache_mode, k_cache, v_cache)
    out, lse = _triton_attention(q, k, v, k_cache, v_cache, scale, causal, window_size, softcap, alibi_slopes)
    if index is None:
        return out, lse
    return out, lse, saliency_of("triton", q, k, lse, index, scale, direct=True)
