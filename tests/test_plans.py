"""Plans per call signature (regvggt/ops/plans.py): one key per call, checks once, launches replayed natively.

CPU: the mechanism (keys, the bounded cache, bad input still refused, the recording -> program
translation against a stand-in program). GPU: a plan that went native gives bit-identical results
to the Python launch path, inside a CUDA graph too.
"""

import numpy as np
import pytest
import torch

import regvggt
from regvggt.ops import attention as api
from regvggt.ops import plans
from regvggt.ops.gather_append import _C
from conftest import DEVICE

KEYS = [plans._python_call_key] + ([_C.call_key] if hasattr(_C, "call_key") else [])


@pytest.fixture(autouse=True)
def fresh_plans():
    plans.clear_plans()
    yield
    plans.clear_plans()


# --------------------------------------------------------------------------- keys and the cache


@pytest.mark.parametrize("call_key", KEYS, ids=lambda f: f.__module__ or "C")
def test_call_key_tells_apart_what_a_plan_depends_on(call_key):
    x = torch.randn(2, 8, 4, 16)
    assert call_key(x, None) == call_key(torch.randn(2, 8, 4, 16), None)  # values are not part of it
    others = [
        x.transpose(1, 2).contiguous().transpose(1, 2),  # same shape, other strides
        x.double(),
        x.clone().requires_grad_(),
        torch.nn.Parameter(x.clone(), requires_grad=False),  # a subclass
        torch.empty(2, 8, 4, 16, device="meta"),
        x[:, :4],
    ]
    keys = {call_key(x, None)} | {call_key(t, None) for t in others}
    assert len(keys) == 1 + len(others)
    assert call_key(x, None) != call_key(None, x) != call_key(x, x)
    with pytest.raises(TypeError):
        call_key(x, x.numpy())


@pytest.mark.parametrize("call_key", KEYS, ids=lambda f: f.__module__ or "C")
def test_call_key_holds_each_option_by_type_and_value(call_key):
    options = [None, False, True, 0, 1, -1, 2**62, 0.0, 1.0, -0.5, "bhld", "blhd", "", (-1, -1), (-1, 0), (-1,),
               (1.0, -1), (), torch.float16, torch.bfloat16, torch.device("cpu"), torch.device("meta")]
    keys = [call_key(option) for option in options]
    assert len(set(keys)) == len(options)  # 1, 1.0 and True are equal in Python, not here
    assert keys == [call_key(option) for option in options]
    assert call_key(1, (2, 3)) != call_key((1, 2), 3) and call_key("a", "b") != call_key("ab", "")
    for unsupported in ([1, 2], {"a": 1}, (1, [2]), object(), 3 + 0j):
        with pytest.raises(TypeError):
            call_key(unsupported)


@pytest.mark.skipif(not hasattr(_C, "call_key"), reason="extension not built")
def test_native_key_holds_the_alignment():
    buf = torch.zeros(2 * 8 * 4 * 16 + 1)
    aligned, shifted = buf[:-1].view(2, 8, 4, 16), buf[1:].view(2, 8, 4, 16)
    assert _C.call_key(aligned) != _C.call_key(shifted)


def test_plan_cache_builds_once_per_key_and_stays_bounded():
    cache = plans.PlanCache(limit=3)
    builds = []

    def build(value):
        builds.append(value)
        return value

    assert cache.lookup("a", lambda: build(1)) == 1
    assert cache.lookup("a", lambda: build(2)) == 1
    assert builds == [1]
    for key in "bcdef":
        cache.lookup(key, lambda: build(key))
    assert len(cache) <= 3
    assert cache.lookup(["unhashable"], lambda: build("u")) == "u" and cache.lookup(None, lambda: build("n")) == "n"
    assert builds[-2:] == ["u", "n"] and len(cache) <= 3

    def bad():
        raise ValueError("bad input")

    for _ in range(2):  # a failed build stores nothing: raises every time
        with pytest.raises(ValueError):
            cache.lookup("z", bad)
    assert cache.get("z") is None


