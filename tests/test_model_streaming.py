"""StreamVGGT sessions: policies against each other on a tiny random model, memory accounting, inputs."""

import contextlib

import pytest
import torch

import regvggt
from regvggt.model import StreamVGGT, StreamVGGTConfig
from regvggt.memory import Evict3R, FullCache, RegVGGT
from regvggt.memory.budget import equal_budget, policy_at_equal_budget

from helpers import random_model

# head dim 16 (global), 32 (camera): sizes the kernels support
TINY = StreamVGGTConfig.tiny().to_dict()
DEEP = StreamVGGTConfig.tiny(depth=24).to_dict()  # layers 10..16 exist
HW = (56, 70)  # 4 x 5 patches
N = 5 + 20
OUTPUTS = ("pose_enc", "extrinsic", "intrinsic", "depth", "depth_conf", "world_points", "world_points_conf")


pytestmark = pytest.mark.usefixtures("one_thread")



def images(count, batch=None, seed=1):
    g = torch.Generator().manual_seed(seed)
    shape = (count, 3, *HW) if batch is None else (count, batch, 3, *HW)
    return torch.rand(shape, generator=g, dtype=torch.float64)


def run(model, policy, frames, **kw):
    session = model.stream(policy=policy, **kw)
    return session, [session.step(img) for img in frames]


@pytest.fixture(scope="module")
def tiny():
    return random_model(TINY)


@pytest.fixture(scope="module")
def deep():
    return random_model(DEEP, seed=2)


def test_outputs_shapes(tiny):
    session, preds = run(tiny, FullCache(), images(2, batch=2))
    h, w = HW
    want = dict(pose_enc=(2, 9), extrinsic=(2, 3, 4), intrinsic=(2, 3, 3), depth=(2, h, w), depth_conf=(2, h, w),
                world_points=(2, h, w, 3), world_points_conf=(2, h, w))
    for name, shape in want.items():
        assert tuple(preds[-1][name].shape) == shape, name
        if name != "intrinsic":  # a field of view ReLU'd to 0 by random weights gives an infinite focal
            assert torch.isfinite(preds[-1][name]).all(), name
    assert set(preds[-1]) == set(OUTPUTS)


def test_full_retention_reproduces_full_cache(tiny):
    frames = images(4)
    _, full = run(tiny, FullCache(), frames)
    _, reg = run(tiny, RegVGGT(retention=1.0, regulated_layers="all"), frames)
    for a, b in zip(full, reg):
        for name in OUTPUTS:
            torch.testing.assert_close(b[name], a[name], rtol=1e-10, atol=1e-12)


def test_memory_changes_outputs(tiny):
    # guard for the test above: a smaller memory must change the predictions
    frames = images(3)
    _, full = run(tiny, FullCache(), frames)
    _, reg = run(tiny, RegVGGT(retention=0.2, regulated_layers="all"), frames)
    assert not torch.allclose(full[-1]["depth"], reg[-1]["depth"])


def test_batch_equals_separate_streams(tiny):
    frames = images(3, batch=2)
    _, joint = run(tiny, FullCache(), frames)
    for b in range(2):
        _, alone = run(tiny, FullCache(), frames[:, b])
        for name in OUTPUTS:
            torch.testing.assert_close(joint[-1][name][b], alone[-1][name][0], rtol=1e-10, atol=1e-12)


def test_regvggt_memory_formula(deep):
    policy = RegVGGT(retention=0.2)  # floor(0.2 * 25) = 5 tokens per frame in layers 10..16
    session = deep.stream(policy=policy)
    for t, img in enumerate(images(4), start=1):
        session.step(img)
        rep = session.memory()
        want = [N + (t - 1) * 5 if 10 <= layer <= 16 else N for layer in range(24)]
        assert rep.tokens_per_layer == want
        assert rep.camera_tokens == 4 * t  # camera trunk: every refinement iteration appends
        assert rep.frames == t
        assert rep.bytes == sum(rep.bytes_per_layer) + rep.camera_bytes
        row = 2 * 1 * TINY["embed_dim"] * 8  # K+V, B=1, all heads x head dim, float64
        assert rep.used_bytes_per_layer == [n * row for n in want]


