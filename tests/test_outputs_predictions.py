"""``--export predictions`` (VGGT-named per-frame .npy arrays), ``--points depth|pointmap``, the background masks,
``--checkpoint random``'s visible regulation, and the closing hints of ``reconstruct``."""

import functools
import json

import numpy as np
import pytest

from regvggt.app.export.predictions import ARRAYS, GrowingNpy, load_predictions
from regvggt.app.intrinsics import unproject_depth
from regvggt.app.ply import background_mask, read_ply

from helpers import reconstruct as _reconstruct
from helpers import run_cli, write_images

_images = functools.partial(write_images, n=3, prefix="f", low=30, high=220)

Image = pytest.importorskip("PIL.Image")


def test_growing_npy_is_valid_after_every_frame(tmp_path):
    path = str(tmp_path / "a.npy")
    f = GrowingNpy(path, np.float32, (2, 3))
    assert np.load(path).shape == (0, 2, 3)
    frames = [np.full((2, 3), k, np.float32) for k in range(12)]  # past 10: the count's digits grow
    for k, a in enumerate(frames):
        f.append(a)
        np.testing.assert_array_equal(np.load(path, mmap_mode="r"), np.stack(frames[:k + 1]))
    with pytest.raises(ValueError, match=r"shape \(3, 2\)"):
        f.append(np.zeros((3, 2)))
    f.close()


def test_predictions_export(tmp_path, capsys, ckpt):
    out = tmp_path / "out"
    code, _, err = _reconstruct(capsys, ckpt, _images(tmp_path / "imgs"), out, "--export", "ply,predictions")
    assert code == 0, err
    p = load_predictions(str(out))
    assert set(p) == set(ARRAYS)
    assert isinstance(p["depth"], np.memmap)
    n, h, w = p["depth"].shape
    assert n == 3 and (w, h) == (56, 42)
    assert p["extrinsic"].shape == (3, 3, 4) and p["intrinsic"].shape == (3, 3, 3)
    assert p["world_points"].shape == (3, h, w, 3)
    assert p["world_points_conf"].shape == p["depth_conf"].shape == (3, h, w)
    # the same frames as the other files
    for k in range(3):
        np.testing.assert_array_equal(p["depth"][k], np.load(out / "depth" / f"{k:06d}.npy"))
    rows = np.loadtxt(out / "intrinsics.txt", comments="#", ndmin=2)
    k = p["intrinsic"][:, [0, 1, 0, 1], [0, 1, 2, 2]]
    np.testing.assert_allclose(np.where(np.isfinite(k), k, np.nan), rows[:, 4:], rtol=1e-5)  # intrinsics.txt: nan
    np.testing.assert_array_equal(p["timestamp"], rows[:, 1])
    assert "predictions" in err.split("next:")[1]
    # listed in run.json, so --overwrite removes them
    run = json.loads((out / "run.json").read_text())
    assert "predictions/depth.npy" in run["written"]["files"]
    code, _, err = _reconstruct(capsys, ckpt, str(tmp_path / "imgs"), out, "--overwrite")
    assert code == 0, err
    assert not (out / "predictions").exists()


def test_points_depth_are_the_unprojected_depth(tmp_path, capsys, ckpt):
    out = tmp_path / "out"
    code, _, err = _reconstruct(capsys, ckpt, _images(tmp_path / "imgs", n=1), out, "--points", "depth",
                                "--export", "ply,predictions", "--conf-percentile", "0")
    assert code == 0, err
    p = load_predictions(str(out), mmap=False)
    want = unproject_depth(p["depth"][0], p["intrinsic"][0], p["extrinsic"][0]).reshape(-1, 3)
    got = read_ply(str(out / "points.ply"))["points"]
    assert len(got) > 0
    # every written point is one pixel's unprojected depth; the point head's differ
    d = np.abs(got[:, None, :] - want[None, :, :]).max(-1).min(1)
    assert d.max() < 1e-4
    head = p["world_points"][0].reshape(-1, 3)
    assert np.abs(got[:, None, :] - head[None, :, :]).max(-1).min(1).max() > 1e-3
    assert json.loads((out / "run.json").read_text())["settings"]["points"] == "depth"


def test_points_pointmap_with_intrinsics_is_refused(tmp_path, capsys, ckpt):
    code, _, err = _reconstruct(capsys, ckpt, _images(tmp_path / "imgs", n=1), tmp_path / "out",
                                "--points", "pointmap", "--intrinsics", "50,50,35,28")
    assert code == 2 and "--points pointmap" in err and "--intrinsics" in err
    assert not (tmp_path / "out").exists()


def test_background_mask():
    img = np.array([[[0, 0, 0], [5, 5, 5], [6, 6, 4], [250, 250, 250], [250, 250, 100], [120, 120, 120]]], np.uint8)
    assert background_mask(img) is None
    assert background_mask(img, black=True).tolist() == [[False, False, True, True, True, True]]
    assert background_mask(img, white=True).tolist() == [[True, True, True, False, True, True]]
    assert background_mask(img, black=True, white=True).tolist() == [[False, False, True, False, True, True]]


def test_mask_black_bg_removes_background_from_every_export(tmp_path, capsys, ckpt):
    def paint(a):
        a[:, :35] = 0  # the left half black

    inp = _images(tmp_path / "imgs", n=2, paint=paint)
    counts = {}
    for flag in ("", "--mask-black-bg"):
        out = tmp_path / f"out{flag}"
        code, _, err = _reconstruct(capsys, ckpt, inp, out, "--export", "ply,colmap", "--conf-percentile", "0",
                                    *([flag] if flag else []))
        assert code == 0, err
        ply = read_ply(str(out / "points.ply"))
        black = (ply["colors"].astype(int).sum(1) < 16).sum()
        from regvggt.app.export.colmap import read_colmap_binary

        m = read_colmap_binary(str(out / "colmap" / "sparse" / "0"))
        view = np.load(out / "view" / "000000.npz")
        counts[flag] = (len(ply["points"]), black, len(m["points3D"]), (view["rgb"].astype(int).sum(1) < 16).sum())
    n, black, n_colmap, view_black = counts[""]
    assert black > 0 and view_black > 0 and n_colmap == n
    n, black, n_colmap, view_black = counts["--mask-black-bg"]
    assert black == 0 and view_black == 0 and n_colmap == n > 0


def test_checkpoint_random_keeps_tokens_of_every_frame(tmp_path, capsys):
    out = tmp_path / "out"
    code, _, err = run_cli(capsys, "reconstruct", _images(tmp_path / "imgs", n=3), "--checkpoint", "random",
                           "--out", out, "--device", "cpu")
    assert code == 0, err
    assert "floor(retention x N)" not in err and "252-wide" in err
    tokens = [int(r.split(",")[5]) for r in (out / "memory.csv").read_text().splitlines()[1:]]
    assert tokens[0] < tokens[1] < tokens[2]  # each frame adds its retained tokens: the regulation is visible
    assert tokens[1] - tokens[0] < 257  # far fewer than a full cache's whole frame
