"""StreamVGGT: the checkpoint-compatible model and its streaming session.

``StreamVGGT`` holds the weights (``aggregator``, ``camera_head``,
``point_head``, ``depth_head``: the official checkpoint's modules; its
``track_head`` is not part of this model). ``model.stream(policy)`` opens a
``StreamSession`` whose only state across frames is the KV memory: one arena
per global layer (managed by the memory policy) and the camera trunk's
cache. Every ``step`` returns that frame's predictions and keeps nothing else.
"""

from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional, Union

import torch
from torch import nn

from ..memory.policy import FrameInfo, MemoryPolicy, RegVGGT, StepCheckpoint
from .aggregator import Aggregator
from .camera_head import CameraHead
from .compile import compile_pieces, is_compiled, uncompile_pieces
from .config import StreamVGGTConfig
from .dpt_head import DPTHead
from .graphs import PieceGraphs
from .host_copy import to_host
from .layers import AttentionSteps, Beside, run_steps
from .pose import pose_encoding_to_extrinsic_intrinsic

_HALF = (torch.float16, torch.bfloat16)
PRECOMPILE_TIMEOUT_S = 60.0  # a stream's first frame waits at most this long for the shipped kernels (~7 s in turn on 2 cores)


def precompile_kernels(device) -> Any:
    """Start compiling the Triton kernel variants a default stream launches on ``device``, in worker
    processes (``regvggt.kernels.precompile.warm_start``: once per process, nothing when Triton's cache
    holds them) -> the job, which a stream's first frame waits for; None off CUDA or without Triton.
    Call it before a slow model load to overlap the two; a stream calls it itself."""
    if torch.device(device).type != "cuda":
        return None
    try:
        from ..kernels.precompile import warm_start
    except ImportError:  # no Triton: the stream runs PyTorch's ops
        return None
    return warm_start(device)


def hash_triton_early() -> None:
    """Where torch has CUDA and the shipped kernels are precompiled (``REGVGGT_PRECOMPILE`` not 0),
    start hashing Triton's installation in the background (``regvggt.kernels.precompile.
    hash_triton_installation``), which a stream's start would otherwise wait for. It asks nothing of
    the GPU, so a process may still fork workers that use CUDA."""
    if not torch.cuda._is_compiled() or torch.version.hip:
        return
    try:
        from ..kernels import precompile

        if precompile.workers_setting()[1] != 0:
            precompile.hash_triton_installation()
    except Exception:  # no Triton (or one that fails to import): its JIT hashes, if it ever runs
        return