def test_default_regvggt_on_full_depth(deep):
    session = deep.stream()  # RegVGGT(): gamma = 0.01, floor(0.25) = 0 tokens at N = 25
    for img in images(2):
        session.step(img)
    assert session.memory().tokens_per_layer == [N] * 24


@pytest.mark.parametrize("name", ["xstream", "infinite", "evict3r"])
def test_budget_policies_in_the_model(tiny, name):
    frames = images(5)
    budget = equal_budget(N, len(frames), retention=0.2, num_layers=TINY["depth"], regulated_layers=[1, 2])
    policy = policy_at_equal_budget(name, budget)
    session = tiny.stream(policy=policy)
    for t, img in enumerate(frames):
        pred = session.step(img)
        rep = session.memory()
        for origins in rep.origins:  # (B, H, rows, 2): the first frame is never evicted
            assert int((origins[..., 0] == 0).sum(-1).min()) == N
        assert torch.isfinite(pred["depth"]).all()
    rows = sum(rep.tokens_per_layer)
    if name == "infinite":  # the total is InfiniteVGGT's own knob
        assert rows <= budget.infinite_total_budget
    elif name == "xstream":  # each layer capped (the first and current frames are always kept)
        assert max(rep.tokens_per_layer) <= max(budget.xstream_cache_size, 2 * N)
    assert rows < len(frames) * N * TINY["depth"]  # something was evicted


def test_session_reset_and_independence(tiny):
    frames = images(2)
    session, first = run(tiny, FullCache(), frames)
    session.reset()
    again = [session.step(img) for img in frames]
    torch.testing.assert_close(again[-1]["pose_enc"], first[-1]["pose_enc"], rtol=0, atol=0)
    assert session.memory().tokens_per_layer == [2 * N] * TINY["depth"]


def test_first_frame_uses_slot_zero(tiny):
    # the same image as frame 1 and as frame 2 gives different camera tokens (slot 0 vs slot 1)
    img = images(1)[0]
    s = tiny.stream(policy=FullCache())
    a = s.step(img, return_tokens=True)["last_tokens"]
    b = s.step(img, return_tokens=True)["last_tokens"]
    assert a.shape == (1, N, 2 * TINY["embed_dim"])
    assert not torch.allclose(a[:, 0], b[:, 0])


def test_bfloat16_autocast_runs():
    model = random_model(TINY).float()
    session = model.stream(policy=RegVGGT(retention=0.2, regulated_layers="all"), dtype=torch.bfloat16)
    for img in images(2).float():
        pred = session.step(img)
    assert pred["depth"].dtype == torch.float32 and torch.isfinite(pred["depth"]).all()
    assert session.memory_layers[0].arena.dtype == torch.bfloat16
    # matmul weights of the aggregator are stored in bf16; norms, tokens and the heads stay float32
    agg = model.aggregator
    assert agg.global_blocks[0].attn.qkv.weight.dtype == torch.bfloat16
    assert agg.patch_embed.patch_embed.proj.weight.dtype == torch.bfloat16
    assert agg.global_blocks[0].norm1.weight.dtype == torch.float32
    assert agg.camera_token.dtype == torch.float32
    assert all(p.dtype == torch.float32 for p in model.camera_head.parameters())


def test_bfloat16_stored_weights_give_the_autocast_results(monkeypatch):
    frames = images(3).float()
    stored = random_model(TINY).float()
    got = [p for p in _stream(stored, frames, dtype=torch.bfloat16)]
    # the same stream with float32 weights that autocast casts on every use
    monkeypatch.setattr(StreamVGGT, "_store_matmul_weights", lambda self, dtype, heads=False: None)
    cast_per_use = random_model(TINY).float()
    want = [p for p in _stream(cast_per_use, frames, dtype=torch.bfloat16)]
    assert cast_per_use.aggregator.global_blocks[0].attn.qkv.weight.dtype == torch.float32
    for g, w in zip(got, want):
        for name in OUTPUTS:
            assert torch.equal(g[name], w[name]), name


def _stream(model, frames, **kw):
    session = model.stream(policy=RegVGGT(retention=0.2, regulated_layers="all"), **kw)
    return [session.step(img) for img in frames]


