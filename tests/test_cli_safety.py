"""What ``regvggt`` must never do to the user's data: delete files it did not write (``--overwrite``), write
into the current folder (``--out ''``), call a cut video complete, read phone photos sideways, leave half files
after a kill, bury a full disk under tracebacks; and the smaller traps around the viewer port, ``--image-size``,
``--points-per-frame``, broken videos and odd-shaped frames."""

import errno
import json
import os

import numpy as np
import pytest

from regvggt.app import inputs, viewer, writers
from regvggt.app.cli import outputs

from helpers import read_run_json as _run_json
from helpers import reconstruct as _reconstruct
from helpers import run_cli
from helpers import write_images as _images

Image = pytest.importorskip("PIL.Image")


@pytest.fixture(scope="module", autouse=True)
def _one_thread(one_thread):
    yield


def _errors(err):
    return [ln for ln in err.splitlines() if ln.startswith("regvggt: error:")]


def _tree(folder):
    return sorted(os.path.relpath(os.path.join(d, n), folder) for d, _, names in os.walk(folder) for n in names)


# --------------------------------------------------------------------------- 1. --overwrite


def test_overwrite_refuses_a_dataset_folder(tmp_path, capsys, ckpt):
    # a TUM sequence: its depth/ is the ground truth, and no regvggt run wrote anything here
    seq = tmp_path / "seq"
    _images(seq / "rgb", names=["1305031102.175304.png", "1305031102.211214.png"])
    _images(seq / "depth", names=["1305031102.160407.png"])
    (seq / "groundtruth.txt").write_text("# ground truth\n")
    before = _tree(seq)
    code, _, err = _reconstruct(capsys, ckpt, seq / "rgb", seq, "--overwrite")
    assert code == 2
    (line,) = _errors(err)
    assert "depth/" in line and "not listed as written by an earlier regvggt run" in line
    assert _tree(seq) == before


def test_overwrite_refuses_a_foreign_run_json(tmp_path, capsys, ckpt):
    inp = _images(tmp_path / "imgs")
    out = tmp_path / "out"
    out.mkdir()
    (out / "run.json").write_text(json.dumps({"experiment": "someone else's"}))
    code, _, err = _reconstruct(capsys, ckpt, inp, out, "--overwrite")
    assert code == 2 and "is not a run.json of regvggt reconstruct" in _errors(err)[0]
    assert json.loads((out / "run.json").read_text()) == {"experiment": "someone else's"}


def test_overwrite_removes_only_what_the_run_listed(tmp_path, capsys, ckpt):
    inp = _images(tmp_path / "imgs", n=3)
    out = tmp_path / "out"
    code, _, err = _reconstruct(capsys, ckpt, inp, out, "--export", "ply,colmap")
    assert code == 0, err
    run = _run_json(out)
    assert run["tool"] == "regvggt" and "depth" in run["written"]["frames"]
    assert "poses_tum.txt" in run["written"]["files"] and "colmap" in run["written"]["folders"]
    # the user's files, inside and beside the run's folders
    (out / "notes.txt").write_text("mine")
    (out / "depth" / "mine.npy").write_bytes(b"mine")
    (out / "view" / "README").write_text("mine")
    code, _, err = _reconstruct(capsys, ckpt, inp, out, "--overwrite", "--max-frames", "1")
    assert code == 0, err
    assert (out / "notes.txt").read_text() == "mine" and (out / "depth" / "mine.npy").read_bytes() == b"mine"
    assert sorted(os.listdir(out / "depth")) == ["000000.npy", "000000.png", "mine.npy"]
    assert sorted(os.listdir(out / "view")) == ["000000.npz", "README"]
    assert not (out / "colmap").exists()  # the earlier run's export, not written this time
    assert _run_json(out)["frames_done"] == 1


def test_overwrite_refuses_to_replace_a_frame_file_it_did_not_write(tmp_path, capsys, ckpt):
    inp = _images(tmp_path / "imgs", n=2)
    out = tmp_path / "out"
    assert _reconstruct(capsys, ckpt, inp, out, "--max-frames", "1")[0] == 0
    (out / "depth" / "000005.npy").write_bytes(b"not ours")  # beyond the run's frames: the user's
    code, _, err = _reconstruct(capsys, ckpt, inp, out, "--overwrite")
    assert code == 2 and os.path.join("depth", "000005.npy") in _errors(err)[0]
    assert (out / "depth" / "000000.npy").exists() and (out / "depth" / "000005.npy").read_bytes() == b"not ours"