def _counting(monkeypatch, module, name):
    calls = []
    original = getattr(module, name)

    def counted(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, counted)
    return calls


def qkv(sq=16, sk=16, h=2, d=16, dtype=torch.float32, device="cpu"):
    return (torch.randn(1, sq, h, d, dtype=dtype, device=device), torch.randn(1, sk, h, d, dtype=dtype, device=device),
            torch.randn(1, sk, h, d, dtype=dtype, device=device))


def test_one_plan_per_signature(monkeypatch):
    builds = _counting(monkeypatch, api, "_plan_call")
    q, k, v = qkv()
    call = regvggt.flash_attn_with_saliency
    call(q, k, v, backend="reference")
    call(*qkv(), backend="reference")  # new values, same signature
    assert len(builds) == 1
    call(q.transpose(1, 2).contiguous().transpose(1, 2), k, v, backend="reference")  # a changed stride
    call(q.double(), k.double(), v.double(), backend="reference")  # a changed dtype
    call(q, k, v, backend="reference", return_lse=True)  # a changed option
    call(q, k, v, backend="reference", softmax_scale=0.5)
    call(q.requires_grad_(), k, v, backend="reference")  # autograd: the custom op's path
    assert len(builds) == 6
    out = call(q, k, v, backend="reference")
    assert out.requires_grad and len(builds) == 6


def test_an_option_of_another_type_runs_without_a_plan(monkeypatch):
    builds = _counting(monkeypatch, api, "_plan_call")
    q, k, v = qkv()
    expected = regvggt.flash_attn_with_saliency(q, k, v, backend="reference", softmax_scale=0.25)
    for _ in range(2):  # a float subclass: no key, so checked and planned afresh each call, and stored nowhere
        out = regvggt.flash_attn_with_saliency(q, k, v, backend="reference", softmax_scale=np.float64(0.25))
        torch.testing.assert_close(out, expected, rtol=0, atol=0)
    assert len(builds) == 3 and len(api._PLANS) == 1


@pytest.mark.parametrize("good, bad, error", [
    ({"softmax_scale": 1.0}, {"softmax_scale": True}, TypeError),
    ({"softcap": 1.0}, {"softcap": True}, TypeError),
    ({"window_size": (1, -1)}, {"window_size": (True, -1)}, TypeError),
    ({"dropout_p": 0.0}, {"dropout_p": 0.1}, ValueError),
    ({"saliency_queries": [0, 3]}, {"saliency_queries": [0, 16]}, ValueError),
    ({"saliency_queries": [0, 3]}, {"saliency_queries": [0.0, 3.0]}, TypeError),
], ids=["scale", "softcap", "window", "dropout", "query-row", "query-dtype"])
def test_a_bad_value_is_refused_after_a_good_call(good, bad, error):
    q, k, v = qkv()
    regvggt.flash_attn_with_saliency(q, k, v, backend="reference", **good)
    with pytest.raises(error):
        regvggt.flash_attn_with_saliency(q, k, v, backend="reference", **bad)


def test_arena_and_layer_calls_plan_once(monkeypatch):
    from regvggt.memory import arena as arena_module
    from regvggt.memory import regulated

    step_builds = _counting(monkeypatch, regulated, "_plan_step")
    arena = regvggt.KVArena(1, 2, 16)
    for _ in range(3):
        regvggt.regulated_attention(*qkv(), arena, topk=2, backend="reference")
    assert len(step_builds) == 1 and len(arena) == 16 + 2 * 2
    regulate_builds = _counting(monkeypatch, arena_module.KVArena, "_plan_regulate")
    q, k, v = qkv()
    lse = regvggt.flash_attn_with_saliency(q, k, v, backend="reference", return_lse=True).lse
    for _ in range(2):
        arena.regulate(q, k, v, lse, topk=2, backend="reference")
    assert len(regulate_builds) == 1
    with pytest.raises(ValueError):
        arena.regulate(q, k, v, lse, topk=0, backend="reference")
    with pytest.raises(TypeError):
        arena.regulate(q, k, v, lse, topk=2.0, backend="reference")