class StreamVGGT(nn.Module):
    """StreamVGGT (aggregator + camera, depth and point heads); sizes from a ``StreamVGGTConfig``."""

    def __init__(self, config: Union[StreamVGGTConfig, Mapping[str, Any], None] = None):
        super().__init__()
        hash_triton_early()  # overlaps the model's build and its checkpoint's load
        cfg = StreamVGGTConfig.from_dict(config)
        self.config = cfg
        dim = 2 * cfg.embed_dim
        self.aggregator = Aggregator(cfg)
        self.camera_head = CameraHead(dim, cfg.trunk_depth, cfg.camera_heads, cfg.mlp_ratio, cfg.camera_iterations)
        dpt = dict(patch_size=cfg.patch_size, features=cfg.features, out_channels=cfg.out_channels)
        self.point_head = DPTHead(dim, output_dim=4, activation="inv_log", **dpt)
        self.depth_head = DPTHead(dim, output_dim=2, activation="exp", **dpt)

    @classmethod
    def from_config(cls, cfg: Union[StreamVGGTConfig, Mapping[str, Any], None] = None) -> "StreamVGGT":
        """Randomly initialized model; ``cfg`` a dict (unknown keys ignored, missing keys = official sizes)."""
        return cls(cfg).eval()

    @classmethod
    def from_pretrained(cls, path_or_hub_id: str = "lch01/StreamVGGT", config=None) -> "StreamVGGT":
        """Load a checkpoint: a local .pth/.pt/.safetensors state_dict (or dict with a "model" key), or a hub id.

        ``config`` gives the sizes (default: the ``config`` a checkpoint dict carries, else the
        official sizes; an explicit one wins, with a warning when they differ). The load is strict:
        missing, unexpected or shape-mismatched keys raise
        ``CheckpointMismatchError`` listing them; ``track_head.*`` keys are
        dropped with a warning that counts them. See ``regvggt.model.loading``.
        """
        from .loading import load_pretrained

        return load_pretrained(cls, path_or_hub_id, config=config)

    def stream(
        self,
        policy=None,
        device: Union[str, torch.device, None] = None,
        dtype: Optional[torch.dtype] = None,
        outputs_to_cpu: bool = False,
        cuda_graphs: Optional[bool] = None,
        compile: bool = False,
        heads_dtype: Optional[torch.dtype] = None,
        expected_frames: Optional[int] = None,
        shard_memory=None,
    ) -> "StreamSession":
        """Open a streaming session.

        Args:
            policy: a ``regvggt.memory.MemoryPolicy`` (default ``RegVGGT()``).
            device: where to run (default: where the model is); the model is moved there.
            dtype: float32 / float64: the model is cast to it. bfloat16 /
                float16: the aggregator runs under autocast, its Linear/Conv
                weights stored in that dtype (cast once, in place: the very
                casts autocast would make every frame, so results are the
                same, with ~1.7 GB less memory); norms, tokens and the heads
                stay float32, as in the official model. A later float32 / float64
                / None stream restores the weights' exact values (kept on the CPU).
                None: the model's own dtype.
            outputs_to_cpu: move every prediction to the CPU as it is returned.
            cuda_graphs: replay each frame's fixed-shape work (everything but
                the global and camera attention, whose memory grows) as CUDA
                graphs, captured on the second frame. None (default): on for
                CUDA devices. Predictions are the same either way. A graphed
                session keeps the weights it was captured with, whatever later
                sessions do to the model.
            compile: ``torch.compile`` the fixed-shape pieces (blocks, heads), fusing
                their small kernels (``regvggt.model.compile``). The first frame
                compiles them (tens of seconds; cached on disk for later processes).
                The model keeps them compiled until a session opens with ``compile=False``.
            heads_dtype: None (default): the camera, depth and point heads and the camera
                trunk's cache run in float32, as in the official model. bfloat16 / float16
                (with a half-precision ``dtype``): the heads run under autocast in it, their
                weights stored in it, and the camera cache holds it: faster and half the
                camera cache's memory, at the accuracy ``benchmarks/check_precision.py`` reports.
            expected_frames: how many frames the stream will have, when known: a policy
                that knows what it keeps (``RegVGGT``, ``FullCache``; every camera cache)
                allocates each arena once, at its size after that many frames, so it is
                never copied to grow and holds no spare room. Longer streams still grow.
            shard_memory: a ``torch.distributed`` process group (or True: the default group)
                whose ranks all run this same stream: each layer's memory is spread over
                them, one shard a rank, and each frame's attention merges the shards' partial
                results exactly (``regvggt.memory.sharded``), so memory and long-memory
                attention per GPU fall as 1/ranks. Append-only policies (``RegVGGT``,
                ``FullCache``) only.
        """
        if shard_memory is not None and shard_memory is not False:
            from ..memory.sharded import ShardedMemory  # torch.distributed only where it is asked for

            policy = ShardedMemory(RegVGGT() if policy is None else policy, None if shard_memory is True else shard_memory)
        return StreamSession(
            self, policy, device=device, dtype=dtype, outputs_to_cpu=outputs_to_cpu, cuda_graphs=cuda_graphs,
            compile=compile, heads_dtype=heads_dtype, expected_frames=expected_frames,
        )

    def _matmul_params(self, heads: bool = False):
        """(name, parameter) of the Linear/Conv weights and biases autocast runs in half precision: the
        aggregator's, and with ``heads`` the camera, depth and point heads' too."""
        modules = [("aggregator", self.aggregator)]
        if heads:
            modules += [("camera_head", self.camera_head), ("depth_head", self.depth_head), ("point_head", self.point_head)]
        for prefix, module in modules:
            for module_name, m in module.named_modules():
                if isinstance(m, (nn.Linear, nn.Conv2d, nn.ConvTranspose2d)):
                    for name, p in m.named_parameters(recurse=False):
                        yield f"{prefix}.{module_name}.{name}", p

    def _store_matmul_weights(self, dtype: torch.dtype, heads: bool = False) -> None:
        """Cast the matmul weights to ``dtype`` in place (the casts autocast makes). Their
        full-precision values stay on the CPU, so that a later float stream gets them back exactly."""
        params = dict(self._matmul_params(heads))
        self._full_precision_matmul = dict(zip(params, to_host(list(params.values()))))
        self._matmul_versions = {}
        for name, p in params.items():
            p.data = p.data.to(dtype)
            self._matmul_versions[name] = p._version
        self._matmul_dtype = (dtype, heads)

    def _restore_matmul_weights(self) -> bool:
        """Undo ``_store_matmul_weights`` -> True. When the weights were written since
        (``load_state_dict``, an optimizer step) the kept values are stale: the current
        ones are cast up instead -> False."""
        params = dict(self._matmul_params(heads=self._matmul_dtype[1]))
        fresh = all(params[n]._version == v for n, v in self._matmul_versions.items())
        full_dtype = self.aggregator.camera_token.dtype
        for name, p in params.items():
            p.data = self._full_precision_matmul[name].to(p.device) if fresh else p.data.to(full_dtype)
        self._full_precision_matmul = self._matmul_versions = self._matmul_dtype = None
        return fresh


