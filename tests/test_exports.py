"""Exports of ``reconstruct`` (regvggt.app.export): COLMAP binary + text, GLB, PLY, read back by independent readers."""

import json
import os
import struct

import numpy as np
import pytest

from regvggt.app.errors import InputError
from regvggt.app.export import EXPORT_FORMATS, ExportFrame, Exports, parse_exports
from regvggt.app.export.colmap import ColmapWriter, read_colmap_binary
from regvggt.app.export.glb import GlbWriter, frustum_segments, glb_accessor, read_glb
from regvggt.app.metrics.trajectory import quat_to_rotmat
from regvggt.app.ply import read_ply

from helpers import run_cli

Image = pytest.importorskip("PIL.Image")

W, H = 40, 30


def _rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return quat_to_rotmat(q / np.linalg.norm(q))


def synthetic_frames(n=3, seed=0, points=50, noise=0.01):
    """Frames with a random pose, a known pinhole K (OpenCV pixels: the top-left pixel's centre at (0, 0)) and
    world points unprojected from every pixel; the selected points are moved by ``noise`` so they have an error."""
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(n):
        r = _rotation(rng)
        t = rng.normal(size=3)
        K = np.array([[30.0 + k, 0, W / 2 + 0.3], [0, 31.0 + k, H / 2 - 0.2], [0, 0, 1]])
        v, u = np.mgrid[0:H, 0:W]
        z = rng.uniform(1.0, 3.0, (H, W))
        cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
        world = (cam - t) @ r  # world = R^T (cam - t)
        image = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        conf = rng.uniform(1, 5, (H, W)).astype(np.float32)
        pix = np.sort(rng.choice(H * W, points, replace=False))
        xyz = (world.reshape(-1, 3)[pix] + noise * rng.normal(size=(points, 3))).astype(np.float32)
        ext = np.concatenate([r, t[:, None]], 1)
        frames.append(ExportFrame(k, f"frame_{k}.png", 0.5 * k, image, ext.astype(np.float32), K.astype(np.float32),
                                  world.astype(np.float32), conf, xyz, image.reshape(-1, 3)[pix], pix))
    return frames


def _write_colmap(root, frames, close=True):
    w = ColmapWriter(str(root))
    for f in frames:
        w.add(f)
    if close:
        w.close()
    return w