def test_a_later_float_stream_gets_the_exact_weights_back():
    frames = images(2)
    want = _stream(random_model(TINY), frames, dtype=torch.float64)
    model = random_model(TINY).float()
    model.stream(dtype=torch.bfloat16).step(frames[0].float())
    assert model.aggregator.global_blocks[0].attn.qkv.weight.dtype == torch.bfloat16
    got = _stream(model, frames, dtype=torch.float64)
    for g, w in zip(got, want):
        for name in OUTPUTS:
            assert torch.equal(g[name], w[name]), name
    # dtype=None: the model's own dtype again, not the half precision of the earlier stream
    model.float().stream(dtype=torch.bfloat16)
    session = model.stream()
    assert session.autocast_dtype is None and model.aggregator.global_blocks[0].attn.qkv.weight.dtype == torch.float32


def test_weights_written_after_a_half_stream_are_not_replaced_by_stale_copies():
    model = random_model(TINY).float()
    model.stream(dtype=torch.bfloat16)
    new = {k: v + 1.0 if v.is_floating_point() else v for k, v in model.state_dict().items()}
    model.load_state_dict(new)  # copied into the bf16 matmul weights
    with pytest.warns(UserWarning, match="written since, so their full-precision values are gone"):
        model.stream(dtype=torch.float32)
    w = model.aggregator.global_blocks[0].attn.qkv.weight
    assert w.dtype == torch.float32 and torch.equal(w, new["aggregator.global_blocks.0.attn.qkv.weight"].bfloat16().float())


