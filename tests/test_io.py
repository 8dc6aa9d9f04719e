"""Input discovery, decoding, preprocessing and the streaming writers."""

import json
import os

import numpy as np
import pytest

from regvggt.app import errors, inputs, plots, ply, video, writers
from regvggt.app.metrics import trajectory

Image = pytest.importorskip("PIL.Image")


def _write_images(folder, names, size=(70, 56), seed=0):
    os.makedirs(folder, exist_ok=True)
    rng = np.random.default_rng(seed)
    for n in names:
        Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(os.path.join(folder, n))


def test_natural_sort_and_discover_folder(tmp_path):
    _write_images(tmp_path, ["f10.png", "f2.png", "f1.png"])
    (tmp_path / "notes.txt").write_text("not an image")
    src = inputs.discover(str(tmp_path))
    assert src.kind == "images" and src.length == 3
    assert [os.path.basename(p) for p in src.paths] == ["f1.png", "f2.png", "f10.png"]
    assert src.planned_frames(stride=2) == 2 and src.planned_frames(max_frames=1) == 1


def test_discover_glob_single_and_errors(tmp_path):
    _write_images(tmp_path, ["a1.jpg", "a3.jpg", "b2.jpg"])
    src = inputs.discover(str(tmp_path / "a*.jpg"))
    assert [os.path.basename(p) for p in src.paths] == ["a1.jpg", "a3.jpg"]
    assert inputs.discover(str(tmp_path / "b2.jpg")).length == 1
    with pytest.raises(errors.InputError, match="not found"):
        inputs.discover(str(tmp_path / "missing"))
    with pytest.raises(errors.InputError, match="no image files match"):
        inputs.discover(str(tmp_path / "z*.png"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(errors.InputError, match="no images in folder"):
        inputs.discover(str(tmp_path / "empty"))
    (tmp_path / "x.xyz").write_text("?")
    with pytest.raises(errors.InputError, match="neither an image"):
        inputs.discover(str(tmp_path / "x.xyz"))


def test_iter_frames_stride_timestamps_and_corrupt(tmp_path):
    _write_images(tmp_path, ["1305031102.175304.png", "1305031102.211214.png", "1305031102.243211.png"])
    frames = list(inputs.iter_frames(inputs.discover(str(tmp_path))))
    assert [f.timestamp for f in frames] == pytest.approx([1305031102.175304, 1305031102.211214, 1305031102.243211])
    assert frames[0].image.shape == (56, 70, 3) and frames[0].image.dtype == np.uint8
    (tmp_path / "1305031102.300000.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    frames = list(inputs.iter_frames(inputs.discover(str(tmp_path)), stride=3))
    assert [f.index for f in frames] == [0, 3]
    assert frames[1].image is None and frames[1].error and frames[1].name.endswith("300000.png")
    frames = list(inputs.iter_frames(inputs.discover(str(tmp_path)), max_frames=2))
    assert len(frames) == 2


def test_rgba_and_16bit_images(tmp_path):
    rgba = np.zeros((4, 4, 4), np.uint8)
    rgba[..., 0] = 255  # red, fully transparent -> white background
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    assert (inputs.load_image(str(tmp_path / "a.png")) == 255).all()
    Image.fromarray(np.full((4, 4), 4000, np.uint16)).save(tmp_path / "b.png")
    im = inputs.load_image(str(tmp_path / "b.png"))
    assert im.shape == (4, 4, 3) and im.max() == 255


def test_preprocessed_size_matches_official_rule():
    assert inputs.preprocessed_size(640, 480) == (518, 392)
    assert inputs.preprocessed_size(1920, 1080) == (518, 294)
    assert inputs.preprocessed_size(480, 640) == (518, 518)  # portrait: centre crop
    assert inputs.preprocessed_size(70, 56, target=56) == (56, 42)


def test_preprocessor_mixed_sizes_warns_once(capsys):
    pre = inputs.Preprocessor(target=56)
    a = pre(np.zeros((56, 70, 3), np.uint8), "a.png")
    assert tuple(a.shape) == (3, 42, 56) and str(a.dtype) == "torch.float32"
    b = pre(np.full((100, 100, 3), 255, np.uint8), "b.png")
    c = pre(np.zeros((30, 90, 3), np.uint8), "c.png")
    assert b.shape == a.shape == c.shape
    assert float(b.max()) == pytest.approx(1.0)
    err = capsys.readouterr().err
    assert err.count("different sizes") == 1 and "b.png is 100x100" in err
    # portrait frames are centre-cropped to a square
    p = inputs.Preprocessor(target=28)(np.zeros((80, 40, 3), np.uint8))
    assert tuple(p.shape) == (3, 28, 28)


def test_video_gif_and_undecodable(tmp_path):
    iio = pytest.importorskip("imageio.v3")
    frames = np.random.default_rng(0).integers(0, 255, (5, 32, 40, 3), dtype=np.uint8)
    iio.imwrite(tmp_path / "clip.gif", frames, loop=0)
    src = inputs.discover(str(tmp_path / "clip.gif"))
    assert src.kind == "video"
    got = list(inputs.iter_frames(src, stride=2))
    assert [f.index for f in got] == [0, 2, 4]
    assert got[0].image.shape == (32, 40, 3)
    (tmp_path / "broken.mp4").write_bytes(os.urandom(2048))
    with pytest.raises(errors.InputError, match="cannot decode video"):
        inputs.discover(str(tmp_path / "broken.mp4"))


def test_no_video_decoder_message(tmp_path, monkeypatch):
    monkeypatch.setattr(video, "video_backends", lambda: [])
    (tmp_path / "v.mp4").write_bytes(b"x")
    with pytest.raises(errors.InputError, match="no video decoder is installed"):
        inputs.discover(str(tmp_path / "v.mp4"))


def test_tum_writer_is_inverse_of_extrinsic(tmp_path):
    rng = np.random.default_rng(1)
    q = rng.normal(size=4)
    r = trajectory.quat_to_rotmat(q / np.linalg.norm(q))
    w2c = np.concatenate([r, rng.normal(size=(3, 1))], 1)
    c2w = writers.w2c_to_c2w(w2c)
    np.testing.assert_allclose(c2w[:3, :3] @ w2c[:, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(c2w[:3, :3] @ w2c[:, 3] + c2w[:3, 3], 0, atol=1e-12)
    w = writers.TumWriter(str(tmp_path / "p.txt"))
    w.write(0.5, c2w)
    w.write(1.5, np.eye(4))
    back = trajectory.read_tum(tmp_path / "p.txt")  # readable before close: flushed per frame
    w.close()
    np.testing.assert_allclose(back.poses[0], c2w, atol=1e-8)
    np.testing.assert_allclose(back.timestamps, [0.5, 1.5])


def test_ply_writer_valid_after_every_append(tmp_path):
    path = str(tmp_path / "p.ply")
    w = ply.PlyWriter(path)
    assert len(ply.read_ply(path)["points"]) == 0
    a = np.arange(12, dtype=np.float32).reshape(4, 3)
    w.append(a, np.full((4, 3), 7, np.uint8))
    got = ply.read_ply(path)
    np.testing.assert_array_equal(got["points"], a)
    w.append(-a[:2], np.zeros((2, 3), np.uint8))
    got = ply.read_ply(path)
    w.close()
    assert len(got["points"]) == 6 and got["colors"][0].tolist() == [7, 7, 7]
    np.testing.assert_array_equal(got["points"][4:], -a[:2])


def test_ply_read_ascii_and_normals(tmp_path):
    (tmp_path / "a.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
        "property float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 2 3\n"
    )
    assert ply.read_ply(str(tmp_path / "a.ply"))["points"].tolist() == [[0, 0, 0], [1, 2, 3]]
    p = np.random.default_rng(0).normal(size=(10, 3))
    ply.write_ply(str(tmp_path / "n.ply"), p, normals=p, colors=np.zeros((10, 3), np.uint8))
    got = ply.read_ply(str(tmp_path / "n.ply"))
    np.testing.assert_allclose(got["normals"], p, rtol=1e-6)
    (tmp_path / "bad.ply").write_bytes(b"not a ply")
    with pytest.raises(errors.InputError, match="not a PLY"):
        ply.read_ply(str(tmp_path / "bad.ply"))


def test_depth_roundtrip_and_colorize(tmp_path):
    d = np.random.default_rng(0).uniform(1, 5, size=(3, 6, 8)).astype(np.float32)
    for i in range(3):
        writers.save_depth(str(tmp_path), i, d[i])
    assert sorted(os.listdir(tmp_path))[:2] == ["000000.npy", "000000.png"]
    back = writers.load_depth_stack(str(tmp_path))
    np.testing.assert_array_equal(np.stack(back), d)
    png = np.asarray(Image.open(tmp_path / "000001.png"))
    assert png.shape == (6, 8, 3) and png.dtype == np.uint8
    np.save(tmp_path / "stack.npy", d)
    assert len(writers.load_depth_stack(str(tmp_path / "stack.npy"))) == 3
    with pytest.raises(errors.InputError):
        writers.load_depth_stack(str(tmp_path / "nope"))


def test_select_points_filters_and_subsamples():
    h, w = 10, 12
    pts = np.random.default_rng(0).normal(size=(h, w, 3))
    conf = np.arange(h * w, dtype=float).reshape(h, w)
    pts[0, 0] = np.nan
    img = np.zeros((h, w, 3), np.uint8)
    xyz, rgb = ply.select_points(pts, conf, img, max_points=1000, conf_percentile=50)
    assert len(xyz) == h * w // 2 and np.isfinite(xyz).all() and xyz.dtype == np.float32
    xyz, rgb = ply.select_points(pts, conf, img, max_points=7)
    assert len(xyz) == 7 and rgb.shape == (7, 3)


def test_csv_plot_and_json(tmp_path):
    w = writers.CsvWriter(str(tmp_path / "m.csv"), ["frame", "tokens"])
    w.write({"frame": 0, "tokens": 5})
    w.write({"frame": 1, "tokens": 6})
    assert writers.read_csv(str(tmp_path / "m.csv"))[1] == {"frame": "1", "tokens": "6"}
    w.close()
    pytest.importorskip("matplotlib")
    s = {"frame": [0, 1], "tokens": [5, 6], "kv_mib": [1.0, 2.0], "latency_ms": [3.0, 4.0]}
    plots.plot_memory({"a": s, "b": s}, str(tmp_path / "m.png"), "title")
    assert Image.open(tmp_path / "m.png").size[0] > 100
    writers.write_json_atomic(str(tmp_path / "r.json"), {"x": np.float32(1.5), "n": np.int64(3)})
    assert json.loads((tmp_path / "r.json").read_text()) == {"x": 1.5, "n": 3}
    assert not (tmp_path / "r.json.tmp").exists()
