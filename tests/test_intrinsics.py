"""regvggt.app.intrinsics: ``--intrinsics`` parsing, its scaling through the preprocessing, and unprojection,
each against a hand computation (and the scaling against the Preprocessor itself)."""

import re

import numpy as np
import pytest

from regvggt.app import intrinsics as K

pytest.importorskip("PIL.Image")


def test_parse_intrinsics(tmp_path):
    want = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    np.testing.assert_array_equal(K.parse_intrinsics("500,510,320,240"), want)
    (tmp_path / "four.txt").write_text("# fx fy cx cy\n500 510\n320, 240\n")
    np.testing.assert_array_equal(K.parse_intrinsics(str(tmp_path / "four.txt")), want)
    (tmp_path / "k.txt").write_text("500 0 320\n0 510 240\n0 0 1\n")
    np.testing.assert_array_equal(K.parse_intrinsics(str(tmp_path / "k.txt")), want)
    bad = {"500,510,320": "neither", "0,510,320,240": "focal lengths must be positive",
           "nope.txt": "neither 'fx,fy,cx,cy'"}
    for value, expect in bad.items():
        with pytest.raises(ValueError, match=re.escape(expect)):
            K.parse_intrinsics(value)
    (tmp_path / "skew.txt").write_text("500 2 320\n0 510 240\n0 0 1\n")
    (tmp_path / "row.txt").write_text("500 0 320\n0 510 240\n0 0 2\n")
    (tmp_path / "five.txt").write_text("1 2 3 4 5")
    (tmp_path / "word.txt").write_text("1 2 x 4")
    for name, expect in (("skew.txt", "skewed"), ("row.txt", "[0 0 1]"), ("five.txt", "got 5"),
                         ("word.txt", "not a number: 'x'")):
        with pytest.raises(ValueError, match=re.escape(expect)) as e:
            K.parse_intrinsics(str(tmp_path / name))
        assert name in str(e.value)


def test_scale_intrinsics_hand_computed():
    k = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    # 640x480 -> 518x392: sx = 518/640 = 0.809375, sy = 392/480; no crop
    got = K.scale_intrinsics(k, 640, 480)
    np.testing.assert_allclose(K.as_vector(got), [404.6875, 416.5, 258.9046875, 196.408333333 - 0.5], rtol=1e-9)
    # portrait 480x640 -> 518x686, then 84 rows cropped from the top: 518x518
    sx, sy, top, size = K.preprocess_transform(480, 640)
    assert (top, size) == (84, (518, 518)) and sy == pytest.approx(686 / 640)
    got = K.scale_intrinsics(k, 480, 640)
    np.testing.assert_allclose(K.as_vector(got), [500 * 518 / 480, 510 * 686 / 640, 320.5 * 518 / 480 - 0.5,
                                                  240.5 * 686 / 640 - 0.5 - 84], rtol=1e-9)


@pytest.mark.parametrize("size", [(160, 120), (96, 160)])
def test_scaling_matches_the_preprocessor(size):
    # A smooth blob at a known pixel lands where the scaled principal point says (its centroid, after the
    # Preprocessor's bicubic resize and crop).
    from regvggt.app.inputs import Preprocessor

    w, h = size
    c = np.array([0.6 * w, 0.45 * h])
    v, u = np.mgrid[0:h, 0:w]
    blob = np.exp(-((u - c[0]) ** 2 + (v - c[1]) ** 2) / (2 * (0.06 * w) ** 2))
    img = (np.repeat(blob[..., None], 3, -1) * 255).round().astype(np.uint8)
    out = Preprocessor(56, 14)(img)[0].numpy().astype(np.float64)
    *_, (W, H) = K.preprocess_transform(w, h, 56, 14)
    assert out.shape == (H, W)
    vv, uu = np.mgrid[0:H, 0:W]
    centroid = np.array([(out * uu).sum(), (out * vv).sum()]) / out.sum()
    kk = K.scale_intrinsics(np.array([[1.0, 0, c[0]], [0, 1.0, c[1]], [0, 0, 1]]), w, h, 56, 14)
    np.testing.assert_allclose(centroid, [kk[0, 2], kk[1, 2]], atol=0.05)


def test_unproject_depth_hand_computed():
    k = np.array([[2.0, 0, 1.5], [0, 4.0, 1.0], [0, 0, 1]])
    r = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # 90 degrees about z
    t = np.array([1.0, 2.0, 3.0])
    e = np.concatenate([r, t[:, None]], 1)
    depth = np.arange(1, 13, dtype=np.float64).reshape(3, 4)
    pts = K.unproject_depth(depth, k, e)
    assert pts.shape == (3, 4, 3) and pts.dtype == np.float32
    # pixel (u=3, v=0), depth 4: camera (1.5/2*4, -1/4*4, 4) = (3, -1, 4); minus t: (2, -3, 1); R^T: (-3, -2, 1)
    np.testing.assert_allclose(pts[0, 3], [-3, -2, 1], atol=1e-6)
    # pixel (u=0, v=2), depth 9: camera (-1.5/2*9, 1/4*9, 9) = (-6.75, 2.25, 9); minus t: (-7.75, 0.25, 6)
    np.testing.assert_allclose(pts[2, 0], [0.25, 7.75, 6], atol=1e-6)
    # every point projects back to its pixel at its depth
    cam = pts.reshape(-1, 3).astype(np.float64) @ r.T + t
    uvw = cam @ k.T
    vv, uu = np.mgrid[0:3, 0:4]
    np.testing.assert_allclose(uvw[:, :2] / uvw[:, 2:], np.stack([uu.ravel(), vv.ravel()], 1), atol=1e-5)
    np.testing.assert_allclose(cam[:, 2], depth.ravel(), atol=1e-5)