def _expected_error(f, j):
    """Reprojection distance of point j of frame f from its pixel, computed here in OpenCV pixels."""
    p = f.xyz[j].astype(np.float64)
    cam = f.extrinsic[:, :3].astype(np.float64) @ p + f.extrinsic[:, 3]
    uv = (f.intrinsic.astype(np.float64) @ cam)[:2] / cam[2]
    return float(np.linalg.norm(uv - [f.pixels[j] % W, f.pixels[j] // W]))


# --------------------------------------------------------------------------- #
# COLMAP
# --------------------------------------------------------------------------- #

def test_colmap_binary_read_back_by_own_reader(tmp_path):
    frames = synthetic_frames()
    _write_colmap(tmp_path / "colmap", frames)
    m = read_colmap_binary(str(tmp_path / "colmap" / "sparse" / "0"))
    assert sorted(m["cameras"]) == sorted(m["images"]) == [1, 2, 3]
    assert len(m["points3D"]) == sum(len(f.xyz) for f in frames)
    pid = 1
    for f in frames:
        cam, img = m["cameras"][f.index + 1], m["images"][f.index + 1]
        assert (cam["model_id"], cam["width"], cam["height"]) == (1, W, H)
        k = f.intrinsic.astype(np.float64)
        np.testing.assert_array_equal(cam["params"], [k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5])
        assert img["camera_id"] == f.index + 1 and img["name"] == f"{f.index:06d}.jpg"
        qw, qx, qy, qz = img["qvec"]
        np.testing.assert_allclose(quat_to_rotmat([qx, qy, qz, qw]), f.extrinsic[:, :3], atol=1e-6)
        np.testing.assert_array_equal(img["tvec"], f.extrinsic[:, 3].astype(np.float64))
        np.testing.assert_array_equal(img["xy"][:, 0], f.pixels % W + 0.5)
        np.testing.assert_array_equal(img["xy"][:, 1], f.pixels // W + 0.5)
        for j in range(len(f.xyz)):
            p = m["points3D"][pid]
            assert int(img["point3D_ids"][j]) == pid and p["track"] == [(f.index + 1, j)]
            np.testing.assert_array_equal(p["xyz"], f.xyz[j].astype(np.float64))
            np.testing.assert_array_equal(p["rgb"], f.rgb[j])
            assert p["error"] == pytest.approx(_expected_error(f, j), abs=1e-6)
            pid += 1
        # the image file is the frame, at the camera's size
        with Image.open(tmp_path / "colmap" / "images" / img["name"]) as im:
            assert im.size == (W, H)
            assert np.abs(np.asarray(im, np.float64) - f.image).mean() < 8  # JPEG of noise, quality 95, 4:4:4


def test_colmap_read_by_pycolmap_binary_and_text(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    frames = synthetic_frames(seed=1)
    _write_colmap(tmp_path / "colmap", frames)
    sparse = str(tmp_path / "colmap" / "sparse" / "0")
    binary = pycolmap.Reconstruction(sparse)
    text = pycolmap.Reconstruction()
    text.read_text(sparse)
    for rec in (binary, text):
        assert (rec.num_cameras(), rec.num_images(), rec.num_points3D()) == (3, 3, sum(len(f.xyz) for f in frames))
        for f in frames:
            cam, img = rec.cameras[f.index + 1], rec.images[f.index + 1]
            assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (W, H)
            k = f.intrinsic.astype(np.float64)
            np.testing.assert_allclose(cam.params, [k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5], rtol=1e-12)
            pose = img.cam_from_world()
            np.testing.assert_allclose(pose.rotation.matrix(), f.extrinsic[:, :3], atol=1e-6)
            np.testing.assert_allclose(pose.translation, f.extrinsic[:, 3], atol=1e-6)
            assert img.name == f"{f.index:06d}.jpg" and img.num_points2D() == len(f.xyz)
            assert img.num_points3D == len(f.xyz)
            p2d = img.points2D[0]
            pt = rec.points3D[p2d.point3D_id]
            np.testing.assert_allclose(pt.xyz, f.xyz[0], rtol=1e-6)
            np.testing.assert_array_equal(pt.color, f.rgb[0])
            assert pt.track.length() == 1 and pt.error == pytest.approx(_expected_error(f, 0), abs=1e-6)
        # pycolmap's own projection agrees with the errors we wrote
        assert rec.compute_mean_reprojection_error() == pytest.approx(
            np.mean([_expected_error(f, j) for f in frames for j in range(len(f.xyz))]), rel=1e-6)


def test_colmap_pixel_conventions_agree(tmp_path):
    """A point unprojected from pixel (u, v) with OpenCV intrinsics lands on its COLMAP observation."""
    pycolmap = pytest.importorskip("pycolmap")
    frames = synthetic_frames(n=2, seed=7, noise=0.0)
    _write_colmap(tmp_path / "colmap", frames)
    rec = pycolmap.Reconstruction(str(tmp_path / "colmap" / "sparse" / "0"))
    for f in frames:
        img, cam = rec.images[f.index + 1], rec.cameras[f.index + 1]
        for j in (0, len(f.xyz) - 1):
            p2d = img.points2D[j]
            uv = cam.img_from_cam(img.cam_from_world() * rec.points3D[p2d.point3D_id].xyz)
            np.testing.assert_allclose(uv, p2d.xy, atol=1e-4)
            np.testing.assert_allclose(p2d.xy, [f.pixels[j] % W + 0.5, f.pixels[j] // W + 0.5])
    assert rec.compute_mean_reprojection_error() < 1e-4


def test_colmap_valid_after_every_frame_and_degenerate_camera(tmp_path, capsys):
    frames = synthetic_frames(seed=2)
    frames[1].intrinsic[0, 0] = np.inf  # a random-weight model predicts such cameras
    w = _write_colmap(tmp_path / "colmap", frames[:2], close=False)  # a run that stopped after 2 frames
    m = read_colmap_binary(str(tmp_path / "colmap" / "sparse" / "0"))
    assert len(m["images"]) == 2 and len(m["points3D"]) == 2 * 50
    fy = float(frames[1].intrinsic[1, 1])
    assert m["cameras"][2]["params"][0] == fy == m["cameras"][2]["params"][1]
    assert "focal lengths fx = inf" in capsys.readouterr().err
    pycolmap = pytest.importorskip("pycolmap")
    text = pycolmap.Reconstruction()
    text.read_text(str(tmp_path / "colmap" / "sparse" / "0"))
    assert text.num_images() == 2 and text.cameras[2].params[0] == pytest.approx(fy)
    w.close()


def test_read_colmap_binary_errors(tmp_path):
    _write_colmap(tmp_path / "c", synthetic_frames(n=1))
    sparse = tmp_path / "c" / "sparse" / "0"
    data = (sparse / "points3D.bin").read_bytes()
    (sparse / "points3D.bin").write_bytes(data[:-5])
    with pytest.raises(InputError, match="malformed COLMAP"):
        read_colmap_binary(str(sparse))
    os.remove(sparse / "cameras.bin")
    with pytest.raises(InputError, match="not found"):
        read_colmap_binary(str(sparse))


# --------------------------------------------------------------------------- #
# GLB
# --------------------------------------------------------------------------- #

def _write_glb(path, frames):
    w = GlbWriter(str(path))
    for f in frames:
        w.add(f)
    w.close()


def test_glb_own_parser_counts_bounds_and_values(tmp_path):
    frames = synthetic_frames(n=4, seed=3)
    _write_glb(tmp_path / "scene.glb", frames)
    assert sorted(os.listdir(tmp_path)) == ["scene.glb"]  # the temporary files are gone
    raw = (tmp_path / "scene.glb").read_bytes()
    magic, version, length = struct.unpack_from("<III", raw)
    assert (magic, version, length) == (0x46546C67, 2, len(raw))
    doc, binary = read_glb(str(tmp_path / "scene.glb"))
    assert doc["asset"]["version"] == "2.0"
    meshes = {m["name"]: m["primitives"][0] for m in doc["meshes"]}
    pts, cams = meshes["points"], meshes["cameras"]
    assert (pts["mode"], cams["mode"]) == (0, 1)
    xyz = glb_accessor(doc, binary, pts["attributes"]["POSITION"])
    rgba = glb_accessor(doc, binary, pts["attributes"]["COLOR_0"])
    want = np.concatenate([f.xyz for f in frames])
    np.testing.assert_array_equal(xyz, want)
    np.testing.assert_array_equal(rgba[:, :3], np.concatenate([f.rgb for f in frames]))
    assert (rgba[:, 3] == 255).all()
    acc = doc["accessors"][pts["attributes"]["POSITION"]]
    np.testing.assert_allclose(acc["min"], want.min(0), rtol=1e-6)
    np.testing.assert_allclose(acc["max"], want.max(0), rtol=1e-6)
    lines = glb_accessor(doc, binary, cams["attributes"]["POSITION"])
    assert len(lines) == 16 * len(frames)
    # each frustum starts at its camera centre -R^T t
    for k, f in enumerate(frames):
        centre = -f.extrinsic[:, :3].T.astype(np.float64) @ f.extrinsic[:, 3]
        np.testing.assert_allclose(lines[16 * k], centre, atol=1e-5)
    # every 4-byte alignment rule of glTF holds
    for bv in doc["bufferViews"]:
        assert bv["byteOffset"] % 4 == 0 and bv["byteLength"] % 4 == 0
    root = [n for n in doc["nodes"] if "children" in n]
    assert len(root) == 1 and root[0]["matrix"][5] == -1.0


def test_glb_read_by_trimesh(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    frames = synthetic_frames(n=2, seed=4)
    _write_glb(tmp_path / "scene.glb", frames)
    scene = trimesh.load(str(tmp_path / "scene.glb"))
    geoms = dict(scene.geometry)
    assert len(geoms["points"].vertices) == sum(len(f.xyz) for f in frames)
    np.testing.assert_allclose(geoms["points"].vertices, np.concatenate([f.xyz for f in frames]), rtol=1e-6)
    assert len(geoms["cameras"].vertices) > 0


def test_frustum_corners_project_to_image_corners():
    f = synthetic_frames(n=1, seed=5)[0]
    seg = frustum_segments(f.extrinsic, f.intrinsic, (W, H), depth=0.7)
    corners = seg[[1, 3, 5, 7]]  # the far ends of the four centre-to-corner segments
    cam = corners @ f.extrinsic[:, :3].T.astype(np.float64) + f.extrinsic[:, 3]
    np.testing.assert_allclose(cam[:, 2], 0.7, atol=1e-5)
    uv = (cam @ f.intrinsic.T.astype(np.float64))[:, :2] / cam[:, 2:]
    np.testing.assert_allclose(uv, [[0, 0], [W, 0], [W, H], [0, H]], atol=1e-4)


def test_glb_empty_and_bad_files(tmp_path):
    _write_glb(tmp_path / "empty.glb", [])
    doc, binary = read_glb(str(tmp_path / "empty.glb"))
    assert binary == b"" and "meshes" not in doc
    (tmp_path / "bad.glb").write_bytes(b"glTF" + b"\0" * 30)
    with pytest.raises(InputError, match="not a glTF 2.0"):
        read_glb(str(tmp_path / "bad.glb"))
    good = (tmp_path / "empty.glb").read_bytes()
    (tmp_path / "short.glb").write_bytes(good[:-4])
    with pytest.raises(InputError, match="header says"):
        read_glb(str(tmp_path / "short.glb"))


# --------------------------------------------------------------------------- #
# The format list and the CLI
# --------------------------------------------------------------------------- #

def test_parse_exports():
    assert parse_exports(None) == ("ply",)
    assert parse_exports("colmap, GLB,colmap") == ("colmap", "glb")
    assert set(EXPORT_FORMATS) == {"ply", "colmap", "glb", "predictions"}
    with pytest.raises(InputError, match="unknown format 'obj'"):
        parse_exports("ply,obj")
    with pytest.raises(InputError, match="unknown format ''"):
        parse_exports("")


def test_exports_holder_writes_each_format(tmp_path):
    frames = synthetic_frames(n=2, seed=6)
    ex = Exports(str(tmp_path), ("glb", "ply"), view_data=False)
    for f in frames:
        ex.add(f)
    ex.close()
    assert sorted(os.listdir(tmp_path)) == ["points.ply", "scene.glb"]
    assert ex.points_count == 100 == len(read_ply(str(tmp_path / "points.ply"))["points"])




def _images(folder, n=3):
    os.makedirs(folder)
    rng = np.random.default_rng(0)
    for i in range(n):
        Image.fromarray(rng.integers(0, 255, (56, 70, 3), dtype=np.uint8)).save(folder / f"f{i}.png")
    return str(folder)


def _reconstruct(capsys, ckpt, inp, out, *extra):
    code, _, err = run_cli(capsys, "reconstruct", inp, "--checkpoint", ckpt[0], "--config", ckpt[1], "--out", out,
                           "--device", "cpu", *extra)
    return code, err


def test_reconstruct_export_all(tmp_path, capsys, ckpt):
    out = tmp_path / "out"
    code, err = _reconstruct(capsys, ckpt, _images(tmp_path / "imgs"), out, "--export", "colmap,glb,ply")
    assert code == 0, err
    n_ply = len(read_ply(str(out / "points.ply"))["points"])
    sparse = str(out / "colmap" / "sparse" / "0")
    m = read_colmap_binary(sparse)
    assert len(m["images"]) == 3 and len(m["points3D"]) == n_ply > 0
    assert sorted(os.listdir(out / "colmap" / "images")) == ["000000.jpg", "000001.jpg", "000002.jpg"]
    doc, binary = read_glb(str(out / "scene.glb"))
    assert doc["accessors"][0]["count"] == n_ply
    assert sorted(os.listdir(out / "view")) == ["000000.npz", "000001.npz", "000002.npz"]
    run = json.loads((out / "run.json").read_text())
    assert run["settings"]["export"] == ["colmap", "glb", "ply"]
    assert {"colmap", "glb", "ply", "view"} <= set(run["outputs"])
    # the COLMAP cameras are the run's cameras, carried to the input frames' size (70x56 -> 56x42: sx 0.8, sy 0.75)
    ext = np.array([[float(v) for v in line.split()] for line in (out / "intrinsics.txt").read_text().splitlines()
                    if not line.startswith("#")])
    assert list(ext[:, 2:4].astype(int)[0]) == [56, 42]
    assert [(m["cameras"][i + 1]["width"], m["cameras"][i + 1]["height"]) for i in range(3)] == [(70, 56)] * 3
    params = np.array([m["cameras"][i + 1]["params"] for i in range(3)])
    want = (ext[:, 4:] + [0, 0, 0.5, 0.5]) / [0.8, 0.75, 0.8, 0.75]
    ok = np.isfinite(want)  # a tiny random model's fx may be inf (replaced in the model, see valid_camera)
    assert ok[:, 1:].all()
    np.testing.assert_allclose(params[ok], want[ok], rtol=1e-5)
    pycolmap = pytest.importorskip("pycolmap")
    assert pycolmap.Reconstruction(sparse).num_points3D() == n_ply
    # --overwrite removes the previous run's exports
    code, err = _reconstruct(capsys, ckpt, str(tmp_path / "imgs"), out, "--overwrite", "--max-frames", "1")
    assert code == 0, err
    assert not (out / "colmap").exists() and not (out / "scene.glb").exists()
    assert sorted(os.listdir(out / "view")) == ["000000.npz"]


def test_reconstruct_export_colmap_only_and_unknown(tmp_path, capsys, ckpt):
    inp = _images(tmp_path / "imgs", n=2)
    out = tmp_path / "out"
    code, err = _reconstruct(capsys, ckpt, inp, out, "--export", "colmap")
    assert code == 0, err
    assert (out / "colmap" / "sparse" / "0" / "points3D.bin").exists() and not (out / "points.ply").exists()
    code, err = _reconstruct(capsys, ckpt, inp, tmp_path / "out2", "--export", "ply,nerf")
    assert code == 2 and "regvggt: error: --export: unknown format 'nerf'" in err
    assert not (tmp_path / "out2").exists()  # nothing written
