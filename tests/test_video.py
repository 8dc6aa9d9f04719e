"""Video input: containers through PyAV, --fps / --stride sampling on the stream's timestamps, the decode thread,
live sources (a fake camera and an HTTP stream on loopback) and the reconstruct options around them."""

import fractions
import functools
import http.server
import json
import threading
import time

import numpy as np
import pytest

from regvggt.app import inputs, video
from regvggt.app.errors import InputError
from regvggt.app.metrics import trajectory

from helpers import run_cli

av = pytest.importorskip("av")
Image = pytest.importorskip("PIL.Image")

SIZE = (64, 48)


def _codec(*names):
    for n in names:
        if n in av.codecs_available:
            return n
    pytest.skip(f"none of the codecs {names} in this PyAV build")


def write_video(path, n=45, fps=30, codec="mpeg4", pts_ms=None):
    """Frame i is flat grey 5*i (so a decoded frame tells its number); ``pts_ms``: variable frame times."""
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=fps)
        s.width, s.height, s.pix_fmt = SIZE[0], SIZE[1], "yuv420p"
        s.bit_rate = 8_000_000  # near-lossless flat frames, so their grey level survives
        if codec == "libx264":
            s.options = {"crf": "1"}
        if pts_ms is not None:
            s.codec_context.time_base = fractions.Fraction(1, 1000)
        for i in range(n):
            f = av.VideoFrame.from_ndarray(np.full((SIZE[1], SIZE[0], 3), 5 * i, np.uint8), format="rgb24")
            if pts_ms is not None:
                f.pts, f.time_base = pts_ms[i], fractions.Fraction(1, 1000)
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return str(path)


def _number(frame) -> int:
    return int(round(float(frame.image.mean()) / 5))


@pytest.mark.parametrize("ext,codecs", [(".mp4", ("mpeg4",)), (".mkv", ("libx264", "h264", "mpeg4")),
                                        (".mov", ("mpeg4",))])
def test_containers_frames_and_timestamps(tmp_path, ext, codecs):
    path = write_video(tmp_path / f"clip{ext}", codec=_codec(*codecs))
    src = inputs.discover(path)
    assert src.kind == "video" and src.fps == pytest.approx(30)
    frames = list(inputs.iter_frames(src))
    assert len(frames) == 45
    assert [_number(f) for f in frames] == list(range(45))
    np.testing.assert_allclose([f.timestamp for f in frames], np.arange(45) / 30, atol=1e-3)
    assert frames[7].name == f"{path}#7" and frames[0].image.shape == (SIZE[1], SIZE[0], 3)


def test_stride_and_fps_sampling(tmp_path):
    src = inputs.discover(write_video(tmp_path / "clip.mp4"))
    got = list(inputs.iter_frames(src, stride=5))
    assert [f.index for f in got] == list(range(0, 45, 5)) == [_number(f) for f in got]
    assert src.planned_frames(stride=5) == 9
    for fps, want in [(1, [0, 30]), (2, [0, 15, 30]), (7.5, [0, 4, 8, 12, 16, 20, 24, 28, 32, 36, 40, 44]),
                      (100, list(range(45)))]:
        got = list(inputs.iter_frames(src, fps=fps))
        assert [f.index for f in got] == want, fps
        assert [_number(f) for f in got] == want
        assert src.planned_frames(fps=fps) == len(want)
    assert [f.index for f in inputs.iter_frames(src, fps=2, max_frames=2)] == [0, 15]


def test_fps_follows_timestamps_of_variable_frame_rate(tmp_path):
    pts = [0, 100, 150, 900, 1000, 1400, 2100, 2950, 3000]
    src = inputs.discover(write_video(tmp_path / "vfr.mkv", n=len(pts), codec=_codec("mpeg4"), pts_ms=pts))
    frames = list(inputs.iter_frames(src))
    np.testing.assert_allclose([f.timestamp for f in frames], np.array(pts) / 1000, atol=1e-3)
    # 1 per second: the first frame of [0,1), [1,2), [2,3), [3,4) -- not every 30th frame
    assert [f.index for f in inputs.iter_frames(src, fps=1)] == [0, 4, 6, 8]
    assert [f.index for f in inputs.iter_frames(src, fps=2)] == [0, 3, 4, 6, 7, 8]