def test_cuda_graphs_need_a_cuda_device(tiny):
    if torch.cuda.is_available():
        pytest.skip("checks the CPU-only error")
    with pytest.raises(ValueError, match="cuda_graphs=True needs a CUDA device"):
        tiny.stream(cuda_graphs=True)
    with pytest.raises(TypeError, match="cuda_graphs must be True, False or None"):
        tiny.stream(cuda_graphs="yes")
    assert tiny.stream().cuda_graphs is False


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU")
@pytest.mark.parametrize("policy", [RegVGGT(retention=0.2, regulated_layers=[1, 2]), FullCache(), Evict3R(P=0.5, num_frames=5)],
                         ids=["regvggt", "full", "evict3r"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_cuda_graphs_give_the_eager_results(policy, dtype):
    frames = images(5).float().cuda()
    preds = {}
    for graphs in (False, True):
        model = random_model(TINY, seed=3).float().cuda()
        session = model.stream(policy=policy, dtype=dtype, cuda_graphs=graphs)
        preds[graphs] = [session.step(img, return_tokens=True) for img in frames]
        assert (session._graphs is not None) == graphs
        if graphs:  # the DPT heads replay on a second stream beside the camera head
            assert session._graphs._side is not None
        rep = session.memory()
    tol = dict(rtol=1e-4, atol=1e-4) if dtype == torch.float32 else dict(rtol=2e-2, atol=2e-2)
    for t, (eager, graphed) in enumerate(zip(preds[False], preds[True])):
        for name in (*OUTPUTS, "last_tokens"):
            torch.testing.assert_close(graphed[name], eager[name], **tol, msg=f"frame {t}: {name}")
    # every frame's predictions are its own: the graphs' buffers are not handed out
    assert not torch.equal(preds[True][-1]["depth"], preds[True][-2]["depth"])
    assert rep.frames == len(frames)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU")
@pytest.mark.parametrize("settings", [dict(dtype=torch.float32), dict(dtype=torch.bfloat16)], ids=["fp32", "bf16"])
def test_a_graphed_stream_gives_the_same_outputs_every_time(settings):
    frames = images(4).float().cuda()
    model = random_model(TINY, seed=3).float().cuda()
    first, *others = (run(model, RegVGGT(), frames, **settings)[1] for _ in range(3))
    for other in others:  # the DPT heads' second CUDA stream must race nothing on the first
        for t, (a, b) in enumerate(zip(first, other)):
            for name in OUTPUTS:
                torch.testing.assert_close(b[name], a[name], rtol=0, atol=0, equal_nan=True, msg=f"frame {t}: {name}")


def test_outputs_to_cpu(tiny):
    pred = tiny.stream(policy=FullCache(), outputs_to_cpu=True).step(images(1)[0])
    assert all(t.device.type == "cpu" for t in pred.values())


def test_input_errors(tiny):
    s = tiny.stream(policy=FullCache())
    with pytest.raises(TypeError, match="image must be a torch.Tensor"):
        s.step(images(1)[0].numpy())
    with pytest.raises(ValueError, match=r"\(3,H,W\) or \(B,3,H,W\) RGB, got shape \(1, 4, 56, 70\)"):
        s.step(torch.rand(1, 4, *HW, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"multiples of the patch size 14, got 50x70"):
        s.step(torch.rand(3, 50, 70, dtype=torch.float64))
    with pytest.raises(TypeError, match="floating point"):
        s.step(torch.zeros(3, *HW, dtype=torch.int32))
    s.step(images(1)[0])
    with pytest.raises(ValueError, match=r"share batch size and resolution.*got \(B=1, 28x70\)"):
        s.step(torch.rand(3, 28, 70, dtype=torch.float64))
    with pytest.raises(TypeError, match="policy must be a regvggt MemoryPolicy"):
        tiny.stream(policy="full")
    with pytest.raises(TypeError, match="dtype must be float32, float64, bfloat16, float16 or None"):
        tiny.stream(dtype=torch.int8)


def test_config_defaults_are_official():
    cfg = regvggt.model.StreamVGGTConfig.from_dict({"frames": 3, "height": 1})  # extra keys ignored
    assert (cfg.embed_dim, cfg.depth, cfg.num_heads, cfg.dino_depth, cfg.img_size) == (1024, 24, 16, 24, 518)
    assert (cfg.features, cfg.out_channels, cfg.intermediate_layer_idx) == (256, (256, 512, 1024, 1024), (4, 11, 17, 23))
    assert (cfg.trunk_depth, cfg.camera_heads, cfg.num_register_tokens, cfg.patch_size) == (4, 16, 4, 14)
    with pytest.raises(ValueError, match=r"embed_dim \(30\) must be divisible by num_heads \(4\)"):
        regvggt.model.StreamVGGTConfig.from_dict({"embed_dim": 30, "num_heads": 4})


def test_half_precision_heads_keep_float32_outputs_and_restore_the_weights():
    model = random_model(TINY, seed=4).float()
    frames = images(3).float()
    policy = RegVGGT(retention=0.2, regulated_layers=[1, 2])
    _, ref = run(model, policy, frames, dtype=torch.float32)
    session, fast = run(model, policy, frames, dtype=torch.bfloat16, heads_dtype=torch.bfloat16)
    assert {m.arena.dtype for m in session.camera_memory} == {torch.bfloat16}  # the camera cache too
    assert model.camera_head.pose_branch.fc1.weight.dtype == torch.bfloat16
    for t, (a, b) in enumerate(zip(fast, ref)):
        for name in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
            assert a[name].dtype == torch.float32
            err = ((a[name] - b[name]).norm() / b[name].norm()).item()
            assert err < 5e-2, f"frame {t}: {name} {err:.2e}"
    _, again = run(model, policy, frames, dtype=torch.float32)  # float32 weights come back exactly
    for a, b in zip(again, ref):
        for name in OUTPUTS:
            torch.testing.assert_close(a[name], b[name], rtol=0, atol=0)
    with pytest.raises(TypeError, match="heads_dtype"):
        model.stream(dtype=torch.float32, heads_dtype=torch.bfloat16)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="compiling the pieces is checked on the GPU (minutes on a CPU)")
def test_compiled_pieces_give_the_eager_results():
    frames = images(4).float().cuda()
    model = random_model(TINY, seed=3).float().cuda()
    policy = RegVGGT(retention=0.2, regulated_layers=[1, 2])
    _, eager = run(model, policy, frames, dtype=torch.float32, cuda_graphs=False)
    for graphs in (False, True):
        session, compiled = run(model, policy, frames, dtype=torch.float32, cuda_graphs=graphs, compile=True)
        for t, (a, b) in enumerate(zip(compiled, eager)):
            for name in OUTPUTS:
                torch.testing.assert_close(a[name], b[name], rtol=1e-4, atol=1e-4, msg=f"frame {t}: {name}")
    model.stream(compile=False)
    assert "_compiled_pieces" not in vars(model.aggregator.global_blocks[0])


@pytest.mark.parametrize("policy", [RegVGGT(retention=0.2, regulated_layers=[1, 2]),
                                    RegVGGT(retention=0.2, regulated_layers=[1], anchor=False), FullCache()],
                         ids=["regvggt", "no-anchor", "full"])
def test_expected_frames_allocate_each_arena_once_and_exactly(tiny, policy):
    frames = images(6)
    session = tiny.stream(policy=policy, expected_frames=5)
    capacities = None
    for t, img in enumerate(frames):
        session.step(img)
        arenas = [m.arena for m in (*session.memory_layers, *session.camera_memory) if m.arena is not None]
        if t == 0:
            capacities = [a.capacity for a in arenas]
        elif t < 5:
            assert [a.capacity for a in arenas] == capacities, f"frame {t}: an arena was resized"
        if t == 4:  # the expected end: every arena full, no spare room
            rep = session.memory()
            assert rep.bytes == rep.used_bytes and len(arenas) == len(session.memory_layers) + 4
    assert session.memory().frames == 6  # a longer stream grows as before
    with pytest.raises(ValueError, match="expected_frames"):
        tiny.stream(expected_frames=0)


def test_expected_frames_that_do_not_fit_fall_back_to_growing(tiny, monkeypatch):
    from regvggt.memory import arena as arena_module

    real = arena_module.KVArena._empty

    def tight(self, capacity):
        if capacity > 200:
            raise torch.OutOfMemoryError("simulated")
        return real(self, capacity)

    monkeypatch.setattr(arena_module.KVArena, "_empty", tight)
    session = tiny.stream(policy=FullCache(), expected_frames=1000)  # 25,000 rows a layer: not there
    for img in images(3):
        session.step(img)
    assert session.memory().tokens_per_layer == [3 * N] * TINY["depth"]


def test_origins_have_every_stream_of_a_batch(tiny):
    session = tiny.stream(policy=FullCache())
    for img in images(2, batch=3):
        session.step(img)
    for origins in session.memory().origins:
        assert origins.shape == (3, TINY["num_heads"], 2 * N, 2)
        assert origins[2, -1, -1].tolist() == [1, N - 1]


def test_the_dpt_head_in_channels_last_gives_the_checkpoint_layout(monkeypatch):
    """On a GPU the DPT head runs NHWC (``dpt_head.channels_last``); the values are the NCHW head's."""
    from regvggt.model import dpt_head

    torch.manual_seed(5)
    head = dpt_head.DPTHead(64, patch_size=2, output_dim=4, features=16, out_channels=(8, 16, 32, 32)).double()
    levels = [torch.randn(2, 4 * 6, 64, dtype=torch.float64) for _ in range(4)]
    results = {}
    for nhwc in (False, True):
        monkeypatch.setattr(dpt_head, "channels_last", lambda t, nhwc=nhwc: nhwc)
        results[nhwc] = head(levels, (8, 12))
        fmt = torch.channels_last if nhwc else torch.contiguous_format
        assert head.scratch.output_conv1.weight.is_contiguous(memory_format=fmt)
    for got, want in zip(results[True], results[False]):
        assert got.shape == want.shape
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)


class _KernelJob:
    """A stand-in for the shipped kernels' precompile job: records each wait (the frames done then)."""

    def __init__(self, session_frames, error=None):
        self.waits, self.session_frames, self.error = [], session_frames, error

    def wait(self, timeout=None):
        self.waits.append((self.session_frames(), timeout))
        if self.error:
            raise self.error
        return []


@pytest.mark.parametrize("error", [None, TimeoutError("precompile: 3 variants not compiled in 600 s")])
def test_the_first_frame_waits_for_the_precompiling_kernels(tiny, monkeypatch, error):
    from regvggt.model import streamvggt

    sessions = []
    job = _KernelJob(lambda: sessions[0].frames, error)
    monkeypatch.setattr(streamvggt, "precompile_kernels", lambda device: job)
    session = tiny.stream(policy=RegVGGT())
    sessions.append(session)
    frames = images(3)
    with pytest.warns(UserWarning, match="compile at first launch") if error else contextlib.nullcontext():
        first = session.step(frames[0])
    rest = [session.step(img) for img in frames[1:]]
    assert job.waits == [(0, streamvggt.PRECOMPILE_TIMEOUT_S)]  # once, before the first frame ran
    _, plain = run(tiny, RegVGGT(), frames)
    for got, want in zip([first, *rest], plain):  # the same stream as without it
        for name in OUTPUTS:
            torch.testing.assert_close(got[name], want[name], rtol=0, atol=0, equal_nan=True)


def test_the_few_rows_products_are_the_camera_heads_and_give_its_results(tiny, monkeypatch):
    """With the few-rows kernel on, the camera head's products over one token per stream go to ``linear_rows``
    (here its reference: the routing is what the CPU checks) and the stream's outputs stay the same."""
    from regvggt.model import layers
    from regvggt.ops.linear_rows import MAX_ROWS
    from regvggt.ops.reference import linear_rows_reference

    frames = images(3, batch=2)
    _, plain = run(tiny, RegVGGT(), frames)
    calls = []

    def counted(x, weight, bias=None, gelu=False):
        calls.append((x.shape[:-1].numel(), weight.shape, gelu))
        return linear_rows_reference(x, weight, bias, gelu)

    monkeypatch.setattr(layers, "linear_rows", counted)
    monkeypatch.setattr(layers, "few_rows", lambda x, layer: x.shape[:-1].numel() <= MAX_ROWS)  # on any device
    _, routed = run(tiny, RegVGGT(), frames)
    cam = tiny.camera_head
    per_iteration = 4 * len(cam.trunk) + 1 + 2  # qkv, proj, fc1, fc2 per block; the modulation; the pose branch
    assert len(calls) == 3 * cam.iterations * per_iteration
    assert all(rows == 2 for rows, _, _ in calls)  # one token per stream
    assert sum(gelu for _, _, gelu in calls) == 3 * cam.iterations * (len(cam.trunk) + 1)  # every fc1
    for got, want in zip(routed, plain):
        for name in OUTPUTS:
            torch.testing.assert_close(got[name], want[name], rtol=0, atol=0, equal_nan=True)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="the few-rows kernel runs on a GPU")