# --------------------------------------------------------------------------- recording -> program


class FakeMeta:
    num_warps, num_ctas, shared = 4, 1, 2048
    launch_pdl = launch_cooperative_grid = False
    global_scratch_size = profile_scratch_size = 0
    tensordesc_meta = None


class FakeCompiled:
    function = 0xF00
    metadata = FakeMeta()

    def __init__(self, signature):
        self.src = type("Src", (), {"signature": signature})()


class FakeProgram:
    """Stands in for regvggt._C.KernelProgram (CUDA builds only)."""

    def __init__(self, num_inputs, num_integers, examples):
        self.num_inputs, self.num_integers, self.examples, self.launches = num_inputs, num_integers, examples, []

    def add_launch(self, *launch):
        self.launches.append(launch)

    def __call__(self, *args):
        return ("replayed", args)


SIGNATURE = {"X": "*fp32", "OUT": "*fp32", "n": "i32", "big": "i64", "scale": "fp32", "start": "i32",
             "ONE": "constexpr", "BLOCK": "constexpr"}


@pytest.fixture
def fake_program(monkeypatch):
    monkeypatch.setattr(plans, "_NATIVE_PROGRAM", FakeProgram)


def record(*args, signature=SIGNATURE, grid=(3, 2)):
    from regvggt.kernels import _launch

    return _launch.LaunchRecord(FakeCompiled(signature), grid, args)


def test_program_maps_tensors_and_packs_scalars(fake_program):
    x, out = torch.randn(4, 8), torch.empty(8, 4)
    launches = [record(x.t(), out, 7, 2**40, 0.5, 123, 1, 64)]  # x.t(): a view of the input
    program = plans.build_program(launches, (x, None), (out,), {"start": 0})
    assert program.num_inputs == 2 and program.num_integers == 1 and program.examples == [out]
    ((function, grid, threads, shared, cells, pointers, integers, scratch),) = program.launches
    assert (function, grid, threads, shared) == (0xF00, (3, 2, 1), 128, 2048)
    assert pointers == [(0, 0), (1, 2)]  # X -> input 0, OUT -> the output (slot 2, after the two inputs)
    assert cells == [0, 0, 7, 2**40, 0x3F000000, 0, 0, 0]  # constexprs dropped; two scratch pointers appended
    assert integers == [(5, 0, False)] and scratch == []


def test_program_takes_the_kernels_working_memory_as_its_own(fake_program):
    pytest.importorskip("triton")
    from regvggt.kernels import _common

    x = torch.randn(4, 8)
    partials = _common.scratch(x.device, "partial_out", (3, 5), torch.float32)
    tickets = _common.zeroed_tickets(x.device, 6)
    launches = [record(partials, tickets, 7, 1, 0.5, 0, 1, 64)]
    program = plans.build_program(launches, (x,), (torch.empty(2),), {})
    ((*_, pointers, _, scratch),) = program.launches
    ids = plans._SCRATCH_IDS
    assert pointers == []
    assert scratch == [(0, ids["partial_out"], 3 * 5 * 4, False), (1, ids["tickets"], tickets.numel() * 4, True)]


def test_one_integer_argument_feeds_parameters_of_several_kernels(fake_program):
    x, out = torch.randn(4, 8), torch.empty(8, 4)
    other = {"X": "*fp32", "length": "i32", "tiles": "i32"}
    launches = [record(x, out, 7, 1, 0.5, 123, 1, 64), record(x, 40, 3, signature=other)]
    integers = plans.NativeReplay(None, 1, integers=(("start", "length"), "tiles")).integers
    assert integers == {"start": 0, "length": 0, "tiles": 1}
    program = plans.build_program(launches, (x,), (out,), integers)
    assert program.num_integers == 2
    assert [launch[6] for launch in program.launches] == [[(5, 0, False)], [(1, 0, False), (2, 1, False)]]


@pytest.mark.parametrize("case", ["ambiguous", "foreign", "not-recordable", "output-view", "integer-specialized",
                                  "integer-absent", "scratch", "no-launch"])