# --------------------------------------------------------------------------- 2. --out ''


@pytest.mark.parametrize("blank", ["", "  "])
def test_blank_out_is_refused(tmp_path, capsys, ckpt, monkeypatch, blank):
    inp = _images(tmp_path / "imgs")
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    (cwd / "work.txt").write_text("x")
    monkeypatch.chdir(cwd)
    code, _, err = _reconstruct(capsys, ckpt, inp, blank)
    assert code == 2 and "--out must name an output folder" in _errors(err)[0]
    assert os.listdir(cwd) == ["work.txt"]


# --------------------------------------------------------------------------- 3. truncated videos


def _write_video(path, n, size=(70, 56)):
    av = pytest.importorskip("av")
    # faststart: the index comes first, so half the file still opens and announces all n frames
    opts = {"movflags": "faststart"} if str(path).endswith(".mp4") else {}
    with av.open(str(path), "w", options=opts) as c:
        s = c.add_stream("mpeg4", rate=30)
        s.width, s.height, s.pix_fmt = size[0], size[1], "yuv420p"
        s.bit_rate = 4_000_000
        rng = np.random.default_rng(0)
        for _ in range(n):
            frame = av.VideoFrame.from_ndarray(rng.integers(0, 255, (size[1], size[0], 3), np.uint8), format="rgb24")
            for p in s.encode(frame):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return str(path)


@pytest.mark.parametrize("ext", [".mp4", ".mkv"])
def test_truncated_video_is_said_and_recorded(tmp_path, capsys, ckpt, ext):
    full = _write_video(tmp_path / f"full{ext}", n=20)
    data = open(full, "rb").read()
    cut = tmp_path / f"cut{ext}"
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "out"
    code, _, err = _reconstruct(capsys, ckpt, cut, out)
    assert code == 0, err
    run = _run_json(out)
    done = run["frames_done"]
    assert 0 < done < 20
    assert run["status"] == "completed"
    assert run["truncated_input"] == {"frames_in_source": 20, "frames_decoded": done, "frames_planned": 20,
                                      "frames_processed": done}
    (line,) = [ln for ln in err.splitlines() if "truncated_input" in ln]
    assert line.startswith("regvggt: warning:") and f"{done} frames processed of 20 planned" in line
    # the whole file: nothing to say
    code, _, err = _reconstruct(capsys, ckpt, full, tmp_path / "out_full")
    assert code == 0 and "truncated_input" not in err and "truncated_input" not in _run_json(tmp_path / "out_full")


# --------------------------------------------------------------------------- 4. EXIF orientation


def test_exif_orientation_is_applied(tmp_path, capsys, ckpt):
    rng = np.random.default_rng(0)
    stored = rng.integers(0, 255, (56, 70, 3), dtype=np.uint8)  # as the sensor wrote it: landscape
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 degrees clockwise to display": a phone held upright
    path = tmp_path / "imgs" / "phone.jpg"
    path.parent.mkdir()
    Image.fromarray(stored).save(path, quality=100, exif=exif)
    img = inputs.load_image(str(path))
    assert img.shape == (70, 56, 3)  # portrait, as a viewer shows it
    want = np.rot90(stored, k=-1).astype(np.float64)
    assert np.abs(img.astype(np.float64) - want).mean() < np.abs(img.astype(np.float64) - want[::-1, ::-1]).mean()
    code, _, err = _reconstruct(capsys, ckpt, path.parent, tmp_path / "out")
    assert code == 0, err
    assert np.load(tmp_path / "out" / "depth" / "000000.npy").shape == (56, 56)  # 56 wide, portrait cropped


# --------------------------------------------------------------------------- 5. interrupted writes