@pytest.mark.parametrize("settings", [dict(dtype=torch.float32), dict(dtype=torch.bfloat16),
                                      dict(dtype=torch.bfloat16, heads_dtype=torch.bfloat16)],
                         ids=["float32", "bf16-float32-heads", "bf16-heads"])
@pytest.mark.parametrize("batch", [1, 3, 8, 9])  # 9 rows: more than the kernel takes
def test_the_few_rows_kernel_gives_the_camera_heads_results_on_a_gpu(monkeypatch, settings, batch):
    from regvggt.model import layers

    calls = []
    kernel = layers.linear_rows
    monkeypatch.setattr(layers, "linear_rows", lambda *a, **kw: calls.append(a[1].dtype) or kernel(*a, **kw))
    frames = images(3, batch=batch).float().cuda()
    model = random_model(TINY, seed=3).float().cuda()  # float32: a half dtype autocasts it (not the shared float64 one)
    monkeypatch.setattr(layers, "few_rows_kernel", False)
    _, plain = run(model, RegVGGT(), frames, **settings)
    assert not calls
    monkeypatch.setattr(layers, "few_rows_kernel", True)  # the default
    _, fast = run(model, RegVGGT(), frames, **settings)
    half = "heads_dtype" in settings
    routed = not half and batch <= layers.MAX_ROWS  # float32 rows: the camera head's
    assert set(calls) == ({torch.float32} if routed else set())
    camera_tol = dict(rtol=5e-2, atol=5e-2) if half else dict(rtol=1e-4, atol=1e-4)
    dpt_tol = dict(rtol=1e-2, atol=1e-2) if half else dict(rtol=1e-5, atol=1e-5)  # they do not read the camera head
    for got, want in zip(fast, plain):
        for name in OUTPUTS:
            tol = camera_tol if name in ("pose_enc", "extrinsic", "intrinsic") else dpt_tol
            torch.testing.assert_close(got[name], want[name], equal_nan=True, msg=name, **tol)
