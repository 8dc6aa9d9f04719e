"""A step that raises leaves the stream as it was before it: retrying it gives the uninterrupted stream.

Failures are injected on frame 3 of 5 of a 24-layer tiny model (float64, CPU), in the middle of the
global stack (layer 12, a regulated layer, after its memory took the frame), in the camera trunk (after
the aggregator filled every layer), in Evict3R's eviction after the frame, and on the first frame.
Where the stream cannot be put back, the next step must raise instead of predicting.
"""

import functools

import pytest
import torch

from regvggt.memory import FullCache, InfiniteVGGT, RegulatedEvict3R, RegVGGT, XStreamVGGT
from regvggt.memory import policy as policy_module
from regvggt.memory.policy import StreamState
from regvggt.memory.baselines import evict3r
from regvggt.memory.budget import equal_budget, policy_at_equal_budget
from regvggt.model import StreamVGGT, StreamVGGTConfig

from helpers import random_model

DEEP = StreamVGGTConfig.tiny(depth=24).to_dict()
HW = (56, 70)  # 4 x 5 patches
N = 5 + 20
FRAMES = 5
FAIL_AT = 3  # 0-based frame that fails once
LAYER = 12
OUTPUTS = ("pose_enc", "extrinsic", "intrinsic", "depth", "depth_conf", "world_points", "world_points_conf")
BUDGET = equal_budget(N, FRAMES, retention=0.2, num_layers=24)

POLICIES = {
    "regvggt": lambda: RegVGGT(retention=0.2),
    "full": FullCache,
    "xstream": lambda: XStreamVGGT(cache_size=60),  # global layers keep the first, current and 10 scored rows
    "xstream_small": lambda: XStreamVGGT(cache_size=12),  # also prunes the camera trunk's cache from frame 3
    "infinite": lambda: InfiniteVGGT(total_budget=1000),
    "evict3r": lambda: policy_at_equal_budget("evict3r", BUDGET),
    "regulated_evict3r": lambda: RegulatedEvict3R(retention=0.2),
}
BASELINES = ["xstream", "xstream_small", "infinite", "evict3r", "regulated_evict3r"]

pytestmark = pytest.mark.usefixtures("one_thread")


class Injected(RuntimeError):
    pass


@functools.lru_cache(maxsize=None)
def model():
    return random_model(DEEP)


@functools.lru_cache(maxsize=None)
def frames():
    g = torch.Generator().manual_seed(1)
    return torch.rand((FRAMES, 3, *HW), generator=g, dtype=torch.float64)


def snapshot(value):
    if isinstance(value, torch.Tensor):
        return value.clone()
    if isinstance(value, StreamState):
        return {k: snapshot(v) for k, v in vars(value).items()}
    return value


def state(session):
    """What the stream holds: rows and origins of every global layer and trunk block, the policy's
    per-row scores and per-stream state, frames seen."""
    rep = session.memory()
    mems = (*session.memory_layers, *session.camera_memory)
    return dict(
        frames=rep.frames,
        tokens=rep.tokens_per_layer,
        camera=rep.camera_tokens_per_layer,
        origins=[o.clone() for o in rep.origins],
        camera_origins=[o.clone() for o in rep.camera_origins],
        rows=[{k: t.clone() for k, t in m.rows.items()} for m in mems],
        policy_state={k: snapshot(v) for m in mems[:1] for k, v in m.shared.items() if isinstance(v, StreamState)},
    )


@functools.lru_cache(maxsize=None)
def reference(name, **kw):
    """The uninterrupted stream: predictions of every frame and the state after each."""
    session = model().stream(policy=POLICIES[name](), **kw)
    preds, states = [], []
    for img in frames():
        preds.append(session.step(img))
        states.append(state(session))
    return preds, states


def assert_equal(got, want, where):
    if isinstance(want, torch.Tensor):
        assert torch.equal(got, want), where
    elif isinstance(want, dict):
        assert got.keys() == want.keys(), where
        for key in want:
            assert_equal(got[key], want[key], f"{where}[{key!r}]")
    elif isinstance(want, list):
        assert len(got) == len(want), where
        for i, (a, b) in enumerate(zip(got, want)):
            assert_equal(a, b, f"{where}[{i}]")
    else:
        assert got == want, where


def assert_state(got, want):
    assert_equal(got, want, "state")


def assert_preds(got, want, frame):
    for name in OUTPUTS:
        torch.testing.assert_close(got[name], want[name], rtol=0, atol=1e-12, msg=f"frame {frame}: {name}")


def fail_once(fn, when, error, after=True):
    """``fn`` that raises ``error`` once, the first time ``when(*args)`` holds (after running, or instead)."""
    armed = [True]

    def wrapped(*args):
        hit = armed[0] and when(*args)
        if hit and not after:
            armed[0] = False
            raise error
        out = fn(*args)
        if hit:
            armed[0] = False
            raise error
        return out

    return wrapped


def in_global_layer(error, after=True, at=FAIL_AT):
    def install(session):
        session.policy.attend = fail_once(
            session.policy.attend, lambda mem, q, k, v, frame: mem.layer == LAYER and frame.index == at,
            error, after)
    return install


def in_camera_trunk(error):
    def install(session):  # block 1 of the trunk, third refinement iteration
        session.policy.camera_attend = fail_once(
            session.policy.camera_attend, lambda mem, q, k, v, frame, it: (mem.layer, frame.index, it) == (1, FAIL_AT, 2),
            error)
    return install


