"""The ``regvggt`` command, in-process, on a tiny model and a checkpoint the tests write themselves."""

import functools
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import regvggt
from regvggt.memory.budget import equal_budget
from regvggt.app import inputs, writers
from regvggt.app.cli import bench
from regvggt.app.cli.outputs import MEMORY_COLUMNS
from regvggt.app.metrics import trajectory
from regvggt.app.ply import read_ply, write_ply
from regvggt.model import StreamVGGTConfig

from helpers import read_run_json as _run_json
from helpers import reconstruct as _reconstruct
from helpers import run_cli as _run
from helpers import write_images

_images = functools.partial(write_images, n=3)

Image = pytest.importorskip("PIL.Image")

TINY = StreamVGGTConfig.tiny().to_dict()  # width 64, 4 global layers, 56-pixel frames
N_TINY = 1 + 4 + (42 // 14) * (56 // 14)  # 70x56 frames -> 56x42 -> 3x4 patches + 5 special tokens = 17


# --------------------------------------------------------------------------- #
# reconstruct: every output file
# --------------------------------------------------------------------------- #

def test_reconstruct_writes_every_output(tmp_path, capsys, ckpt):
    inp = _images(tmp_path / "imgs")
    out = tmp_path / "out"
    code, _, err = _reconstruct(capsys, ckpt, inp, out, "--policy", "full")
    assert code == 0, err
    assert "done: 3 frames" in err

    # Same frames through the model directly: the files must hold its predictions.
    model = regvggt.StreamVGGT.from_pretrained(ckpt[0], config=TINY)
    session = model.stream(policy=regvggt.FullCache(), device="cpu", dtype=torch.float32, outputs_to_cpu=True)
    pre = inputs.Preprocessor(target=56)
    preds = [session.step(pre(inputs.load_image(p))) for p in inputs.discover(inp).paths]

    traj = trajectory.read_tum(out / "poses_tum.txt")
    assert traj.timestamps.tolist() == [0.0, 1.0, 2.0]
    for i, p in enumerate(preds):
        # camera-to-world = inverse of the predicted world-to-camera extrinsic
        e = p["extrinsic"][0].double().numpy()
        c2w = traj.poses[i]
        np.testing.assert_allclose(c2w[:3, :3] @ e[:, :3], np.eye(3), atol=1e-5)
        np.testing.assert_allclose(c2w[:3, :3] @ e[:, 3] + c2w[:3, 3], 0, atol=1e-4)

    k = writers.read_intrinsics(str(out / "intrinsics.txt"))
    assert k.shape == (3, 8)
    np.testing.assert_array_equal(k[:, 0], [0, 1, 2])
    np.testing.assert_array_equal(k[:, 2:4], [[56, 42]] * 3)
    np.testing.assert_allclose(k[:, 6:8], [[28, 21]] * 3, atol=1e-4)
    k0 = preds[0]["intrinsic"][0].numpy()
    want = np.array([k0[0, 0], k0[1, 1]], dtype=np.float64)
    want[~np.isfinite(want)] = np.nan  # random weights: an infinite focal length is written as nan
    np.testing.assert_allclose(k[0, 4:6], want, rtol=1e-4)

    for i, p in enumerate(preds):
        d = np.load(out / "depth" / f"{i:06d}.npy")
        assert d.shape == (42, 56) and d.dtype == np.float32
        np.testing.assert_allclose(d, p["depth"][0].numpy(), rtol=1e-4, atol=1e-5)
        png = np.asarray(Image.open(out / "depth" / f"{i:06d}.png"))
        assert png.shape == (42, 56, 3) and png.dtype == np.uint8

    ply = read_ply(str(out / "points.ply"))
    # 50th-percentile confidence filter: about half of each frame's 42*56 points
    assert 3 * 42 * 56 * 0.4 < len(ply["points"]) <= 3 * 42 * 56 * 0.6
    assert np.isfinite(ply["points"]).all() and ply["colors"].dtype == np.uint8

    rows = writers.read_csv(str(out / "memory.csv"))
    assert [r["frame"] for r in rows] == ["0", "1", "2"]
    assert set(MEMORY_COLUMNS) <= set(rows[0])
    assert all(float(r["latency_ms"]) > 0 and int(r["kv_bytes"]) > 0 for r in rows)
    # a full cache holds every token of every frame in each of the 4 global layers
    assert [int(r["tokens_total"]) for r in rows] == [4 * N_TINY * t for t in (1, 2, 3)]
    if _has("matplotlib"):
        assert Image.open(out / "memory.png").size[0] > 100

    run = _run_json(out)
    assert run["status"] == "completed" and run["frames_done"] == 3
    assert run["last_frame"]["frame"] == 2
    assert run["settings"]["policy"] == "full" and run["settings"]["image_size"] == [56, 42]
    assert run["versions"]["torch"] == torch.__version__ and run["device"]["device"] == "cpu"
    assert run["model_config"]["embed_dim"] == 64


def _has(mod):
    try:
        __import__(mod)
        return True
    except ImportError:
        return False


@pytest.mark.parametrize("policy", ["full", "xstream", "infinite", "evict3r"])
def test_reconstruct_policies(tmp_path, capsys, ckpt, policy):
    inp = _images(tmp_path / "imgs", n=3)
    out = tmp_path / "out"
    code, _, err = _reconstruct(capsys, ckpt, inp, out, "--policy", policy, "--retention", "0.6",
                                "--points-per-frame", "50")
    assert code == 0, err
    rows = writers.read_csv(str(out / "memory.csv"))
    tokens = [int(r["tokens_max"]) for r in rows]
    run = _run_json(out)
    if policy == "full":
        assert tokens == [N_TINY, 2 * N_TINY, 3 * N_TINY] and run["settings"]["budget"] is None
    else:
        # equal budget: every policy gets the total RegVGGT holds after the whole sequence
        budget = equal_budget(N_TINY, 3, 0.6, num_layers=4)
        assert run["settings"]["budget"]["total"] == budget.total == 4 * N_TINY + len(budget.regulated_layers) * 2 * 10
        last = int(rows[-1]["tokens_total"])
        assert last < 3 * N_TINY * 4  # something was evicted
        if policy == "infinite":
            assert all(int(r["tokens_total"]) <= budget.total for r in rows)
        if policy == "xstream":  # each layer capped; the first and current frames always stay
            assert max(tokens) <= max(budget.xstream_cache_size, 2 * N_TINY)
    assert len(read_ply(str(out / "points.ply"))["points"]) <= 150


def test_reconstruct_regulated_memory_growth(tmp_path, capsys, ckpt):
    # gamma=0.2 keeps floor(0.2*17)=3 tokens per frame in the regulated layer (layer 2 of 4)
    inp = _images(tmp_path / "imgs", n=3)
    out = tmp_path / "out"
    code, _, err = _reconstruct(capsys, ckpt, inp, out, "--retention", "0.2")
    assert code == 0, err
    tokens = [int(r["tokens_total"]) for r in writers.read_csv(str(out / "memory.csv"))]
    assert tokens == [4 * N_TINY, 4 * N_TINY + 3, 4 * N_TINY + 6]


def test_reconstruct_stride_max_frames_glob_and_timestamps(tmp_path, capsys, ckpt):
    names = [f"{1305031102.1 + 0.1 * i:.6f}.png" for i in range(5)]
    _images(tmp_path / "imgs", names=names)
    out = tmp_path / "out"
    code, _, err = _reconstruct(capsys, ckpt, str(tmp_path / "imgs" / "*.png"), out, "--stride", "2",
                                "--max-frames", "2")
    assert code == 0, err
    traj = trajectory.read_tum(out / "poses_tum.txt")
    np.testing.assert_allclose(traj.timestamps, [1305031102.1, 1305031102.3], atol=1e-6)
    rows = writers.read_csv(str(out / "memory.csv"))
    assert [r["source_index"] for r in rows] == ["0", "2"]
    assert sorted(os.listdir(out / "depth")) == ["000000.npy", "000000.png", "000001.npy", "000001.png"]


def test_reconstruct_video(tmp_path, capsys, ckpt):
    iio = pytest.importorskip("imageio.v3")
    frames = np.random.default_rng(0).integers(0, 255, (4, 56, 70, 3), dtype=np.uint8)
    iio.imwrite(tmp_path / "clip.gif", frames, loop=0)
    out = tmp_path / "out"
    code, _, err = _reconstruct(capsys, ckpt, tmp_path / "clip.gif", out, "--no-depth-png")
    assert code == 0, err
    assert len(trajectory.read_tum(out / "poses_tum.txt")) == 4
    assert not any(n.endswith(".png") for n in os.listdir(out / "depth"))


# --------------------------------------------------------------------------- #
# reconstruct: bad input
# --------------------------------------------------------------------------- #

def test_missing_and_empty_input(tmp_path, capsys, ckpt):
    code, _, err = _reconstruct(capsys, ckpt, tmp_path / "nope", tmp_path / "out")
    assert code == 2 and "regvggt: error: input not found" in err
    (tmp_path / "empty").mkdir()
    code, _, err = _reconstruct(capsys, ckpt, tmp_path / "empty", tmp_path / "out")
    assert code == 2 and "no images in folder" in err
    assert not (tmp_path / "out").exists()


def test_corrupt_image_skip(tmp_path, capsys, ckpt):
    inp = _images(tmp_path / "imgs", n=3)
    (tmp_path / "imgs" / "frame_1.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    out = tmp_path / "out"
    code, _, err = _reconstruct(capsys, ckpt, inp, out, "--on-bad-image", "skip")
    assert code == 0
    assert "warning: skipping unreadable image" in err and "frame_1.png" in err
    run = _run_json(out)
    assert run["frames_done"] == 2 and run["frames_skipped"][0].endswith("frame_1.png")
    assert trajectory.read_tum(out / "poses_tum.txt").timestamps.tolist() == [0.0, 2.0]


def test_corrupt_image_stop(tmp_path, capsys, ckpt):
    inp = _images(tmp_path / "imgs", n=3)
    (tmp_path / "imgs" / "frame_1.png").write_bytes(b"not an image at all")
    out = tmp_path / "out"
    code, _, err = _reconstruct(capsys, ckpt, inp, out, "--on-bad-image", "stop")
    assert code == 2
    assert "regvggt: error: cannot read image" in err and "frame_1.png" in err
    run = _run_json(out)
    assert run["status"] == "failed" and run["frames_done"] == 1 and "frame_1.png" in run["error"]
    # what was written before the bad frame is valid
    assert len(trajectory.read_tum(out / "poses_tum.txt")) == 1
    read_ply(str(out / "points.ply"))


def test_mixed_image_sizes(tmp_path, capsys, ckpt):
    folder = tmp_path / "imgs"
    _images(folder, names=["a.png"], size=(70, 56))
    _images(folder, names=["b.png"], size=(100, 100), seed=1)
    _images(folder, names=["c.png"], size=(64, 30), seed=2)
    out = tmp_path / "out"
    code, _, err = _reconstruct(capsys, ckpt, folder, out)
    assert code == 0, err
    assert err.count("different sizes") == 1 and "56x42" in err
    shapes = {np.load(out / "depth" / f"{i:06d}.npy").shape for i in range(3)}
    assert shapes == {(42, 56)}


def test_undecodable_video(tmp_path, capsys, ckpt):
    # Random bytes can probe as a container (e.g. subtitles only): every such case is still "cannot decode video"
    for seed in range(3):
        (tmp_path / "broken.mp4").write_bytes(np.random.default_rng(seed).bytes(4096))
        code, _, err = _reconstruct(capsys, ckpt, tmp_path / "broken.mp4", tmp_path / "out")
        assert code == 2 and "regvggt: error: cannot decode video" in err and "broken.mp4" in err, err
    (tmp_path / "broken.mp4").write_bytes(os.urandom(4096))
    code, _, err = _reconstruct(capsys, ckpt, tmp_path / "broken.mp4", tmp_path / "out")
    assert code == 2 and "regvggt: error: cannot decode video" in err and "broken.mp4" in err


def test_checkpoint_mismatch(tmp_path, capsys, ckpt):
    inp = _images(tmp_path / "imgs")
    other = dict(TINY, embed_dim=32)
    torch.save(regvggt.StreamVGGT.from_config(other).state_dict(), tmp_path / "other.pth")
    code, _, err = _run(capsys, "reconstruct", inp, "--checkpoint", tmp_path / "other.pth", "--config", ckpt[1],
                        "--out", tmp_path / "out", "--device", "cpu")
    assert code == 2 and "regvggt: error: checkpoint" in err and "does not match" in err
    assert "shape mismatches" in err and "--config" in err
    assert not (tmp_path / "out").exists()
    code, _, err = _run(capsys, "reconstruct", inp, "--checkpoint", tmp_path / "missing.pth", "--config", ckpt[1],
                        "--out", tmp_path / "out", "--device", "cpu")
    assert code == 2 and "regvggt: error:" in err and "missing.pth" in err
    (tmp_path / "junk.pth").write_bytes(b"junk")
    code, _, err = _run(capsys, "reconstruct", inp, "--checkpoint", tmp_path / "junk.pth", "--config", ckpt[1],
                        "--out", tmp_path / "out", "--device", "cpu")
    assert code == 2 and "regvggt: error:" in err and "junk.pth" in err


def test_existing_output_folder(tmp_path, capsys, ckpt):
    inp = _images(tmp_path / "imgs", n=2)
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("keep me")
    code, _, err = _reconstruct(capsys, ckpt, inp, out)
    assert code == 2 and "already exists" in err and "--overwrite" in err
    code, _, err = _reconstruct(capsys, ckpt, inp, out, "--overwrite")
    assert code == 0, err
    assert (out / "mine.txt").read_text() == "keep me"
    (out / "depth" / "000001.npy").unlink()
    code, _, err = _reconstruct(capsys, ckpt, inp, out, "--overwrite", "--max-frames", "1")
    assert code == 0 and sorted(os.listdir(out / "depth")) == ["000000.npy", "000000.png"]


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-GPU path")
def test_no_gpu(tmp_path, capsys, ckpt):
    inp = _images(tmp_path / "imgs", n=1)
    code, _, err = _run(capsys, "reconstruct", inp, "--checkpoint", ckpt[0], "--config", ckpt[1],
                        "--out", tmp_path / "out")
    assert code == 0 and "no GPU found" in err and "running on CPU" in err
    assert _run_json(tmp_path / "out")["device"]["device"] == "cpu"
    code, _, err = _run(capsys, "reconstruct", inp, "--checkpoint", ckpt[0], "--config", ckpt[1],
                        "--out", tmp_path / "out2", "--device", "cuda")
    assert code == 2 and "no CUDA GPU" in err


def test_ctrl_c_mid_run(tmp_path, capsys, ckpt, monkeypatch):
    inp = _images(tmp_path / "imgs", n=4)
    out = tmp_path / "out"
    from regvggt.model.streamvggt import StreamSession

    real_step = StreamSession.step
    calls = {"n": 0}

    def step(self, image, **kw):
        calls["n"] += 1
        if calls["n"] == 3:  # Ctrl-C while the third frame runs
            raise KeyboardInterrupt
        return real_step(self, image, **kw)

    monkeypatch.setattr(StreamSession, "step", step)
    code, _, err = _reconstruct(capsys, ckpt, inp, out)
    assert code == 130 and "interrupted after 2 frames" in err
    run = _run_json(out)
    assert run["status"] == "interrupted" and run["frames_done"] == 2
    assert run["last_frame"]["frame"] == 1 and run["last_frame"]["name"].endswith("frame_1.png")
    # every file is valid and holds exactly the finished frames
    assert len(trajectory.read_tum(out / "poses_tum.txt")) == 2
    assert writers.read_intrinsics(str(out / "intrinsics.txt")).shape == (2, 8)
    assert len(writers.read_csv(str(out / "memory.csv"))) == 2
    assert sorted(n for n in os.listdir(out / "depth") if n.endswith(".npy")) == ["000000.npy", "000001.npy"]
    ply = read_ply(str(out / "points.ply"))
    assert len(ply["points"]) > 0
    with open(out / "points.ply", "rb") as f:  # the header's count matches the payload exactly
        data = f.read()
    header_end = data.index(b"end_header\n") + len(b"end_header\n")
    assert len(data) - header_end == 15 * len(ply["points"])


def test_usage_errors(tmp_path, capsys, ckpt):
    code, _, err = _run(capsys, "reconstruct")
    assert code == 2 and "required" in err
    code, _, err = _run(capsys)
    assert code == 2
    inp = _images(tmp_path / "imgs", n=1)
    code, _, err = _reconstruct(capsys, ckpt, inp, tmp_path / "out", "--retention", "0")
    assert code == 2 and "--retention" in err
    code, _, err = _reconstruct(capsys, ckpt, inp, tmp_path / "out", "--stride", "0")
    assert code == 2 and "--stride" in err
    code, out, _ = _run(capsys, "--help")
    assert code == 0 and "reconstruct" in out


# --------------------------------------------------------------------------- #
# eval
# --------------------------------------------------------------------------- #

def test_eval_trajectory(tmp_path, capsys):
    n = 12
    poses = np.tile(np.eye(4), (n, 1, 1))
    t = np.arange(n, dtype=float)
    poses[:, :3, 3] = np.stack([np.cos(t / 3), np.sin(t / 4), 0.1 * t], 1)
    for i in range(n):
        poses[i, :3, :3] = trajectory.quat_to_rotmat([0, np.sin(0.05 * i), 0, np.cos(0.05 * i)])
    trajectory.write_tum(tmp_path / "gt.txt", trajectory.Trajectory(t, poses))
    est = trajectory.apply_sim3(poses, 2.0, np.eye(3), np.array([1.0, 2.0, 3.0]))
    trajectory.write_tum(tmp_path / "est.txt", trajectory.Trajectory(t + 0.001, est))
    # evo's order: reference first
    code, out, _ = _run(capsys, "eval", "trajectory", tmp_path / "gt.txt", tmp_path / "est.txt", "--json")
    assert code == 0
    r = json.loads(out)
    assert {"ate", "rpe_trans", "rpe_rot"} <= set(r)
    assert r["ate"] < 1e-6 and r["rpe_trans"] < 1e-6 and r["pairs"] == n
    code, out, _ = _run(capsys, "eval", "trajectory", "--ref", tmp_path / "gt.txt", "--est", tmp_path / "est.txt")
    assert code == 0 and "ATE RMSE" in out and "RPE rot" in out
    code, _, err = _run(capsys, "eval", "trajectory", tmp_path / "gt.txt", tmp_path / "nope.txt")
    assert code == 2 and "not found" in err
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    code, _, err = _run(capsys, "eval", "trajectory", tmp_path / "gt.txt", tmp_path / "bad.txt")
    assert code == 2 and "bad.txt:1" in err


def test_eval_depth(tmp_path, capsys):
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 5, size=(3, 8, 10))
    (tmp_path / "pred").mkdir()
    for i in range(3):
        np.save(tmp_path / "pred" / f"{i:06d}.npy", (gt[i] / 3).astype(np.float32))
    np.save(tmp_path / "gt.npy", gt)
    code, out, _ = _run(capsys, "eval", "depth", tmp_path / "pred", tmp_path / "gt.npy", "--json")
    assert code == 0
    r = json.loads(out)
    assert r["abs_rel"] < 1e-6 and r["delta_1.25"] == 1.0 and "abs_rel_ss" in r
    code, out, _ = _run(capsys, "eval", "depth", tmp_path / "pred", tmp_path / "gt.npy")
    assert code == 0 and "Abs Rel" in out
    np.save(tmp_path / "gt2.npy", gt[:2])
    code, _, err = _run(capsys, "eval", "depth", tmp_path / "pred", tmp_path / "gt2.npy")
    assert code == 2 and "3 predicted depth maps" in err


def test_eval_points(tmp_path, capsys):
    g = np.stack(np.meshgrid(np.arange(15.0), np.arange(15.0)), -1).reshape(-1, 2)
    plane = np.concatenate([g, np.zeros((len(g), 1))], 1)
    write_ply(str(tmp_path / "gt.ply"), plane)
    write_ply(str(tmp_path / "pred.ply"), plane + [0, 0, 0.25], colors=np.zeros((len(g), 3), np.uint8))
    code, out, _ = _run(capsys, "eval", "points", tmp_path / "pred.ply", tmp_path / "gt.ply", "--json")
    assert code == 0
    r = json.loads(out)
    assert r["acc"] == pytest.approx(0.25, abs=1e-6) and r["comp"] == pytest.approx(0.25, abs=1e-6)
    assert r["nc"] == pytest.approx(1.0) and {"acc_med", "comp_med", "nc_med"} <= set(r)
    code, out, _ = _run(capsys, "eval", "points", tmp_path / "pred.ply", tmp_path / "gt.ply")
    assert code == 0 and "Accuracy" in out and "Normal consistency" in out
    code, _, err = _run(capsys, "eval", "points", tmp_path / "none.ply", tmp_path / "gt.ply")
    assert code == 2 and "not found" in err
    code, _, err = _run(capsys, "eval")
    assert code == 2


def test_eval_on_reconstruct_outputs(tmp_path, capsys, ckpt):
    # The files reconstruct writes are the formats eval reads.
    inp = _images(tmp_path / "imgs", n=3)
    out = tmp_path / "out"
    assert _reconstruct(capsys, ckpt, inp, out)[0] == 0
    code, stdout, _ = _run(capsys, "eval", "trajectory", "--ref", out / "poses_tum.txt", "--est", out / "poses_tum.txt",
                           "--json")
    assert code == 0 and json.loads(stdout)["ate"] < 1e-6
    code, stdout, _ = _run(capsys, "eval", "depth", out / "depth", out / "depth", "--json")
    assert code == 0 and json.loads(stdout)["abs_rel"] < 1e-6
    code, stdout, _ = _run(capsys, "eval", "points", out / "points.ply", out / "points.ply", "--json")
    assert code == 0 and json.loads(stdout)["acc"] == 0.0


# --------------------------------------------------------------------------- #
# demo, bench, info, python -m
# --------------------------------------------------------------------------- #

def test_demo(tmp_path, capsys):
    code, out, err = _run(capsys, "demo", "--config", json.dumps(TINY), "--frames", "3", "--device", "cpu",
                          "--retention", "0.2", "--out", tmp_path / "demo", "--save-frames", tmp_path / "frames")
    assert code == 0
    assert "RANDOM weights" in err and "not a reconstruction" in err
    assert "FullCache" in out and "RegVGGT" in out and "smaller" in out
    assert "(as expected)" in out
    rows = writers.read_csv(str(tmp_path / "demo" / "demo_memory.csv"))
    assert len(rows) == 3
    assert [int(r["FullCache_tokens"]) for r in rows] == [4 * N_TINY * t for t in (1, 2, 3)]
    assert int(rows[-1]["RegVGGT_tokens"]) < int(rows[-1]["FullCache_tokens"])
    if _has("matplotlib"):
        assert (tmp_path / "demo" / "demo_memory.png").exists()
    assert sorted(os.listdir(tmp_path / "frames")) == ["000000.png", "000001.png", "000002.png"]


def test_synthetic_scene_moves():
    from regvggt.app.demo import SyntheticScene

    s = SyntheticScene(56, 42, frames=10)
    a, b = s.frame(0), s.frame(1)
    assert tuple(a.shape) == (3, 42, 56) and a.dtype == torch.float32
    assert 0 <= float(a.min()) and float(a.max()) <= 1
    assert (a - b).abs().mean() > 1e-3  # the camera moves


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-GPU message")
def test_bench_without_gpu(capsys):
    code, _, err = _run(capsys, "bench")
    assert code == 2 and "need a CUDA GPU" in err


def test_bench_runs_scripts(tmp_path, capsys, monkeypatch):
    # Stand-in scripts record their arguments; bench passes --csv and what follows "--".
    for name in ("bench_attention.py", "bench_regulate.py"):
        (tmp_path / name).write_text(
            "import sys, pathlib\n"
            f"pathlib.Path(r'{tmp_path}', '{name}.args').write_text(' '.join(sys.argv[1:]))\n"
        )
    monkeypatch.setattr(bench, "benchmarks_dir", lambda: str(tmp_path))
    code, _, err = _run(capsys, "bench", "--cpu", "--csv-dir", tmp_path / "csv", "--", "--no-sweep")
    assert code == 0, err
    args = (tmp_path / "bench_regulate.py.args").read_text()
    assert args.startswith("--no-sweep --csv") and args.endswith("regulate.csv")
    assert (tmp_path / "bench_attention.py.args").exists()
    code, _, err = _run(capsys, "bench", "--cpu", "--only", "stream")
    assert code == 0 and "bench_stream.py is not in" in err


def test_bench_without_benchmarks_folder(tmp_path, capsys, monkeypatch):
    # An installed package has no benchmarks/ next to it: bench says where it looked and what to do.
    monkeypatch.setattr(bench, "benchmarks_dir", lambda: None)
    code, _, err = _run(capsys, "bench", "--cpu")
    assert code == 2 and "benchmarks/ not found" in err and "source checkout" in err and "--dir" in err
    code, _, err = _run(capsys, "bench", "--cpu", "--dir", tmp_path / "nope")
    assert code == 2 and "no such folder" in err


def test_info(capsys):
    code, out, _ = _run(capsys, "info")
    assert code == 0 and "regvggt" in out and "torch" in out


def test_python_m_regvggt():
    r = subprocess.run([sys.executable, "-m", "regvggt", "eval", "-h"], capture_output=True, text=True,
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert r.returncode == 0 and "trajectory" in r.stdout


def test_reconstruct_without_cuda_graphs(tmp_path, capsys, ckpt):
    inp = _images(tmp_path / "imgs", n=2)
    code, _, err = _reconstruct(capsys, ckpt, inp, tmp_path / "out", "--no-cuda-graphs", "--points-per-frame", "50")
    assert code == 0, err
    assert _run_json(tmp_path / "out")["frames_done"] == 2


def test_half_heads_needs_a_half_dtype_and_is_recorded(tmp_path, capsys, ckpt):
    inp = _images(tmp_path / "imgs", n=2)
    code, _, err = _reconstruct(capsys, ckpt, inp, tmp_path / "refused", "--half-heads")
    assert code == 2 and "--half-heads" in err and "float32" in err
    assert not (tmp_path / "refused").exists()  # refused before anything was written
    out = tmp_path / "out"
    code, _, err = _reconstruct(capsys, ckpt, inp, out, "--half-heads", "--dtype", "bfloat16")
    assert code == 0, err
    settings = _run_json(out)["settings"]
    assert settings["half_heads"] is True and settings["compile"] is False and settings["dtype"] == "bfloat16"
