"""The evaluation: dataset readers on small replicas of each layout, the protocol's alignments, the runner.

The replicas are ``regvggt.app.evaluation.replica``'s; its names are re-exported here for the other tests.
"""

import json
import os

import numpy as np
import pytest
import torch

import regvggt
from regvggt.app.cli.main import main
from regvggt.app.errors import InputError
from regvggt.app.evaluation import open_dataset, parse_policy, run_evaluation, summarize
from regvggt.app.evaluation.replica import (  # noqa: F401 (test_eval_reference imports some from here)
    RH, RW, H, W, make_7scenes, make_bonn, make_nrgbd, make_scannet, make_tum)
from regvggt.app.evaluation.replica import poses as _poses
from regvggt.app.evaluation.replica import scene_depth as _scene_depth
from regvggt.app.evaluation.replica import write_depth_png as _depth_png  # noqa: F401
from regvggt.app.evaluation.replica import write_rgb as _rgb  # noqa: F401
from regvggt.app.metrics import depth as D
from regvggt.app.metrics import points as P
from regvggt.app.metrics.trajectory import quat_to_rotmat
from regvggt.model.config import StreamVGGTConfig

Image = pytest.importorskip("PIL.Image")


# --------------------------------------------------------------------------- #
# Readers
# --------------------------------------------------------------------------- #

def test_tum_reader_associates_by_timestamp(tmp_path):
    ds = open_dataset("tum", make_tum(tmp_path / "tum", n=6))
    assert ds.task == "pose" and ds.stride == 1 and ds.lengths[0] == 50 and ds.lengths[-1] == 1000
    (seq,) = ds.sequences()
    assert len(seq) == 6 and seq.frames[0].image.endswith("rgb/100.000000.png")
    np.testing.assert_allclose(seq.c2w(2), _poses(8)[2], atol=1e-8)  # the 99.5 row matched nothing


def test_scannet_reader_stride_and_numeric_order(tmp_path):
    ds = open_dataset("scannet", make_scannet(tmp_path / "sn", n=14))
    assert ds.stride == 3
    (seq,) = ds.sequences()
    # 14 // 3 frames, as the reference's preparation (frame 12 starts a short last stride: left out)
    assert [os.path.basename(f.image) for f in seq.frames] == ["0.jpg", "3.jpg", "6.jpg", "9.jpg"]
    np.testing.assert_allclose(seq.c2w(3), _poses(14)[9])


def test_7scenes_reader_test_split_and_gt_points(tmp_path):
    ds = open_dataset("7scenes", make_7scenes(tmp_path / "7s", n=8))
    assert ds.sequence_names == ["chess/seq-01", "fire/seq-01"] and ds.stride == 2
    seq = next(iter(ds.sequences()))
    assert len(seq) == 4 and seq.frames[1].image.endswith("frame-000002.color.png")
    pts, valid = seq.world_points(1)
    d, c2w, k = _scene_depth(2, RW, RH), _poses(8, 1)[2], seq.intrinsics
    v, u = 400, 170  # by hand: back-project pixel (u, v) with the depth, then camera -> world
    cam = np.array([(u - k[0, 2]) * d[v, u] / k[0, 0], (v - k[1, 2]) * d[v, u] / k[1, 1], d[v, u]])
    np.testing.assert_allclose(pts[v, u], c2w[:3, :3] @ cam + c2w[:3, 3], atol=2e-3)  # mm depth rounding
    assert not valid[0, 0] and valid[v, u]


def test_nrgbd_reader_opengl_poses_and_nan(tmp_path):
    ds = open_dataset("nrgbd", make_nrgbd(tmp_path / "nr", n=8, nan_at=2))
    (seq,) = ds.sequences()
    assert len(seq) == 4  # stride 2
    np.testing.assert_allclose(seq.c2w(2), _poses(8)[4], atol=1e-8)  # OpenGL -> OpenCV undone
    # frame 2 had a nan pose: the reference's identity (OpenGL, so flipped), its points kept
    np.testing.assert_array_equal(seq.c2w(1), np.diag([1.0, -1.0, -1.0, 1.0]))
    assert seq.world_points(1)[1].sum() == RH * RW - 25