def check_retry(name, install, error_type, fail_at=FAIL_AT, inspect=True, **kw):
    """Stream with the failure installed; the failed frame, retried, and the rest equal the reference.
    ``inspect``: read the memory after every frame (which merges its pending origin notes)."""
    want_preds, want_states = reference(name, **kw)
    session = model().stream(policy=POLICIES[name](), **kw)
    install(session)
    for t, img in enumerate(frames()):
        if t == fail_at:
            with pytest.raises(error_type):
                session.step(img)
            assert session.frames == fail_at
            if inspect and fail_at:
                assert_state(state(session), want_states[fail_at - 1])
            elif inspect:
                assert session.memory().tokens_per_layer == [0] * 24
        assert_preds(session.step(img), want_preds[t], t)
        if inspect or t == FRAMES - 1:
            assert_state(state(session), want_states[t])


@pytest.mark.parametrize("name", list(POLICIES))
def test_failure_in_a_middle_global_layer_is_undone(name):
    check_retry(name, in_global_layer(torch.OutOfMemoryError("injected: out of memory")), torch.OutOfMemoryError)


@pytest.mark.parametrize("name", list(POLICIES))
def test_failure_in_the_camera_head_is_undone(name):
    check_retry(name, in_camera_trunk(Injected("injected")), Injected)


@pytest.mark.parametrize("name", ["regvggt", "xstream_small"])
def test_origin_notes_merged_during_the_failed_frame_are_undone(name, monkeypatch):
    # the memory is not read between frames, and notes merge every 3: the failed frame merges some
    monkeypatch.setattr(policy_module, "_MERGE_EVERY", 3)
    check_retry(name, in_camera_trunk(Injected("injected")), Injected, inspect=False)


@pytest.mark.parametrize("name", ["regvggt", "full", "infinite"])
def test_failure_before_a_layer_attends_is_undone(name):
    # InfiniteVGGT evicts before attention: layers 0..11 have evicted, layer 12 has not
    check_retry(name, in_global_layer(Injected("injected"), after=False), Injected)


@pytest.mark.parametrize("name", ["regvggt", "xstream", "evict3r"])
def test_keyboard_interrupt_is_undone(name):
    check_retry(name, in_global_layer(KeyboardInterrupt()), KeyboardInterrupt)


@pytest.mark.parametrize("name", ["evict3r", "regulated_evict3r"])
def test_failure_during_eviction_after_the_frame_is_undone(name, monkeypatch):
    reference(name)  # the uninterrupted stream, before the failure is installed (the cache may be cold)
    # layers 0..12 have evicted, the rest have not
    evict = fail_once(evict3r._evict, lambda mem, count, frame: mem.layer == LAYER and frame.index == FAIL_AT,
                      torch.OutOfMemoryError("injected: out of memory"))
    monkeypatch.setattr(evict3r, "_evict", evict)
    check_retry(name, lambda session: None, torch.OutOfMemoryError)


@pytest.mark.parametrize("expected_frames", [None, FRAMES])
def test_failure_on_the_first_frame_is_undone(expected_frames):
    check_retry("regvggt", in_global_layer(Injected("injected"), at=0), Injected, fail_at=0,
                expected_frames=expected_frames)


def test_an_eviction_cut_off_while_rewriting_the_memory_makes_the_next_step_raise():
    # the memory is cleared and half rewritten: there is no exact way back, so the stream must stop
    session = model().stream(policy=XStreamVGGT(cache_size=60))
    for img in frames()[:FAIL_AT]:
        session.step(img)
    arena = session.memory_layers[LAYER].arena
    arena.append = fail_once(arena.append, lambda k, v: len(arena) == 0, Injected("injected: rewrite failed"))
    with pytest.raises(Injected):
        session.step(frames()[FAIL_AT])
    for _ in range(2):
        with pytest.raises(RuntimeError, match=r"frame 3 failed with Injected: injected: rewrite failed.*new session"):
            session.step(frames()[FAIL_AT])
    session.reset()  # a fresh stream works again
    want_preds, _ = reference("xstream")
    assert_preds(session.step(frames()[0]), want_preds[0], 0)


def test_a_failed_restore_makes_the_next_step_raise(monkeypatch):
    session = model().stream(policy=FullCache())
    for img in frames()[:FAIL_AT]:
        session.step(img)
    in_global_layer(torch.OutOfMemoryError("injected: out of memory"))(session)

    def restore(self):
        raise torch.OutOfMemoryError("no room to restore")

    monkeypatch.setattr(policy_module.StepCheckpoint, "restore", restore)
    with pytest.raises(torch.OutOfMemoryError, match="injected"):
        session.step(frames()[FAIL_AT])
    with pytest.raises(RuntimeError, match=r"frame 3 failed with OutOfMemoryError: injected.*no room to restore"):
        session.step(frames()[FAIL_AT])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU")
@pytest.mark.parametrize("name", ["regvggt", "xstream_small", "infinite", "evict3r"])
def test_failure_with_cuda_graphs_is_undone(name):
    torch.manual_seed(0)
    cuda = StreamVGGT.from_config(DEEP).double().cuda()
    imgs = frames().cuda()

    def stream():
        return cuda.stream(policy=POLICIES[name](), cuda_graphs=True)

    plain = stream()
    want = [plain.step(img) for img in imgs]
    session = stream()
    in_global_layer(torch.OutOfMemoryError("injected: out of memory"))(session)
    for t, img in enumerate(imgs):
        if t == FAIL_AT:
            with pytest.raises(torch.OutOfMemoryError):
                session.step(img)
        assert_preds(session.step(img), want[t], t)
    assert session._graphs is not None
    assert session.memory().tokens_per_layer == plain.memory().tokens_per_layer