def test_sampler_rules():
    s = video.FrameSampler(fps=1, stream_fps=10)  # no timestamps: index / stream fps
    assert [i for i in range(35) if s(i, None)] == [0, 10, 20, 30]
    with pytest.raises(InputError, match="--fps needs frame timestamps"):
        video.FrameSampler(fps=1)(0, None)
    with pytest.raises(InputError, match="--fps must be > 0"):
        video.FrameSampler(fps=0)
    with pytest.raises(InputError, match="--stride must be >= 1"):
        video.FrameSampler(stride=0)
    assert video.count_sampled([0.0, 0.4, 0.5, 0.99, 1.0, 1.5], fps=2) == 4


def test_fps_on_images(tmp_path):
    for name in ("1.000000.png", "1.300000.png", "1.600000.png", "2.100000.png", "2.200000.png"):
        Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / name)
    src = inputs.discover(str(tmp_path))
    assert [f.index for f in inputs.iter_frames(src, fps=2)] == [0, 2, 3]
    assert src.planned_frames(fps=2) == 3
    (tmp_path / "other").mkdir()
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "other" / "a.png")
    with pytest.raises(InputError, match="--fps needs timestamps"):
        inputs.discover(str(tmp_path / "other")).planned_frames(fps=1)


# --------------------------------------------------------------------------- #
# The decode thread
# --------------------------------------------------------------------------- #

def test_decoding_runs_in_a_bounded_background_thread(tmp_path, monkeypatch):
    src = inputs.discover(write_video(tmp_path / "clip.mp4"))
    decoded, threads = [], set()
    real = inputs.iter_video

    def counting(*a, **kw):
        for item in real(*a, **kw):
            decoded.append(item[0])
            threads.add(threading.current_thread().name)
            yield item

    monkeypatch.setattr(inputs, "iter_video", counting)
    it = inputs.iter_frames(src, prefetch=3)
    assert next(it).index == 0
    time.sleep(0.5)  # the thread decodes ahead, but only as far as the queue allows
    assert threads == {"regvggt-decode"}
    assert 2 <= len(decoded) <= 1 + 3 + 1  # handed out + queued + the one waiting for room
    (decoder,) = [t for t in threading.enumerate() if t.name == "regvggt-decode"]
    it.close()  # stops the thread
    decoder.join(5)
    assert not decoder.is_alive() and len(decoded) < 45
    # prefetch=0 decodes in the caller's thread
    threads.clear()
    assert len(list(inputs.iter_frames(src, max_frames=2, prefetch=0))) == 2
    assert threads == {threading.current_thread().name}


def test_background_iterator_bound_overlap_errors_and_close():
    produced = []

    def slow(n, delay):
        for i in range(n):
            time.sleep(delay)
            produced.append(i)
            yield i

    bg = video.BackgroundIterator(slow(100, 0.0), maxsize=2, poll=0.02)
    assert next(bg) == 0
    time.sleep(0.3)
    assert len(produced) <= 1 + 2 + 1  # taken + queued + the one waiting to be queued
    bg.close()
    assert not bg.thread.is_alive()

    # producer and consumer overlap: while the consumer holds item 0, the producer goes on to fill the queue
    produced.clear()
    bg = video.BackgroundIterator(slow(10, 0.0), maxsize=2, poll=0.02)
    assert next(bg) == 0
    deadline = time.monotonic() + 10  # generous: a loaded machine only delays it, a blocked producer never gets there
    while len(produced) < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(produced) >= 3
    assert list(bg) == list(range(1, 10))

    def broken():
        yield 1
        raise InputError("disk gone")

    it = video.BackgroundIterator(broken())
    assert next(it) == 1
    with pytest.raises(InputError, match="disk gone"):
        next(it)
    with pytest.raises(ValueError, match="maxsize"):
        video.BackgroundIterator([], maxsize=0)


# --------------------------------------------------------------------------- #
# Live sources
# --------------------------------------------------------------------------- #

def _fake_camera(n=200, period=0.01):
    def frames():
        for i in range(n):
            time.sleep(period)
            yield np.full((SIZE[1], SIZE[0], 3), i % 256, np.uint8)
    return frames()