def test_a_failed_depth_write_leaves_no_half_file(tmp_path, capsys, ckpt, monkeypatch):
    inp = _images(tmp_path / "imgs", n=3)
    out = tmp_path / "out"
    real_save, calls = np.save, {"n": 0}

    def save(file, arr, *a, **kw):
        calls["n"] += 1
        if calls["n"] == 2:  # the second frame's depth map: half written, then the process dies
            f = open(file, "wb") if isinstance(file, str) else file
            f.write(b"\x93NUMPY\x01\x00")
            f.flush()
            raise RuntimeError("killed mid-write")
        return real_save(file, arr, *a, **kw)

    monkeypatch.setattr(np, "save", save)
    with pytest.raises(RuntimeError, match="killed mid-write"):
        _reconstruct(capsys, ckpt, inp, out)
    assert sorted(os.listdir(out / "depth")) == ["000000.npy", "000000.png"]
    assert np.load(out / "depth" / "000000.npy").shape == (42, 56)
    run = _run_json(out)
    assert run["status"] == "failed" and run["frames_done"] == 1


def test_eval_depth_names_a_truncated_file(tmp_path, capsys):
    pred, gt = tmp_path / "pred", tmp_path / "gt"
    for d in (pred, gt):
        d.mkdir()
        for k in range(2):
            np.save(d / f"{k:06d}.npy", np.full((6, 8), 2.0, np.float32))
    (pred / "000001.npy").write_bytes((pred / "000001.npy").read_bytes()[:90])
    code, _, err = run_cli(capsys, "eval", "depth", pred, gt)
    assert code == 2
    (line,) = _errors(err)
    assert str(pred / "000001.npy") in line and "truncated" in line


def test_eval_depth_takes_the_frames_run_json_calls_complete(tmp_path, capsys):
    out, gt = tmp_path / "out", tmp_path / "gt"
    (out / "depth").mkdir(parents=True)
    gt.mkdir()
    for k in range(2):
        np.save(out / "depth" / f"{k:06d}.npy", np.full((6, 8), 2.0, np.float32))
        np.save(gt / f"{k:06d}.npy", np.full((6, 8), 4.0, np.float32))
    (out / "depth" / "000002.npy").write_bytes(b"\x93NUMPY")  # the frame a kill interrupted
    (out / "run.json").write_text(json.dumps({"tool": "regvggt", "command": "reconstruct", "status": "running",
                                              "frames_done": 2}))
    code, stdout, err = run_cli(capsys, "eval", "depth", out / "depth", gt, "--json")
    assert code == 0, err
    r = json.loads(stdout)
    assert r["frames"] == 2 and r["abs_rel"] == pytest.approx(0.0)
    assert "1 later .npy file(s) are left out" in err


# --------------------------------------------------------------------------- 6. a full disk


@pytest.mark.parametrize("run_json_too", [False, True])
def test_full_disk(tmp_path, capsys, ckpt, monkeypatch, run_json_too):
    inp = _images(tmp_path / "imgs", n=3)
    out = tmp_path / "out"
    real_save, real_json, state = outputs.save_depth, outputs.write_json_atomic, {"n": 0, "full": False}

    def save_depth(folder, frame, *a, **kw):
        if frame == 1:
            state["full"] = True
            path = os.path.join(folder, f"{frame:06d}.npy")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)
        return real_save(folder, frame, *a, **kw)

    def write_json(path, obj):
        if state["full"] and run_json_too:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)
        return real_json(path, obj)

    monkeypatch.setattr(outputs, "save_depth", save_depth)
    monkeypatch.setattr(outputs, "write_json_atomic", write_json)
    code, _, err = _reconstruct(capsys, ckpt, inp, out)
    assert code == 2
    (line,) = _errors(err)
    assert "no space left on device" in line and os.path.join("depth", "000001.npy") in line
    run = _run_json(out)
    if run_json_too:  # best effort: said, and the last record that could be written stays
        assert "run.json not updated" in err and run["frames_done"] == 1
    else:
        assert run["status"] == "failed" and "no space left on device" in run["error"] and run["frames_done"] == 1


# --------------------------------------------------------------------------- 7. the smaller traps


class _NoServer:
    def __init__(self, *a, **kw):
        raise AssertionError(f"viser started with {kw}")


def test_view_port_out_of_range(tmp_path, capsys, monkeypatch):
    pytest.importorskip("viser")
    monkeypatch.setattr("viser.ViserServer", _NoServer)
    code, _, err = run_cli(capsys, "view", tmp_path, "--port", "99999")
    assert code == 2
    (line,) = _errors(err)
    assert "--port" in line and "99999" in line and "65535" in line


