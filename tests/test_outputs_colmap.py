"""The COLMAP export at the input frames' own resolution (``--colmap-resolution``) and with a shared camera
(``--colmap-camera``): cameras mapped exactly through the preprocessing's resize and crop, read back by pycolmap."""

import functools
import json
import os

import numpy as np
import pytest

from regvggt.app.export import ExportFrame
from regvggt.app.export.colmap import ColmapWriter, read_colmap_binary
from regvggt.app.inputs import Preprocessor
from regvggt.app.intrinsics import to_original, unproject_depth
from regvggt.app.metrics.trajectory import quat_to_rotmat

from helpers import run_cli, write_images

_images = functools.partial(write_images, prefix="f")

Image = pytest.importorskip("PIL.Image")

TARGET, PATCH = 56, 14


def _frame(k, original, pre, rng, points=60):
    """An ExportFrame of ``original`` through ``pre``: a random pose and K, every pixel's point unprojected from
    a random depth map (so each point lies exactly on the ray of the preprocessed pixel it came from)."""
    img = (pre(original).permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
    h, w = img.shape[:2]
    q = rng.normal(size=4)
    ext = np.concatenate([quat_to_rotmat(q / np.linalg.norm(q)), rng.normal(size=(3, 1))], 1)
    K = np.array([[40.0 + k, 0, w / 2 + 0.7], [0, 43.0 - k, h / 2 - 1.3], [0, 0, 1]])
    world = unproject_depth(rng.uniform(1, 4, (h, w)), K, ext)
    pix = np.sort(rng.choice(h * w, points, replace=False))
    return ExportFrame(k, f"f{k}.png", float(k), img, ext.astype(np.float32), K.astype(np.float32), world,
                       np.ones((h, w), np.float32), world.reshape(-1, 3)[pix], img.reshape(-1, 3)[pix], pix,
                       original=original, transform=pre.transform(original.shape[1], original.shape[0]))


def _frames(sizes, seed=0):
    """Frames of the given original (W, H) sizes, preprocessed as reconstruct does (the first size fixes the grid)."""
    rng = np.random.default_rng(seed)
    pre = Preprocessor(TARGET, PATCH)
    return [_frame(k, rng.integers(0, 255, (h, w, 3), dtype=np.uint8), pre, rng) for k, (w, h) in enumerate(sizes)]


def _write(root, frames, **kw):
    w = ColmapWriter(str(root), **kw)
    for f in frames:
        w.add(f)
    w.close()
    return str(root / "sparse" / "0")


def test_preprocessing_transform_matches_the_resampled_pixels():
    # A blob at a known place in a portrait frame (resized, then centre-cropped): its centroid in the preprocessed
    # frame, carried back by (sx, sy, top), lands where it was drawn. Checks the mapping against the real resize.
    w0, h0, x0, y0 = 100, 150, 61.3, 88.6  # continuous coordinates, pixel centres at +0.5
    v, u = np.mgrid[0:h0, 0:w0] + 0.5
    blob = np.exp(-((u - x0) ** 2 + (v - y0) ** 2) / (2 * 6.0 ** 2))
    original = np.repeat((blob * 255).round().astype(np.uint8)[..., None], 3, 2)
    pre = Preprocessor(TARGET, PATCH)
    small = pre(original)[0].numpy().astype(np.float64)
    sx, sy, top = pre.transform(w0, h0)
    assert top > 0 and small.shape == (56, 56)  # the crop is exercised
    vv, uu = np.mgrid[0:small.shape[0], 0:small.shape[1]] + 0.5
    cx, cy = (small * uu).sum() / small.sum(), (small * vv).sum() / small.sum()
    assert cx / sx == pytest.approx(x0, abs=0.15) and (cy + top) / sy == pytest.approx(y0, abs=0.15)
    # and to_original is that mapping for a camera (OpenCV pixels: centres at integers)
    k = to_original(np.array([[50.0, 0, cx - 0.5], [0, 50.0, cy - 0.5], [0, 0, 1]]), sx, sy, top)
    assert (k[0, 2] + 0.5, k[1, 2] + 0.5) == pytest.approx((x0, y0), abs=0.15)
    assert (k[0, 0], k[1, 1]) == pytest.approx((50 / sx, 50 / sy))


@pytest.mark.parametrize("sizes", [[(100, 150)] * 2, [(80, 60), (80, 60), (160, 120)]], ids=["crop", "mixed"])
def test_original_resolution_reprojects_onto_the_original_pixels(tmp_path, sizes):
    pycolmap = pytest.importorskip("pycolmap")
    frames = _frames(sizes)
    rec = pycolmap.Reconstruction(_write(tmp_path / "colmap", frames))
    pid = 1
    for f in frames:
        img = rec.images[f.index + 1]
        cam = rec.cameras[img.camera_id]
        h0, w0 = f.original.shape[:2]
        assert (cam.width, cam.height) == (w0, h0)
        sx, sy, top = f.transform
        for j, p in enumerate(f.pixels):
            col, row = p % f.size[0], p // f.size[0]
            xy = img.project_point(rec.points3D[pid].xyz)
            assert xy is not None
            # on the observation, and inside the footprint of its preprocessed pixel in the original image
            np.testing.assert_allclose(xy, img.points2D[j].xy, atol=1e-3)  # float32 points
            assert col / sx - 1e-3 <= xy[0] <= (col + 1) / sx + 1e-3
            assert (row + top) / sy - 1e-3 <= xy[1] <= (row + top + 1) / sy + 1e-3
            pid += 1
        with Image.open(tmp_path / "colmap" / "images" / img.name) as im:
            assert im.size == (w0, h0)
            assert np.abs(np.asarray(im, np.float64) - f.original).mean() < 8  # the original, not the model's


def test_model_resolution_keeps_the_preprocessed_frames(tmp_path):
    frames = _frames([(100, 150)] * 2)
    m = read_colmap_binary(_write(tmp_path / "colmap", frames, resolution="model"))
    for f in frames:
        cam = m["cameras"][f.index + 1]
        k = f.intrinsic.astype(np.float64)
        assert (cam["width"], cam["height"]) == f.size
        np.testing.assert_allclose(cam["params"], [k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5])


def test_shared_camera_is_the_median_per_image_size(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    frames = _frames([(80, 60)] * 3 + [(160, 120)])
    sparse = _write(tmp_path / "colmap", frames, camera="shared")
    rec = pycolmap.Reconstruction(sparse)
    assert rec.num_cameras() == 2 and rec.num_images() == 4
    assert {rec.images[i].camera_id for i in (1, 2, 3)} == {1} and rec.images[4].camera_id == 2
    per_frame = []
    for f in frames[:3]:
        sx, sy, top = f.transform
        k = to_original(f.intrinsic, sx, sy, top)
        per_frame.append([k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5])
    np.testing.assert_allclose(rec.cameras[1].params, np.median(per_frame, axis=0), rtol=1e-12)
    text = pycolmap.Reconstruction()
    text.read_text(sparse)
    np.testing.assert_allclose(text.cameras[1].params, rec.cameras[1].params, rtol=1e-12)


def test_reconstruct_colmap_defaults_to_the_original_frames(tmp_path, capsys, ckpt):
    pycolmap = pytest.importorskip("pycolmap")
    out = tmp_path / "out"
    code, _, err = run_cli(capsys, "reconstruct", _images(tmp_path / "imgs", 3), "--checkpoint", ckpt[0],
                           "--config", ckpt[1], "--out", out, "--device", "cpu", "--export", "colmap",
                           "--colmap-camera", "shared", "--points", "depth")
    assert code == 0, err
    rec = pycolmap.Reconstruction(str(out / "colmap" / "sparse" / "0"))
    assert rec.num_cameras() == 1 and (rec.cameras[1].width, rec.cameras[1].height) == (70, 56)
    for name in sorted(os.listdir(out / "colmap" / "images")):
        with Image.open(out / "colmap" / "images" / name) as im:
            assert im.size == (70, 56)
    run = json.loads((out / "run.json").read_text())
    assert run["settings"]["colmap_resolution"] == "original" and run["settings"]["colmap_camera"] == "shared"
    assert "regvggt view" in err and "colmap" in err.split("next:")[1]


def test_reconstruct_refuses_a_bad_colmap_choice(tmp_path, capsys, ckpt):
    code, _, err = run_cli(capsys, "reconstruct", _images(tmp_path / "imgs"), "--checkpoint", ckpt[0],
                           "--config", ckpt[1], "--out", tmp_path / "out", "--colmap-camera", "one")
    assert code == 2 and "--colmap-camera" in err and "'one'" in err
    assert not (tmp_path / "out").exists()


def test_a_failed_image_write_leaves_no_half_file(tmp_path, monkeypatch):
    from PIL import Image as PILImage

    frames = _frames([(80, 60)] * 2)
    real_save, calls = PILImage.Image.save, {"n": 0}

    def save(self, fp, *a, **kw):
        calls["n"] += 1
        if calls["n"] == 2:  # the second frame's image: half written, then the process dies
            fp.write(b"\xff\xd8\xff")
            raise RuntimeError("killed mid-write")
        return real_save(self, fp, *a, **kw)

    monkeypatch.setattr(PILImage.Image, "save", save)
    w = ColmapWriter(str(tmp_path / "colmap"))
    w.add(frames[0])
    with pytest.raises(RuntimeError, match="killed mid-write"):
        w.add(frames[1])
    w.close()
    assert os.listdir(tmp_path / "colmap" / "images") == ["000000.jpg"]
    assert len(read_colmap_binary(str(tmp_path / "colmap" / "sparse" / "0"))["images"]) == 1


def test_memory_png_is_written_whole(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    import matplotlib.figure

    from regvggt.app.plots import plot_memory

    series = {"regvggt": {"frame": [0, 1], "tokens": [1, 2], "kv_mib": [1, 1], "latency_ms": [3, 3]}}
    path = tmp_path / "memory.png"
    plot_memory(series, str(path), "t")
    before = path.read_bytes()

    def savefig(self, f, **kw):
        f.write(b"\x89PNG")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", savefig)
    with pytest.raises(OSError):
        plot_memory(series, str(path), "t")
    assert path.read_bytes() == before and os.listdir(tmp_path) == ["memory.png"]