def test_bonn_reader_drops_first_30(tmp_path):
    ds = open_dataset("bonn", make_bonn(tmp_path / "bonn", n=34))
    assert ds.sequence_names == ["balloon2", "crowd2", "crowd3", "person_tracking2", "synchronous"]
    seq = next(iter(ds.sequences()))
    assert len(seq) == 4 and seq.depth_scale == 5000.0
    np.testing.assert_allclose(seq.depth(0), _scene_depth(30) * (_scene_depth(30) > 0), atol=1e-4)


def test_incomplete_datasets_name_the_missing_file(tmp_path):
    root = make_bonn(tmp_path / "bonn", seqs=("balloon2",), n=3)
    with pytest.raises(InputError, match="rgbd_bonn_crowd2"):
        open_dataset("bonn", root)
    assert open_dataset("bonn", root, sequences=["balloon2"]).sequence_names == ["balloon2"]
    root = make_tum(tmp_path / "tum", n=3)
    os.remove(os.path.join(root, "rgbd_dataset_freiburg3_walking_xyz", "groundtruth.txt"))
    with pytest.raises(InputError, match="groundtruth.txt"):
        list(open_dataset("tum", root).sequences())
    with pytest.raises(InputError, match="root not found"):
        open_dataset("scannet", tmp_path / "nowhere")
    with pytest.raises(InputError, match="no sequence"):
        open_dataset("nrgbd", tmp_path)


# --------------------------------------------------------------------------- #
# The protocol's alignments
# --------------------------------------------------------------------------- #

def test_lower_median_is_torchs():
    x = np.random.default_rng(0).standard_normal((10, 3))
    np.testing.assert_array_equal(P._lower_median(x, axis=0), torch.from_numpy(x).median(dim=0).values.numpy())


def _frames_of_points(seed=0, f=3):
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:42, 0:56].astype(np.float64)
    pts = [np.stack(((u - 28) / 40 * d, (v - 21) / 40 * d, d), -1) for d in (_scene_depth(i)[:42, :56] for i in range(f))]
    pts = np.stack(pts) + 1e-3 * rng.standard_normal((f, 42, 56, 3))
    return pts, np.ones(pts.shape[:-1], bool)


def test_scale_shift_align_undoes_scale_and_depth_shift():
    gt, valid = _frames_of_points()
    pred = gt * 0.37
    pred[..., 2] += 4.0
    a, g, info = P.scale_shift_align(pred, gt, valid)
    np.testing.assert_allclose(a, g, atol=1e-9)
    assert info["scale"] == pytest.approx(1 / 0.37)


def test_icp_recovers_a_small_rigid_motion():
    cloud = np.random.default_rng(1).uniform(-1, 1, (3000, 3))  # a volume: nothing for ICP to slide along
    r = quat_to_rotmat([0.004, -0.006, 0.002, 1.0])
    moved = cloud @ r.T + [0.01, -0.005, 0.008]
    res = P.icp(moved, cloud, threshold=0.2)
    back = moved @ res["transformation"][:3, :3].T + res["transformation"][:3, 3]
    assert res["fitness"] == 1.0 and np.abs(back - cloud).max() < 1e-4


def test_reconstruction_metrics_of_a_similar_copy():
    gt, valid = _frames_of_points()
    pred = gt * 2.5
    pred[..., 2] += 1.0  # scale and depth shift: what the protocol's alignment removes
    valid[0, :3] = False
    pred[0, :3] = np.nan  # invalid GT pixels are dropped, whatever the prediction there
    m = P.reconstruction_metrics(pred, gt, valid, crop=224, icp_threshold=0.1)
    assert m["acc"] < 1e-9 and m["comp"] < 1e-9 and m["nc"] == pytest.approx(1.0) and m["icp_fitness"] == 1.0
    assert m["n_pred"] == m["n_gt"] == valid.sum()
    # a 224 window of a 42x56 frame is the whole frame; a smaller one keeps its centre only
    assert P.center_crop_mask(42, 56, 10).sum() == 100 and P.center_crop_mask(42, 56, 10)[21, 28]