def test_viewer_host_that_cannot_listen(monkeypatch):
    pytest.importorskip("viser")
    monkeypatch.setattr("viser.ViserServer", _NoServer)
    with pytest.raises(writers.InputError, match="--host 203.0.113.7: cannot listen there"):
        viewer.start_server("203.0.113.7", 8080)  # TEST-NET-3: no interface of this machine
    with pytest.raises(writers.InputError, match="--view-host no.such.host.invalid: cannot resolve"):
        viewer.start_server("no.such.host.invalid", 8080, host_flag="--view-host")


def test_image_size_far_above_training_is_refused(tmp_path, capsys, ckpt):
    inp = _images(tmp_path / "imgs", n=1)
    code, _, err = _reconstruct(capsys, ckpt, inp, tmp_path / "out", "--image-size", "420")
    assert code == 2
    (line,) = _errors(err)
    assert "--image-size 420 is more than 4x the width the model was trained at (56)" in line
    assert "GiB" in line and "at most 224" in line
    assert not (tmp_path / "out").exists()


def test_image_size_above_training_is_warned(tmp_path, capsys, ckpt):
    inp = _images(tmp_path / "imgs", n=1)
    code, _, err = _reconstruct(capsys, ckpt, inp, tmp_path / "out", "--image-size", "112")
    assert code == 0, err
    (line,) = [ln for ln in err.splitlines() if "--image-size" in ln]
    assert line.startswith("regvggt: warning:") and "trained at (56)" in line and "tokens" in line


def test_points_per_frame_zero_names_that_flag(tmp_path, capsys, ckpt):
    inp = _images(tmp_path / "imgs", n=2)
    code, _, err = _reconstruct(capsys, ckpt, inp, tmp_path / "out", "--points-per-frame", "0")
    assert code == 0, err
    assert "--points-per-frame 0" in err and "--max-points" not in err


def test_video_without_a_video_stream_or_corrupt(tmp_path, capsys, ckpt):
    av = pytest.importorskip("av")
    path = tmp_path / "talk.mp4"
    with av.open(str(path), "w") as c:
        s = c.add_stream("aac", rate=44100)
        for i in range(10):
            frame = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
            frame.sample_rate, frame.pts = 44100, i * 1024
            for p in s.encode(frame):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    code, _, err = _reconstruct(capsys, ckpt, path, tmp_path / "out")
    assert code == 2
    (line,) = _errors(err)
    assert "cannot decode video" in line and "no video stream" in line and "audio streams only" in line
    assert "pip install" not in line
    (tmp_path / "junk.mp4").write_bytes(np.random.default_rng(0).bytes(4096))
    code, _, err = _reconstruct(capsys, ckpt, tmp_path / "junk.mp4", tmp_path / "out")
    assert code == 2
    (line,) = _errors(err)
    assert "corrupt" in line and "junk.mp4" in line and "pip install" not in line


def test_missing_decoder_still_gets_the_install_hint(tmp_path, monkeypatch):
    from regvggt.app import video

    def no_plugin(path):
        raise OSError(f"Could not find a backend to open `{path}` with iomode `r`. FFMPEG: pip install imageio[ffmpeg]")

    monkeypatch.setattr(video, "video_backends", lambda: ["imageio"])
    monkeypatch.setitem(video._PROBES, "imageio", no_plugin)
    with pytest.raises(writers.InputError, match="no video decoder is installed: pip install av"):
        video.probe_video(str(tmp_path / "clip.mp4"))


def test_frames_of_another_aspect_are_named(tmp_path, capsys, ckpt):
    folder = tmp_path / "imgs"
    _images(folder, names=["a.png"], size=(70, 56))
    _images(folder, names=["b_big.png"], size=(140, 112), seed=1)  # same shape, larger: resized, not distorted
    _images(folder, names=["c_portrait.png"], size=(56, 70), seed=2)
    code, _, err = _reconstruct(capsys, ckpt, folder, tmp_path / "out")
    assert code == 0, err
    (line,) = [ln for ln in err.splitlines() if "distorts" in ln]
    assert "c_portrait.png is 56x70" in line and "70x56" in line
    assert [os.path.basename(n) for n in _run_json(tmp_path / "out")["frames_reshaped"]] == ["c_portrait.png"]
