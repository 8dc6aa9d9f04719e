"""``eval run`` against the reference harnesses: each task's model input, the 7-Scenes / NRGBD crop and GT grid,
required registered depth, and tables in the paper's layout with the memory each policy held."""

import os

import numpy as np
import pytest

from regvggt.app.errors import InputError
from regvggt.app.evaluation import open_dataset, run_evaluation
from regvggt.app.evaluation.preprocess import crop_rescale, dust3r_eval_sizes
from regvggt.app.evaluation.runner import _Frames
from test_evaluation import RH, RW, _depth_png, _rgb, _scene_depth, make_7scenes, make_tum

Image = pytest.importorskip("PIL.Image")


@pytest.fixture(scope="module")
def tiny(one_thread):
    import torch

    import regvggt
    from regvggt.model.config import StreamVGGTConfig

    torch.manual_seed(0)
    return regvggt.StreamVGGT.from_config(StreamVGGTConfig.tiny())


def _bonn(root, w, h, n=33):
    base = os.path.join(root, "rgbd_bonn_balloon2")
    for i in range(n):
        _rgb(os.path.join(base, "rgb", f"{i:04d}.png"), i, w, h)
        _depth_png(os.path.join(base, "depth", f"{i:04d}.png"), _scene_depth(i, w, h), 5000)
    return open_dataset("bonn", root, sequences=["balloon2"])


def test_bonn_input_is_dust3rs_eval_resize(tmp_path):
    # 640x480: long side to 518 (388.5 rounds to even), then down to multiples of 14 -> 1004 tokens, not 1041
    assert dust3r_eval_sizes(640, 480, 518, 14) == ((518, 388), (518, 378))
    seq = next(iter(_bonn(tmp_path / "bonn", RW, RH, n=31).sequences()))
    x = _Frames(seq, "depth", 518, 14).image(0)
    assert tuple(x.shape) == (3, 378, 518)
    with Image.open(seq.frames[0].image) as im:  # two LANCZOS resizes, as load_images_for_eval(crop=False)
        ref = np.asarray(im.convert("RGB").resize((518, 388), Image.Resampling.LANCZOS)
                         .resize((518, 378), Image.Resampling.LANCZOS), dtype=np.float32) / 255
    np.testing.assert_array_equal(x.permute(1, 2, 0).numpy(), ref)


def test_bonn_tokens_and_budget_follow_the_reference_size(tmp_path, tiny):
    # 70x63 at 56: VGGT's crop rule gives 56x56 (21 tokens), the reference 56x50 -> 56x42 (17 tokens)
    ds = _bonn(tmp_path / "bonn", 70, 63)
    (r,) = run_evaluation(tiny, ds, str(tmp_path / "out"), policies=["regvggt"], lengths=["all"], retention=0.2,
                          progress=False)
    from regvggt.memory import equal_budget

    assert r["status"] == "ok" and r["tokens_per_frame"] == 17
    assert r["budget_total"] == equal_budget(17, 3, 0.2, num_layers=4).total


def test_7scenes_crop_rescale_is_the_references():
    k = np.array([[525.0, 0, 320.0], [0, 525.0, 240.0], [0, 0, 1]])
    g = crop_rescale(640, 480, k, (518, 392))
    # uniform scale to 522x392 (no stretch), then 2 columns cropped each side
    assert g.box1 == (0, 0, 640, 480) and g.size == (522, 392) and g.box2 == (2, 0, 520, 392)
    s = 392 / 480 + 1e-8
    # pixel-corner convention: scale (c + 0.5), remove half the margin, back by 0.5, then the crop's offset
    cx, cy = 320.5 * s - (640 * s - 522) / 2 - 0.5 - 2, 240.5 * s - (480 * s - 392) / 2 - 0.5
    np.testing.assert_allclose(g.K, [[525 * s, 0, cx], [0, 525 * s, cy], [0, 0, 1]], atol=1e-9)
    assert abs(cx - 258.908) < 1e-3
    with pytest.raises(ValueError, match="principal point"):
        crop_rescale(640, 480, np.array([[525.0, 0, 100], [0, 525, 240], [0, 0, 1]]), (518, 392))


def test_7scenes_model_input_and_gt_on_the_reference_grid(tmp_path):
    seq = next(iter(open_dataset("7scenes", make_7scenes(tmp_path / "7s", n=4)).sequences()))
    src = _Frames(seq, "recon", 518, 14)
    x = src.image(1)
    with Image.open(seq.frames[1].image) as im:
        ref = np.asarray(im.convert("RGB").resize((522, 392), Image.Resampling.LANCZOS), dtype=np.float32)[:, 2:520]
    np.testing.assert_array_equal(x.permute(1, 2, 0).numpy(), ref / 255)
    pts, valid = seq.world_points(1, src.grid)
    assert pts.shape == (392, 518, 3)
    v, u = 300, 100  # GT by hand: OpenCV's nearest source pixel of (u + 2, v), back-projected with the new K
    d = seq.depth(1)[int(v * (480 / 392)), int((u + 2) * (640 / 522))]
    k, c2w = src.grid.K, seq.c2w(1)
    cam = np.array([(u - k[0, 2]) * d / k[0, 0], (v - k[1, 2]) * d / k[1, 1], d])
    np.testing.assert_allclose(pts[v, u], c2w[:3, :3] @ cam + c2w[:3, 3], atol=1e-9)
    assert valid[v, u] and not valid[0, 0]


def test_7scenes_without_registered_depth_is_an_error(tmp_path):
    root = make_7scenes(tmp_path / "7s", n=4)
    proj = os.path.join(root, "chess", "seq-01", "frame-000002.depth.proj.png")
    os.rename(proj, proj.replace(".depth.proj.png", ".depth.png"))
    with pytest.raises(InputError, match=r"frame-000002\.depth\.proj\.png"):
        list(open_dataset("7scenes", root, sequences=["chess/seq-01"]).sequences())


def test_tables_show_what_each_policy_held_in_the_papers_layout(tmp_path, tiny):
    out = tmp_path / "out"
    rows = run_evaluation(tiny, open_dataset("tum", make_tum(tmp_path / "tum", n=6)), str(out),
                          policies=["regvggt", "xstream"], lengths=[6], retention=0.2, progress=False)
    x = next(r for r in rows if r["policy"] == "xstream")
    ratio = x["kv_tokens_max"] / x["budget_total"]
    assert ratio > 1.2  # XStreamVGGT keeps the first and the current frame: more than RegVGGT's total
    md, tex = (out / "tables.md").read_text(), (out / "tables.tex").read_text()
    assert f"{x['kv_tokens_max']:,} ({ratio:.2f}×)" in md and "memory held" in md
    gib = x["kv_tokens_max"] * 64 * 2 * 4 / 2**30  # tiny model: embed_dim 64, float32
    assert "| 6 | RegVGGT |" in md and f"{x['kv_tokens_max']:,} / {gib:.2f} GiB / {ratio:.2f}×" in md
    assert "\\toprule" in tex and "\\multicolumn{4}{c}{TUM RGB-D dynamics}" in tex and "XStreamVGGT" in tex
    assert f"{ratio:.2f}$\\times$" in tex and "ATE $\\downarrow$" in tex
