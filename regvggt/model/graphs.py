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

from .layers import AttentionSteps, Beside


class PieceGraphs:
    """CUDA graphs of every piece of ``make_steps(*inputs)`` between its attention requests.

    Capturing records each piece without running it: the answers it is sent
    are placeholder buffers of the answer's shape (q's) and dtype (v's). A
    capture that fails therefore changes no state; the caller can fall back
    to eager execution. All pieces share one memory pool and are always
    replayed in capture order, so a piece may reuse what earlier pieces freed.

    A ``Beside`` request's call is captured as a graph of its own (with a pool
    of its own) and replayed on a second stream, from the point in the forward
    where it was requested, while the pieces and attention calls after it run;
    the first stream waits for it before the last piece, the only one that may
    read its result. With ``beside = False`` it is captured inline instead.

    Run the forward eagerly once first (a stream's first frame does): what
    CUDA libraries set up at their first call (cuBLAS's handle) cannot be
    captured.

    Args:
        make_steps: inputs -> a fresh ``AttentionSteps`` generator. Shapes and
            Python control flow must not depend on input values.
        example_inputs: tensors like the ones every ``run`` will pass.
    """

    beside = True  # False: Beside requests run in line, in the piece that made them

    def __init__(self, make_steps: Callable[..., AttentionSteps], example_inputs: Sequence[torch.Tensor]):
        self.inputs = [t.clone() for t in example_inputs]  # static input buffers
        self._pool = torch.cuda.graph_pool_handle()
        # (graph, buffer the previous attention answer is copied into or None, the request it ends with or None);
        # a piece ending with a Beside request ends with its graph instead, replayed on self._side
        self._pieces: list[tuple[torch.cuda.CUDAGraph, Any, Any]] = []
        self._side = self._side_pool = None
        steps = make_steps(*self.inputs)
        answer, answer_buf, started = None, None, False
        while True:
            graph = torch.cuda.CUDAGraph()
            try:
                # thread_local: other threads (a frame reader, say) may use CUDA while a piece is captured
                with torch.cuda.graph(graph, pool=self._pool, capture_error_mode="thread_local"):
                    request = steps.send(answer) if started else next(steps)
                    while isinstance(request, Beside) and not self.beside:
                        request = steps.send(request.fn(*request.args))
            except StopIteration as done:
                self._pieces.append((graph, answer_buf, None))
                self.result = done.value  # graph-owned tensors, rewritten by every run
                break
            started = True
            if isinstance(request, Beside):
                side_graph, answer = self._capture_beside(request)
                self._pieces.append((graph, answer_buf, side_graph))
                answer_buf = None
            else:
                self._pieces.append((graph, answer_buf, request))
                _, q, _, v = request
                answer = answer_buf = torch.empty(q.shape, dtype=v.dtype, device=q.device)

    def _capture_beside(self, request: Beside) -> tuple[torch.cuda.CUDAGraph, Any]:
        if self._side is None:
            self._side, self._side_pool = torch.cuda.Stream(), torch.cuda.graph_pool_handle()
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph, pool=self._side_pool, stream=self._side, capture_error_mode="thread_local"):
            result = request.fn(*request.args)
        return graph, result

    def __len__(self) -> int:
        return len(self._pieces)

    def run(self, inputs: Sequence[torch.Tensor], attend: Callable[..., torch.Tensor]):
        """Replay every piece on ``inputs``, answering each request with ``attend(tag, q, k, v)``.

        -> the forward's return value, as graph-owned tensors that the next
        ``run`` overwrites (clone what must outlive it).
        """
        for buf, t in zip(self.inputs, inputs):
            buf.copy_(t)
        main = torch.cuda.current_stream()
        side_done = None
        answer = None
        try:
            for graph, answer_buf, request in self._pieces:
                if answer_buf is not None:
                    answer_buf.copy_(answer)
                if request is None and side_done is not None:
                    main.wait_event(side_done)
                    side_done = None
                graph.replay()
                if isinstance(request, torch.cuda.CUDAGraph):
                    side_done = self._replay_beside(request, main)
                elif request is not None:
                    answer = attend(*request)
        finally:  # a run cut short still waits: the next one's pieces rewrite what the side graph reads
            if side_done is not None:
                main.wait_event(side_done)
        return self.result

    def _replay_beside(self, graph: torch.cuda.CUDAGraph, main: torch.cuda.Stream) -> torch.cuda.Event:
        self._side.wait_stream(main)
        with torch.cuda.stream(self._side):
            graph.replay()
        return self._side.record_event()
