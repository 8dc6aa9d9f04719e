"""The Python-level ops are torch.library custom ops: opcheck and torch.compile see through them."""

import pytest
import torch

import regvggt
from regvggt.ops.regulate import regulate_op
from regvggt.ops.attention import attention_lse
from regvggt.ops.saliency import saliency_op


def _inputs(cache_len=5):
    q, k, v = (torch.randn(1, 7, 2, 16) for _ in range(3))
    kc, vc = (torch.randn(1, 2, cache_len, 16) for _ in range(2))
    return q, k, v, kc, vc


def test_opcheck_attention_and_saliency():
    q, k, v, kc, vc = _inputs()
    torch.library.opcheck(attention_lse, (q, k, v, kc, vc, 0.25, False, -1, -1, 0.0, None, "reference"))
    torch.library.opcheck(attention_lse, (q, k, v, None, None, 0.25, True, -1, -1, 0.0, None, "reference"))
    _, lse = attention_lse(q, k, v, kc, vc, 0.25, False, -1, -1, 0.0, None, "reference")
    torch.library.opcheck(saliency_op, (q, k, lse, torch.tensor([0, 3, 6]), 0.25, "reference"))


def test_opcheck_regulate():
    q, k, v, kc, vc = _inputs()
    _, lse = attention_lse(q, k, v, kc, vc, 0.25, False, -1, -1, 0.0, None, "reference")
    arena_k, arena_v = torch.zeros(1, 2, 12, 16), torch.zeros(1, 2, 12, 16)
    # the op writes rows [5, 8): mutation of the arena buffers is declared, so opcheck accepts it
    torch.library.opcheck(regulate_op, (q, k, v, lse, torch.tensor([0, 2, 4]), 3, arena_k, arena_v, 5, 0.25, True,
                                        "reference"), test_utils=("test_schema", "test_faketensor"))


def test_torch_compile_traces_the_api():
    q, k, v, kc, vc = _inputs()

    def step(q, k, v, kc, vc):
        res = regvggt.flash_attn_with_saliency(q, k, v, k_cache=kc, v_cache=vc, saliency_queries=torch.tensor([0, 2]),
                                               return_lse=True, backend="reference")
        return res.out * 2, res.lse, res.saliency

    eager = step(q, k, v, kc, vc)
    compiled = torch.compile(step, fullgraph=True, backend="eager")(q, k, v, kc, vc)
    for a, b in zip(eager, compiled):
        torch.testing.assert_close(a, b)