def test_eval_points_align_flag(tmp_path, capsys):
    from regvggt.app.ply import write_ply

    cloud = np.random.default_rng(2).uniform(-1, 1, (2000, 3))
    write_ply(str(tmp_path / "gt.ply"), cloud)
    r = quat_to_rotmat([0.0, 0.0, 0.005, 1.0])
    write_ply(str(tmp_path / "pred.ply"), cloud @ r.T + [0.01, 0.0, 0.0])
    args = ["eval", "points", str(tmp_path / "pred.ply"), str(tmp_path / "gt.ply"), "--json"]
    assert main(args) == 0
    before = json.loads(capsys.readouterr().out)
    assert main(args + ["--align", "icp"]) == 0
    after = json.loads(capsys.readouterr().out)
    assert after["acc"] < 1e-4 < before["acc"] and after["align"] == "icp"


def test_l1_depth_alignments():
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 5, 1000)
    assert D.l1_scale(gt / 3, gt) == pytest.approx(3.0)
    s, t = D.l1_scale_shift(gt / 3, gt)
    assert s == pytest.approx(3.0, rel=1e-4) and t == pytest.approx(0.0, abs=1e-3)  # Adam jitters by ~lr at the optimum
    # IRLS converges to the L1 scale: the weighted median of gt/pred with weights pred
    pred = gt * rng.uniform(0.8, 1.2, gt.size) / 2
    ratio, w = gt / pred, pred
    order = np.argsort(ratio)
    cum = np.cumsum(w[order])
    wmed = ratio[order][np.searchsorted(cum, cum[-1] / 2)]
    assert D.l1_scale(pred, gt, iterations=200) == pytest.approx(wmed, rel=1e-7)
    start = np.mean(gt) / np.mean(pred)  # the protocol's 10 steps are on their way there from the mean ratio
    assert abs(D.l1_scale(pred, gt) - wmed) < 0.5 * abs(start - wmed)
    # scale & shift: never worse in L1 than its median-scale start
    s0 = np.median(gt) / np.median(pred)
    s, t = D.l1_scale_shift(pred, gt)
    assert np.abs(s * pred + t - gt).sum() <= np.abs(s0 * pred - gt).sum()


def test_video_depth_metrics_resizes_and_masks():
    gt = np.stack([_scene_depth(i) for i in range(3)])
    gt[:, -3:, -3:] = 80.0  # beyond 70 m: ignored
    pred = np.stack([np.asarray(Image.fromarray((g / 4).astype(np.float32)).resize((56, 42), Image.BICUBIC))
                     for g in gt])
    r = D.video_depth_metrics(pred, gt, alignments=("scale", "scale&shift", "metric"))
    assert r["pixels"] == 3 * (H * W - 25 - 9) and r["frames"] == 3
    assert r["scale"]["abs_rel"] < 0.02 and r["scale"]["scale"] == pytest.approx(4.0, rel=0.02)
    assert r["metric"]["delta_1.25"] < 0.01  # unaligned: a quarter of the depth (bar resize blur at the masks)
    exact = D.video_depth_metrics(gt / 4, gt)
    assert exact["scale"]["abs_rel"] < 1e-12 and exact["scale"]["delta_1.25"] == 1.0


# --------------------------------------------------------------------------- #
# The runner
# --------------------------------------------------------------------------- #

@pytest.fixture(scope="module")
def tiny(one_thread):
    torch.manual_seed(0)
    return regvggt.StreamVGGT.from_config(StreamVGGTConfig.tiny())


def test_policy_specs():
    s = parse_policy("regvggt:anchor=off,layers=0-1+3,stride=3,heads=shared")
    assert s.name == "regvggt" and s.label == "regvggt:anchor=off,layers=0-1+3,stride=3,heads=shared"
    assert s.kwargs == dict(anchor=False, regulated_layers=[0, 1, 3], query_stride=3, head_specific=False)
    for bad in ("streamvggt", "regvggt:anchor", "regvggt:window=3", "xstream:pool=many"):
        with pytest.raises(ValueError):
            parse_policy(bad)


