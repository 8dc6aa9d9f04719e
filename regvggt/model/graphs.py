"""``PieceGraphs``: a forward split at its attention calls, the pieces in between replayed as CUDA graphs.

A streamed frame launches ~2,000 small kernels (norms, matmuls, RoPE, the
DPT heads) around 40 attention calls whose KV length changes every frame.
The pieces between attention calls have fixed shapes, so each is recorded
once as a CUDA graph and replayed: one launch instead of dozens, and the
host stops being the bottleneck. Attention runs eagerly between the pieces,
where the memory policy decides what the KV memory keeps.

The forward is an ``AttentionSteps`` generator (``regvggt.model.layers``):
it yields ``(tag, q, k, v)`` requests and is sent each answer.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import torch

from .layers import AttentionSteps


class PieceGraphs:
    """CUDA graphs of every piece of ``make_steps(*inputs)`` between its attention requests.

    Capturing records each piece without running it: the answers it is sent
    are placeholder buffers of the answer's shape (q's) and dtype (v's). A
    capture that fails therefore changes no state; the caller can fall back
    to eager execution. All pieces share one memory pool and are always
    replayed in capture order, so a piece may reuse what earlier pieces freed.

    Args:
        make_steps: inputs -> a fresh ``AttentionSteps`` generator. Shapes and
            Python control flow must not depend on input values.
        example_inputs: tensors like the ones every ``run`` will pass.
    """

    def __init__(self, make_steps: Callable[..., AttentionSteps], example_inputs: Sequence[torch.Tensor]):
        self.inputs = [t.clone() for t in example_inputs]  # static input buffers
        self._pool = torch.cuda.graph_pool_handle()
        # (graph, buffer its answer is copied into or None, the request it ends with or None)
        self._pieces: list[tuple[torch.cuda.CUDAGraph, Any, Any]] = []
        steps = make_steps(*self.inputs)
        answer = None
        while True:
            graph = torch.cuda.CUDAGraph()
            try:
                # thread_local: other threads (a frame reader, say) may use CUDA while a piece is captured
                with torch.cuda.graph(graph, pool=self._pool, capture_error_mode="thread_local"):
                    request = next(steps) if answer is None else steps.send(answer)
            except StopIteration as done:
                self._pieces.append((graph, answer, None))
                self.result = done.value  # graph-owned tensors, rewritten by every run
                break
            self._pieces.append((graph, answer, request))
            _, q, _, v = request
            answer = torch.empty(q.shape, dtype=v.dtype, device=q.device)

    def __len__(self) -> int:
        return len(self._pieces)

    def run(self, inputs: Sequence[torch.Tensor], attend: Callable[..., torch.Tensor]):
        """Replay every piece on ``inputs``, answering each request with ``attend(tag, q, k, v)``.

        -> the forward's return value, as graph-owned tensors that the next
        ``run`` overwrites (clone what must outlive it).
        """
        for buf, t in zip(self.inputs, inputs):
            buf.copy_(t)
        answer = None
        for graph, answer_buf, request in self._pieces:
            if answer_buf is not None:
                answer_buf.copy_(answer)
            graph.replay()
            if request is not None:
                answer = attend(*request)
        return self.result