def test_program_refuses_what_it_cannot_replay(fake_program, case):
    x, out = torch.randn(4, 8), torch.empty(8, 4)
    inputs, outputs, integers = (x, None), (out,), {}
    launches = [record(x, out, 7, 1, 0.5, 0, 1, 64)]
    if case == "ambiguous":  # two inputs at one address and a third view of it
        inputs = (x, x.view(-1))
        launches = [record(x.t(), out, 7, 1, 0.5, 0, 1, 64)]
    elif case == "foreign":  # a tensor that is no input or output (a copy, a buffer of its own)
        launches = [record(x.clone(), out, 7, 1, 0.5, 0, 1, 64)]
    elif case == "not-recordable":
        launches = launches + [None]
    elif case == "output-view":
        outputs = (torch.empty(16, 4)[:8],)
    elif case == "integer-specialized":  # Triton made the per-call value a constant: it cannot change
        integers = {"ONE": 0}
    elif case == "integer-absent":  # no launch takes it: the recorded value would be replayed for every call
        integers = {"start": 0, "length": 0}
    elif case == "scratch":
        compiled = launches[0].compiled
        compiled.metadata = type("M", (FakeMeta,), {"global_scratch_size": 128})()
    elif case == "no-launch":
        launches = []
    assert plans.build_program(launches, inputs, outputs, integers) is None


def test_replay_runs_python_then_records_then_the_program(fake_program, monkeypatch):
    from regvggt.kernels import _launch

    monkeypatch.setattr(plans, "native_available", lambda device: True)
    x = torch.randn(4, 8)
    calls = []

    def fn(x, n):
        calls.append(n)
        out = torch.empty(8, 4)
        recorder = getattr(_launch._recorder, "launches", None)
        if recorder is not None:
            recorder.append(record(x, out, 7, 1, 0.5, n, 1, 64))
        return (out,)

    replay = plans.NativeReplay(fn, num_inputs=1, integers=("start",))
    replay.run(x, 5)
    assert not isinstance(replay.run, FakeProgram)
    replay.run(x, 6)
    assert isinstance(replay.run, FakeProgram) and calls == [5, 6]
    assert replay.run(x, 9) == ("replayed", (x, 9)) and calls == [5, 6]


def test_switching_fast_launches_drops_the_plans(monkeypatch):
    pytest.importorskip("triton")
    from regvggt.kernels import _launch

    monkeypatch.setattr(plans, "_NATIVE_PROGRAM", FakeProgram)
    plans.native_available(torch.device("cuda"))  # registers the listener
    q, k, v = qkv()
    regvggt.flash_attn_with_saliency(q, k, v, backend="reference")
    assert len(api._PLANS) == 1
    previous = _launch.set_fast_launch(False)
    _launch.set_fast_launch(previous)
    assert len(api._PLANS) == 0


# --------------------------------------------------------------------------- GPU: native == Python

needs_native = pytest.mark.skipif(
    DEVICE.type != "cuda" or getattr(_C, "KernelProgram", None) is None,
    reason="needs a GPU and the CUDA build of regvggt._C",
)


def _only_plan(cache):
    (plan,) = cache._plans.values()
    return plan


@needs_native
@pytest.mark.parametrize("case", ["plain", "memory-lse", "saliency", "blhd", "gqa", "causal", "window-softcap",
                                  "alibi", "fp16-d128", "fp32"])