@dataclass
class MemoryReport:
    """What a stream holds in memory.

    tokens_per_layer: tokens per head in each global layer's memory.
    bytes_per_layer / used_bytes_per_layer: allocated / occupied K+V bytes per global layer.
    camera_tokens_per_layer: entries per head in each camera trunk block's cache;
    camera_tokens: the largest of them; camera_bytes: allocated bytes of all trunk caches.
    bytes / used_bytes: totals over global layers and the camera cache.
    frames: frames streamed so far.
    origins / camera_origins: per global layer / trunk block, (B, H, rows, 2) int64, the
    (frame, token) of the stream each row came from (for a trunk block the token is the
    refinement iteration); built when first read, so read them before the next ``step``.
    """

    tokens_per_layer: list[int] = field(default_factory=list)
    bytes_per_layer: list[int] = field(default_factory=list)
    used_bytes_per_layer: list[int] = field(default_factory=list)
    camera_tokens_per_layer: list[int] = field(default_factory=list)
    camera_tokens: int = 0
    camera_bytes: int = 0
    camera_used_bytes: int = 0
    frames: int = 0

    _layers: Any = field(default=None, repr=False, compare=False)
    _origins: Any = field(default=None, repr=False, compare=False)

    @property
    def bytes(self) -> int:
        return sum(self.bytes_per_layer) + self.camera_bytes

    def _read_origins(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        if self._origins is None:
            layers, cams = self._layers or ((), ())
            def expand(mem):  # a table shared by the heads, shown per head
                o = mem.origins()
                return o.expand(-1, mem.arena.nheads, -1, 2) if mem.arena is not None else o
            self._origins = ([expand(m) for m in layers], [expand(m) for m in cams])
        return self._origins

    @property
    def origins(self) -> list[torch.Tensor]:
        return self._read_origins()[0]

    @property
    def camera_origins(self) -> list[torch.Tensor]:
        return self._read_origins()[1]

    @property
    def used_bytes(self) -> int:
        return sum(self.used_bytes_per_layer) + self.camera_used_bytes


class StreamSession:
    """Frame-by-frame inference with a memory policy; create with ``StreamVGGT.stream``."""

    def __init__(self, model: StreamVGGT, policy=None, device=None, dtype=None, outputs_to_cpu=False,
                 cuda_graphs=None, compile=False, heads_dtype=None, expected_frames=None):
        if policy is None:
            policy = RegVGGT()
        if not isinstance(policy, MemoryPolicy):
            raise TypeError(f"policy must be a regvggt MemoryPolicy (e.g. RegVGGT(), FullCache()), got {type(policy).__name__}")
        if dtype is not None and dtype not in (torch.float32, torch.float64, *_HALF):
            raise TypeError(f"dtype must be float32, float64, bfloat16, float16 or None, got {dtype}")
        if cuda_graphs is not None and not isinstance(cuda_graphs, bool):
            raise TypeError(f"cuda_graphs must be True, False or None, got {cuda_graphs!r}")
        if not isinstance(compile, bool):
            raise TypeError(f"compile must be True or False, got {compile!r}")
        if expected_frames is not None and (isinstance(expected_frames, bool) or not isinstance(expected_frames, int)
                                            or expected_frames < 1):
            raise ValueError(f"expected_frames must be a positive int or None, got {expected_frames!r}")
        self.expected_frames = expected_frames
        if heads_dtype is not None and (heads_dtype not in _HALF or dtype not in _HALF):
            raise TypeError(
                f"heads_dtype must be None (float32 heads) or, with dtype bfloat16/float16, bfloat16 or float16; "
                f"got heads_dtype={heads_dtype} with dtype={dtype}"
            )
        self.device = torch.device(device) if device is not None else next(model.parameters()).device
        self._precompiling = precompile_kernels(self.device)  # compiling while the weights are stored; waited for by frame 1
        stored_half = getattr(model, "_matmul_dtype", None)
        wanted_half = (dtype, heads_dtype is not None) if dtype in _HALF else None
        if stored_half is not None and wanted_half != stored_half and not model._restore_matmul_weights():
            warnings.warn(
                f"the matmul weights were stored in {stored_half[0]} by an earlier half-precision "
                "stream and written since, so their full-precision values are gone; they are cast up as they "
                "are (reload the checkpoint for full precision)",
                stacklevel=3,
            )
        if dtype in (torch.float32, torch.float64):
            model.to(device=self.device, dtype=dtype)
        else:
            model.to(device=self.device)
        self.autocast_dtype = dtype if dtype in _HALF else None
        self.heads_dtype = heads_dtype
        # autocast casts float32 only (a float64 model runs in float64 under it): store only what it would cast
        if (self.autocast_dtype is not None and model.aggregator.camera_token.dtype == torch.float32
                and getattr(model, "_matmul_dtype", None) != wanted_half):
            model._store_matmul_weights(self.autocast_dtype, heads=heads_dtype is not None)
        if cuda_graphs and self.device.type != "cuda":
            raise ValueError(f"cuda_graphs=True needs a CUDA device, the stream runs on {self.device}")
        self.cuda_graphs = self.device.type == "cuda" if cuda_graphs is None else cuda_graphs
        model.eval()
        if compile != is_compiled(model):
            (compile_pieces if compile else uncompile_pieces)(model)
        self.model = model
        self.policy = policy
        self.outputs_to_cpu = bool(outputs_to_cpu)
        self.compute_dtype = model.aggregator.camera_token.dtype  # images enter in the parameters' dtype
        cfg = model.config
        self.memory_layers = policy.new_memory(cfg.depth)
        self.camera_memory = policy.new_camera_memory(len(model.camera_head.trunk))
        self.frames = 0
        self._shape: Optional[tuple[int, int, int]] = None
        self._keep = cfg.head_layers
        self._graphs: Optional[PieceGraphs] = None
        self._graph_tensors: list[torch.Tensor] = []
        self._failed: Optional[str] = None  # why the stream cannot go on, after a failure it could not undo

    # -- input ---------------------------------------------------------------------

    def _prepare(self, image) -> torch.Tensor:
        if not isinstance(image, torch.Tensor):
            raise TypeError(f"image must be a torch.Tensor (3,H,W) or (B,3,H,W) in [0, 1], got {type(image).__name__}")
        if image.dim() == 3:
            image = image[None]
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"image must be (3,H,W) or (B,3,H,W) RGB, got shape {tuple(image.shape)}")
        if image.dtype == torch.uint8:
            image = image.float() / 255.0
        elif not image.is_floating_point():
            raise TypeError(f"image must be floating point in [0, 1] (or uint8), got dtype {image.dtype}")
        b, _, height, width = image.shape
        p = self.model.config.patch_size
        if height % p or width % p:
            raise ValueError(
                f"image height and width must be multiples of the patch size {p}, got {height}x{width} "
                "(resize to width 518 and a height rounded to a multiple of 14)"
            )
        if self._shape is not None and (b, height, width) != self._shape:
            raise ValueError(
                f"all frames of a stream must share batch size and resolution: the stream is "
                f"(B={self._shape[0]}, {self._shape[1]}x{self._shape[2]}), got (B={b}, {height}x{width})"
            )
        return image.to(device=self.device, dtype=self.compute_dtype)

    def _autocast(self):
        if self.autocast_dtype is None:
            return contextlib.nullcontext()
        # no cast cache: the weights are stored in the autocast dtype already, and graph capture needs it off
        return torch.autocast(device_type=self.device.type, dtype=self.autocast_dtype, cache_enabled=False)

    def _heads_precision(self):
        """The heads' precision: float32 (autocast off), or ``heads_dtype`` autocast."""
        if self.heads_dtype is None:
            return torch.autocast(device_type=self.device.type, enabled=False)
        return torch.autocast(device_type=self.device.type, dtype=self.heads_dtype, cache_enabled=False)

    # -- one frame -----------------------------------------------------------------

    def _frame_steps(self, images: torch.Tensor, first_frame: bool) -> AttentionSteps:
        """One frame, images (B,3,H,W) -> predictions, as a generator of its attention requests:
        ``("global", layer)`` for the aggregator's global blocks, ``("camera", block, iteration)`` for the camera trunk."""
        model, cfg = self.model, self.model.config
        height, width = images.shape[-2:]
        with self._autocast():
            levels = yield from model.aggregator.frame_steps(images, first_frame, self._keep)
        with self._heads_precision():
            if self.autocast_dtype is not None and self.heads_dtype is None:
                levels = {i: t.float() for i, t in levels.items()}
            last = levels[cfg.depth - 1]
            start = model.aggregator.patch_start_idx
            dpt_in = [levels[i % cfg.depth][:, start:] for i in cfg.intermediate_layer_idx]
            # the DPT heads (convolutions) may run beside the camera head (matrix-vector products, small attention)
            dense = yield Beside(self._dense_heads, (dpt_in, (height, width)))
            pose_enc = yield from model.camera_head.steps(last[:, 0])
            (depth, depth_conf), (points, points_conf) = dense
            if self.heads_dtype is not None:  # predictions are float32 whatever the heads ran in
                pose_enc, depth, depth_conf, points, points_conf = (
                    t.float() for t in (pose_enc, depth, depth_conf, points, points_conf))
            extrinsic, intrinsic = pose_encoding_to_extrinsic_intrinsic(pose_enc, (height, width))
        return {
            "pose_enc": pose_enc,
            "extrinsic": extrinsic,
            "intrinsic": intrinsic,
            "depth": depth[..., 0],
            "depth_conf": depth_conf,
            "world_points": points,
            "world_points_conf": points_conf,
            "last_tokens": last,
        }

    def _dense_heads(self, dpt_in: list[torch.Tensor], image_hw: tuple[int, int]):
        """The depth and point heads on the DPT levels -> ((depth, conf), (points, conf))."""
        with self._heads_precision():
            return self.model.depth_head(dpt_in, image_hw), self.model.point_head(dpt_in, image_hw)

    def _wait_for_kernels(self) -> None:
        """Wait for the shipped Triton kernels compiling in workers: the first frame's launches then load them."""
        job, self._precompiling = self._precompiling, None
        try:
            job.wait(timeout=PRECOMPILE_TIMEOUT_S)
        except TimeoutError as exc:
            warnings.warn(f"{exc}; the others compile at first launch", stacklevel=5)  # the caller of step()

    def _attend(self, frame):
        """Answer a frame's attention requests: the memory policy's global attention, the camera cache's."""
        def attend(tag, q, k, v):
            if tag[0] == "global":
                with self._autocast():
                    return self.policy.attend(self.memory_layers[tag[1]], q, k, v, frame)
            with self._heads_precision():
                return self.policy.camera_attend(self.camera_memory[tag[1]], q, k, v, frame, tag[2])

        return attend

    def _frame_graphs(self, images: torch.Tensor) -> Optional[PieceGraphs]:
        """Capture the frame's graphs once (frames after the first share them); None -> run eagerly."""
        if self._graphs is None and self.cuda_graphs:
            try:
                self._graphs = PieceGraphs(lambda x: self._frame_steps(x, first_frame=False), [images])
                # the graphs read these tensors' memory: keep it alive if the model is cast or moved later
                self._graph_tensors = [t.detach() for t in (*self.model.parameters(), *self.model.buffers())]
            except Exception as exc:  # capture runs nothing: falling back loses no state
                self.cuda_graphs = False
                warnings.warn(f"CUDA graph capture failed, the stream runs eagerly: {exc}", stacklevel=3)
        return self._graphs

    @torch.no_grad()  # not inference_mode: arena rows and indices are reused across frames as normal tensors
    def step(self, image: torch.Tensor, *, return_tokens: bool = False) -> dict[str, torch.Tensor]:
        """Predict one frame (3,H,W) or (B,3,H,W) in [0, 1].

        Returns a dict of (B, ...) tensors: ``pose_enc`` (B,9), ``extrinsic``
        (B,3,4) world-to-camera (OpenCV), ``intrinsic`` (B,3,3), ``depth``
        (B,H,W), ``depth_conf`` (B,H,W), ``world_points`` (B,H,W,3),
        ``world_points_conf`` (B,H,W); with ``return_tokens`` also
        ``last_tokens`` (B,N,2C), the last aggregator layer's output.

        A step that raises (out of memory, KeyboardInterrupt, ...) leaves the
        stream as it was before it, so calling it again gives what an
        uninterrupted stream would. Where that cannot be done, the next
        ``step`` raises RuntimeError (``reset`` or a new session starts over).
        """
        if self._failed is not None:
            raise RuntimeError(self._failed)
        images = self._prepare(image)
        before = (self.frames, self._shape)
        saved = StepCheckpoint((*self.memory_layers, *self.camera_memory))
        try:
            out = self._step(images, return_tokens)
        except BaseException as exc:
            self._undo(saved, before, exc)
            raise
        saved.release()
        return out

    def _undo(self, saved: StepCheckpoint, before: tuple, exc: BaseException) -> None:
        """Put the stream back as it was before the frame that raised ``exc``, or mark it unusable."""
        self.frames, self._shape = before
        try:
            saved.restore()
        except BaseException as undo_exc:
            self._failed = (
                f"frame {self.frames} failed with {type(exc).__name__}: {exc}; the stream could not be restored as it "
                f"was before that frame ({type(undo_exc).__name__}: {undo_exc}), so it cannot go on: open a new "
                "session with model.stream(...) (or call reset())"
            )
            if hasattr(exc, "add_note"):  # Python >= 3.11
                exc.add_note(self._failed)

    def _step(self, images: torch.Tensor, return_tokens: bool) -> dict[str, torch.Tensor]:
        model, cfg = self.model, self.model.config
        b, _, height, width = images.shape
        h, w = height // cfg.patch_size, width // cfg.patch_size
        frame = FrameInfo(
            index=self.frames,
            num_tokens=cfg.num_special_tokens + h * w,
            patch_hw=(h, w),
            patch_start_idx=model.aggregator.patch_start_idx,
            num_layers=cfg.depth,
        )
        if self.frames == 0 and self.expected_frames is not None:
            self._size_arenas(frame)
        if self._precompiling is not None:
            self._wait_for_kernels()
        attend = self._attend(frame)
        # The first frame runs eagerly: it takes the first-frame tokens, and warms every kernel up for the capture.
        # Graphs hold no stream state (each replay rewrites their buffers), so a failed frame leaves them usable.
        graphs = self._frame_graphs(images) if self.frames > 0 else None
        if graphs is not None:
            pred = graphs.run([images], attend)  # graph-owned: copied below before the next frame reuses them
        else:
            pred = run_steps(self._frame_steps(images, first_frame=self.frames == 0), attend)
        self.policy.end_frame(self.memory_layers, self.camera_memory, frame)
        names = [n for n in pred if return_tokens or n != "last_tokens"]
        if self.outputs_to_cpu:
            out = {n: pred[n].cpu() for n in names}
        else:
            out = {n: pred[n].clone() if graphs is not None else pred[n] for n in names}
        self.frames += 1
        self._shape = (b, height, width)
        return out

    def _size_arenas(self, frame: FrameInfo) -> None:
        """Tell each memory the rows its policy will hold after ``expected_frames`` (allocated on first use)."""
        t = self.expected_frames
        for mem in self.memory_layers:
            mem.expected_rows = self.policy.rows_after(mem.layer, frame, t)
        camera_rows = self.policy.camera_rows_after(t, self.model.camera_head.iterations)
        for mem in self.camera_memory:
            mem.expected_rows = camera_rows

    # -- accounting ----------------------------------------------------------------

    def memory(self) -> MemoryReport:
        """Tokens and bytes the stream holds now (global-layer arenas and camera trunk cache), and
        where each row came from (``origins``, built when first read)."""
        rep = MemoryReport(frames=self.frames)
        for mem in self.memory_layers:
            rep.tokens_per_layer.append(len(mem))
            rep.bytes_per_layer.append(0 if mem.arena is None else mem.arena.nbytes)
            rep.used_bytes_per_layer.append(0 if mem.arena is None else mem.arena.used_bytes)
        cams = [m.arena for m in self.camera_memory if m.arena is not None]
        rep.camera_tokens_per_layer = [len(m) for m in self.camera_memory]
        rep.camera_tokens = max(rep.camera_tokens_per_layer, default=0)
        rep.camera_bytes = sum(a.nbytes for a in cams)
        rep.camera_used_bytes = sum(a.used_bytes for a in cams)
        rep._layers = (self.memory_layers, self.camera_memory)
        return rep

    def reset(self) -> None:
        """Forget every frame: a fresh stream with the same model and policy."""
        self.memory_layers = self.policy.new_memory(self.model.config.depth)
        self.camera_memory = self.policy.new_camera_memory(len(self.model.camera_head.trunk))
        self.frames = 0
        self._shape = None
        self._graphs, self._graph_tensors = None, []  # the next stream may take another resolution
        self._failed = None

    def __repr__(self) -> str:
        return f"StreamSession(policy={self.policy!r}, frames={self.frames}, device={self.device})"