def test_run_pose_resumable_and_tables(tmp_path, tiny, monkeypatch):
    from regvggt.model.streamvggt import StreamSession

    ds = open_dataset("tum", make_tum(tmp_path / "tum", n=8))
    out = tmp_path / "out"
    steps = []
    real_step = StreamSession.step
    monkeypatch.setattr(StreamSession, "step", lambda self, *a, **k: steps.append(1) or real_step(self, *a, **k))
    policies = ["regvggt", "xstream", "infinite", "evict3r", "full", "regvggt:stride=3"]
    rows = run_evaluation(tiny, ds, str(out), policies=policies, lengths=[5, 8], retention=0.6, progress=False)
    # regvggt, its stride variant and full stream once (8 frames) for both lengths; the baselines once per length
    assert len(steps) == 3 * 8 + 3 * (5 + 8)
    assert {(r["policy"], r["length"]) for r in rows} == {(p, n) for p in policies for n in (5, 8)}
    assert all(r["status"] == "ok" and r["pairs"] == r["frames"] for r in rows)
    for r in rows:
        b = regvggt.memory.equal_budget(17, r["frames"], 0.6, num_layers=4)
        assert r["budget_total"] == b.total
        if r["policy"] in ("regvggt", "regvggt:stride=3"):
            assert r["kv_tokens"] == b.total  # RegVGGT fills exactly the total every other policy gets
        elif r["policy"] in ("xstream", "infinite"):
            assert r["kv_tokens_max"] <= max(b.total, 2 * 17 * 4)  # XStreamVGGT keeps 2N rows per layer at least
        assert np.isfinite([r["ate"], r["rpe_trans"], r["rpe_rot"]]).all()
    for name in ("results.jsonl", "results.csv", "summary.csv", "tables.md", "tum_s1.png"):
        assert (out / name).is_file(), name
    md = (out / "tables.md").read_text()
    assert "## tum (stride 1): ATE" in md and "| infinite |" in md
    # a second run finds every result and streams nothing
    steps.clear()
    again = run_evaluation(tiny, ds, str(out), policies=policies, lengths=[5, 8], retention=0.6, progress=False)
    assert not steps and len(again) == len(rows)
    # the summary averages over sequences
    s = summarize(rows)
    assert len(s) == 12 and all(x["ok"] == 1 for x in s)


def test_run_recon_and_depth(tmp_path, tiny):
    ds = open_dataset("7scenes", make_7scenes(tmp_path / "7s", n=8), sequences=["chess/seq-01"])
    rows = run_evaluation(tiny, ds, str(tmp_path / "o1"), policies=["regvggt"], lengths=[3], retention=0.2,
                           progress=False)
    (r,) = rows
    assert r["status"] == "ok" and r["frames"] == 3 and 0 <= r["icp_fitness"] <= 1  # random weights: far off
    assert {"acc", "acc_med", "comp", "comp_med", "nc", "nc_med"} <= set(r)
    ds = open_dataset("nrgbd", make_nrgbd(tmp_path / "nr", n=8))
    (r,) = run_evaluation(tiny, ds, str(tmp_path / "o2"), policies=["full"], lengths=["all"], progress=False)
    assert r["status"] == "ok" and r["frames"] == 4 and r["length"] == "all"
    ds = open_dataset("bonn", make_bonn(tmp_path / "bonn", seqs=("balloon2",), n=33), sequences=["balloon2"])
    (r,) = run_evaluation(tiny, ds, str(tmp_path / "o3"), policies=["regvggt"], lengths=["all"], retention=0.2,
                           progress=False)
    assert r["status"] == "ok" and r["frames"] == 3 and r["pixels"] == 3 * (H * W - 25)
    assert 0 <= r["delta_1.25"] <= 1 and r["abs_rel_ss"] >= 0


def test_cli_eval_run(tmp_path, capsys, monkeypatch):
    root = make_scannet(tmp_path / "sn", n=12)
    out = tmp_path / "out"
    args = ["eval", "run", "scannet", str(root), "--checkpoint", "random", "--out", str(out), "--lengths", "4",
            "--policies", "regvggt,full", "--device", "cpu", "--retention", "0.2"]
    assert main(args) == 0, capsys.readouterr().err
    rows = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert sorted(r["policy"] for r in rows) == ["full", "regvggt"] and rows[0]["stride"] == 3
    os.remove(root / "scene0707_00" / "pose" / "9.txt")
    code = main(args[:-6] + ["--out", str(tmp_path / "out2"), "--lengths", "4", "--policies", "regvggt",
                             "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 2 and "regvggt: error:" in err and "pose/9.txt" in err and "Traceback" not in err
    code = main(["eval", "run", "scannet", str(root), "--checkpoint", "random", "--out", str(out),
                 "--policies", "regvggt:wings=2", "--device", "cpu"])
    assert code == 2 and "unknown setting" in capsys.readouterr().err