def test_live_source_drops_stale_frames(monkeypatch):
    monkeypatch.setattr(inputs, "open_live", lambda spec: _fake_camera())
    src = inputs.discover("0")
    assert src.kind == "live" and src.planned_frames(max_frames=5) == 5 and src.length is None
    got = []
    t_start = time.time()
    for f in inputs.iter_frames(src, max_frames=5):
        got.append(f)
        time.sleep(0.06)  # the model is slower than the 100 fps camera
    idx = [f.index for f in got]
    assert len(got) == 5 and idx == sorted(idx) and len(set(idx)) == 5
    assert idx[-1] - idx[0] >= 12  # frames in between were dropped
    assert all(int(f.image[0, 0, 0]) == f.index for f in got)  # each frame is the one captured as that index
    assert all(t_start - 1 <= f.timestamp <= time.time() for f in got)  # capture wall-clock times
    assert not [t for t in threading.enumerate() if t.name == "regvggt-live"]


def test_live_reader_newest_frame_end_and_error():
    r = video.LiveReader(_fake_camera(n=30, period=0.005), poll=0.02)
    time.sleep(0.4)  # the source ends while nobody reads
    i, _, img = r.next()
    assert i == 29 and r.dropped == 29
    with pytest.raises(StopIteration):
        r.next()

    def broken():
        yield np.zeros((2, 2, 3), np.uint8)
        raise OSError("camera unplugged")

    r = video.LiveReader(broken(), poll=0.02)
    time.sleep(0.1)
    r.next()
    with pytest.raises(OSError, match="unplugged"):
        r.next()


def test_live_specs_and_unopenable(monkeypatch):
    assert video.is_live_spec("0") and video.is_live_spec("/dev/video2") and video.is_live_spec("rtsp://cam/1")
    assert video.is_live_spec("HTTPS://x/y.m3u8") and not video.is_live_spec("clip.mp4")
    monkeypatch.setattr(video, "video_backends", lambda: [])
    with pytest.raises(InputError, match="cannot open live source 7"):
        inputs.discover("7")


@pytest.fixture()
def http_server(tmp_path):
    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *a):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Quiet, directory=str(tmp_path)))
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def test_http_stream_through_pyav(tmp_path, http_server):
    write_video(tmp_path / "clip.mp4", n=50)
    src = inputs.discover(f"{http_server}/clip.mp4")
    assert src.kind == "live"
    got = [(f.index, _number(f)) for f in inputs.iter_frames(src, max_frames=4)]
    assert len(got) == 4 and all(i == n for i, n in got)
    with pytest.raises(InputError, match="cannot open live source"):
        inputs.discover(f"{http_server}/missing.mp4")


# --------------------------------------------------------------------------- #
# reconstruct on a video
# --------------------------------------------------------------------------- #



def _reconstruct(capsys, ckpt, inp, out, *extra):
    code, _, err = run_cli(capsys, "reconstruct", inp, "--checkpoint", ckpt[0], "--config", ckpt[1], "--out", out,
                           "--device", "cpu", "--no-depth-png", *extra)
    return code, err


def test_reconstruct_video_fps(tmp_path, capsys, ckpt):
    path = write_video(tmp_path / "clip.mp4", n=40)
    out = tmp_path / "out"
    code, err = _reconstruct(capsys, ckpt, path, out, "--fps", "2")
    assert code == 0, err
    traj = trajectory.read_tum(out / "poses_tum.txt")
    np.testing.assert_allclose(traj.timestamps, [0.0, 0.5, 1.0], atol=1e-3)  # the stream's times, in seconds
    run = json.loads((out / "run.json").read_text())
    assert run["input"]["frames_planned"] == 3 and run["frames_done"] == 3


def test_reconstruct_fps_usage_errors(tmp_path, capsys, ckpt):
    path = write_video(tmp_path / "clip.mp4", n=5)
    code, err = _reconstruct(capsys, ckpt, path, tmp_path / "o1", "--fps", "1", "--stride", "2")
    assert code == 2 and "regvggt: error: --fps" in err and not (tmp_path / "o1").exists()
    code, err = _reconstruct(capsys, ckpt, path, tmp_path / "o2", "--fps", "-3")
    assert code == 2 and "--fps must be > 0" in err