def test_native_calls_equal_the_python_path(case):
    dtype = {"fp16-d128": torch.float16, "fp32": torch.float32}.get(case, torch.bfloat16)
    d = 128 if case == "fp16-d128" else 64
    hk = 2 if case == "gqa" else 4
    q = torch.randn(1, 97, 4, d, dtype=dtype, device="cuda")
    k, v = (torch.randn(1, 97, hk, d, dtype=dtype, device="cuda") for _ in range(2))
    kwargs = {"return_lse": True}
    if case in ("memory-lse", "saliency", "gqa"):
        kwargs.update(k_cache=torch.randn(1, hk, 200, d, dtype=dtype, device="cuda"),
                      v_cache=torch.randn(1, hk, 200, d, dtype=dtype, device="cuda"))
    if case == "saliency":
        kwargs["saliency_queries"] = torch.arange(0, 97, 5, device="cuda")
    if case == "blhd":
        kwargs.update(k_cache=torch.randn(1, 150, hk, d, dtype=dtype, device="cuda"),
                      v_cache=torch.randn(1, 150, hk, d, dtype=dtype, device="cuda"), cache_layout="blhd")
    kwargs.update({"causal": {"causal": True}, "window-softcap": {"window_size": (30, 4), "softcap": 20.0},
                   "alibi": {"alibi_slopes": torch.rand(4, device="cuda")}}.get(case, {}))
    first = regvggt.flash_attn_with_saliency(q, k, v, **kwargs)  # the Python path
    regvggt.flash_attn_with_saliency(q, k, v, **kwargs)  # recorded
    plan = _only_plan(api._PLANS)
    used = list(plan.replays._plans.values()) if "saliency_queries" in kwargs else [plan.plain]
    assert used and all(isinstance(r.run, _C.KernelProgram) for r in used)
    native = regvggt.flash_attn_with_saliency(q, k, v, **kwargs)
    for a, b in zip(first, native):
        assert (a is None) == (b is None)
        if a is not None:
            assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
    # fresh inputs of the same signature: still the reference's answer
    q2, k2, v2 = (torch.randn_like(t) for t in (q, k, v))
    again = regvggt.flash_attn_with_saliency(q2, k2, v2, **kwargs)
    expect = regvggt.flash_attn_with_saliency(q2, k2, v2, **kwargs, backend="reference")
    torch.testing.assert_close(again.out.float(), expect.out.float(), atol=2e-2, rtol=2e-2)
    torch.testing.assert_close(again.lse, expect.lse, atol=1e-3, rtol=1e-3)


@needs_native
def test_native_regulated_layers_equal_the_python_path():
    from regvggt.kernels import _launch
    from regvggt.memory import regulated

    frames = [qkv(sq=130, sk=130, h=4, d=64, dtype=torch.bfloat16, device="cuda") for _ in range(6)]
    index = torch.arange(0, 130, 3, device="cuda")

    def stream():
        arena = regvggt.KVArena(1, 4, 64, dtype=torch.bfloat16, device="cuda", capacity=130 + 3)  # grows mid-way
        outs = []
        for q, k, v in frames:
            out, chosen = regvggt.regulated_attention(q, k, v, arena, saliency_queries=index, topk=7,
                                                      return_chosen=True)
            outs.append((out, chosen))
        return outs, arena.k.clone(), arena.v.clone()

    previous = _launch.set_fast_launch(False)  # Triton's own launches: no plan goes native
    try:
        expect = stream()
    finally:
        _launch.set_fast_launch(previous)
    for _ in range(3):  # every step's plan goes native on its second use
        got = stream()
    replays = _only_plan(regulated._PLANS).replays
    assert any(isinstance(replay.run, _C.KernelProgram) for replay in replays._plans.values())
    for (out_e, chosen_e), (out_g, chosen_g) in zip(expect[0], got[0]):
        assert torch.equal(out_e, out_g)
        assert (chosen_e is None and chosen_g is None) or torch.equal(chosen_e, chosen_g)
    assert torch.equal(expect[1], got[1]) and torch.equal(expect[2], got[2])


@needs_native
def test_a_stream_runs_natively_at_lengths_it_has_not_seen(monkeypatch):
    from regvggt.kernels import _launch
    from regvggt.memory import regulated

    frames = [qkv(sq=130, sk=130, h=4, d=64, dtype=torch.bfloat16, device="cuda") for _ in range(24)]

    def stream():
        arena = regvggt.KVArena(1, 4, 64, dtype=torch.bfloat16, device="cuda", capacity=130 + 7 * 23)
        outs = [regvggt.regulated_attention(q, k, v, arena, topk=7, return_chosen=True) for q, k, v in frames]
        return outs, arena.k.clone(), arena.v.clone()

    previous = _launch.set_fast_launch(False)
    try:
        expect = stream()
    finally:
        _launch.set_fast_launch(previous)
    regulated._PLANS.clear()
    python_steps = _counting(monkeypatch, regulated, "_triton_step")
    got = stream()  # one pass: every step after the anchor has a memory length of its own
    replays = _only_plan(regulated._PLANS).replays
    assert len(python_steps) <= 2 * len(replays) < len(frames) - 1  # the rest ran a program
    for (out_e, chosen_e), (out_g, chosen_g) in zip(expect[0], got[0]):
        assert torch.equal(out_e, out_g)
        assert (chosen_e is None and chosen_g is None) or torch.equal(chosen_e, chosen_g)
    assert torch.equal(expect[1], got[1]) and torch.equal(expect[2], got[2])


@needs_native
def test_native_arena_regulate_equals_the_python_path():
    from regvggt.kernels import _launch

    q, k, v = qkv(sq=130, sk=130, h=4, d=64, dtype=torch.bfloat16, device="cuda")
    lse = regvggt.flash_attn_with_saliency(q, k, v, return_lse=True).lse

    def run():
        arena = regvggt.KVArena(1, 4, 64, dtype=torch.bfloat16, device="cuda", capacity=8)
        return [arena.regulate(q, k, v, lse, topk=5) for _ in range(4)], arena.k.clone()

    previous = _launch.set_fast_launch(False)
    try:
        expect = run()
    finally:
        _launch.set_fast_launch(previous)
    for _ in range(3):
        got = run()
    assert all(torch.equal(a, b) for a, b in zip(expect[0], got[0])) and torch.equal(expect[1], got[1])


@needs_native
def test_native_call_inside_a_cuda_graph():
    q, k, v = qkv(sq=64, sk=64, h=4, d=64, dtype=torch.bfloat16, device="cuda")
    kc, vc = (torch.randn(1, 4, 100, 64, dtype=torch.bfloat16, device="cuda") for _ in range(2))
    call = lambda: regvggt.flash_attn_with_saliency(q, k, v, k_cache=kc, v_cache=vc, return_lse=True)  # noqa: E731
    expect = call()
    call()
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        call()  # native now
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        captured = call()
    q.copy_(torch.randn_like(q))
    graph.replay()
    torch.cuda.synchronize()
    fresh = call()
    assert torch.equal(captured.out, fresh.out) and torch.equal(captured.lse, fresh.lse)
    assert not torch.equal(captured.out, expect.out)


@needs_native
def test_native_saliency_follows_the_query_index():
    """The index is not part of a call's key: another size or layout gets its own replay, and every
    result equals Triton's own launch path bit for bit."""
    from regvggt.kernels import _launch

    q, k, v = qkv(sq=97, sk=97, h=4, d=64, dtype=torch.bfloat16, device="cuda")
    first = torch.arange(0, 97, 5, device="cuda")
    indices = [first, first, first, torch.arange(0, 97, 2, device="cuda")[::2], torch.arange(3, device="cuda"), first]

    def run():
        sal = [regvggt.flash_attn_with_saliency(q, k, v, saliency_queries=i).saliency for i in indices]
        arena = regvggt.KVArena(1, 4, 64, dtype=torch.bfloat16, device="cuda")
        steps = [regvggt.regulated_attention(q, k, v, arena, saliency_queries=i, topk=4, return_chosen=True)
                 for i in indices]
        return sal, steps

    previous = _launch.set_fast_launch(False)
    try:
        expect = run()
    finally:
        _launch.set_fast_launch(previous)
    got = run()
    assert all(torch.equal(a, b) for a, b in zip(expect[0], got[0]))
    for (out_e, chosen_e), (out_g, chosen_g) in zip(expect[1], got[1]):
        assert torch.equal(out_e, out_g) and (chosen_e is None or torch.equal(chosen_e, chosen_g))
