"""What a first-time user meets in ``regvggt reconstruct`` and ``regvggt eval trajectory``: clean errors before
anything is written, ``--checkpoint random``, checkpoints that carry their sizes, ``--intrinsics``, evo's file
order and RPE pairs, warnings on lines of their own, and a hub that fails fast without network."""

import errno
import json
import os
import re
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest
import torch

import regvggt
from regvggt.app import writers
from regvggt.app.cli.progress import Progress
from regvggt.app.errors import warn
from regvggt.app.metrics import trajectory as T
from regvggt.app.ply import read_ply
from regvggt.memory.policy import retained_per_frame
from regvggt.model import CheckpointError, StreamVGGT, StreamVGGTConfig

from helpers import run_cli as _run

Image = pytest.importorskip("PIL.Image")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURE = os.path.join(ROOT, "tests", "data", "streamvggt_tiny_s0.pt")  # {"config", "state_dict", ...}
TINY = StreamVGGTConfig.tiny().to_dict()


@pytest.fixture(scope="module", autouse=True)
def _one_thread(one_thread):
    yield


@pytest.fixture(scope="module")
def imgs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("imgs")
    rng = np.random.default_rng(0)
    for i in range(2):
        Image.fromarray(rng.integers(0, 255, (56, 70, 3), dtype=np.uint8)).save(folder / f"frame_{i}.png")
    return str(folder)


def _random(capsys, imgs, out, *extra):
    return _run(capsys, "reconstruct", imgs, "--checkpoint", "random", "--out", out, "--device", "cpu", *extra)


def _error(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.startswith("regvggt: error:")]
    assert len(lines) == 1, err
    return lines[0]


# --------------------------------------------------------------------------- 1-3: the output folder


def test_out_below_a_file(tmp_path, capsys, imgs):
    (tmp_path / "afile").write_text("")
    code, _, err = _random(capsys, imgs, tmp_path / "afile" / "sub")
    assert code == 2
    assert "afile is a file, not a folder" in _error(err) and "--out" in err
    assert (tmp_path / "afile").is_file()


def test_out_on_read_only_file_system(tmp_path, capsys, imgs, monkeypatch):
    # statvfs says read-only: refused before the model is built, nothing created
    real_statvfs = os.statvfs

    class RO:
        def __init__(self, st):
            self.f_flag = st.f_flag | os.ST_RDONLY

    monkeypatch.setattr(os, "statvfs", lambda p: RO(real_statvfs(p)))
    code, _, err = _random(capsys, imgs, tmp_path / "out")
    assert code == 2 and "read-only file system" in _error(err) and "random" not in err
    assert not (tmp_path / "out").exists()


def test_out_makedirs_fails(tmp_path, capsys, imgs, monkeypatch):
    # a file system that only says so when written to: makedirs raises EROFS
    def makedirs(path, *a, **k):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))

    monkeypatch.setattr(os, "makedirs", makedirs)
    code, _, err = _random(capsys, imgs, tmp_path / "out")
    assert code == 2
    line = _error(err)
    assert "cannot create the output folder" in line and os.strerror(errno.EROFS) in line and "out" in line


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="chmod does not stop root")
def test_out_without_write_permission(tmp_path, capsys, imgs):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        code, _, err = _random(capsys, imgs, ro / "out")
    finally:
        ro.chmod(0o755)
    assert code == 2 and "no permission to write" in _error(err)


@pytest.mark.parametrize("checkpoint", ["random", "ckpt"])
def test_image_size_not_a_multiple_of_14(tmp_path, capsys, imgs, ckpt, checkpoint):
    # "ckpt": the patch size is known only after the load; still checked before the folder exists
    path = "random" if checkpoint == "random" else ckpt[0]
    extra = [] if checkpoint == "random" else ["--config", ckpt[1]]
    code, _, err = _run(capsys, "reconstruct", imgs, "--checkpoint", path, "--out", tmp_path / "out",
                        "--device", "cpu", "--image-size", "100", *extra)
    assert code == 2
    assert "--image-size must be a positive multiple of the model's patch size 14 (e.g. 98 or 112), got 100" in err
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- 4: Ctrl-C


def test_ctrl_c_before_the_first_frame(tmp_path, capsys, imgs, monkeypatch):
    from regvggt.model.streamvggt import StreamSession

    def step(self, image, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(StreamSession, "step", step)
    code, _, err = _random(capsys, imgs, tmp_path / "out")
    assert code == 130
    assert "interrupted before the first frame" in err and "frame -1" not in err
    run = json.loads((tmp_path / "out" / "run.json").read_text())
    assert run["status"] == "interrupted" and run["frames_done"] == 0


_CTRL_C_DURING_IMPORT = r"""
import os, signal, sys
# Python's Ctrl-C handler, as a terminal's process has it (a shell's background job starts with SIGINT ignored)
signal.signal(signal.SIGINT, signal.default_int_handler)
import regvggt  # the package itself imports nothing heavy (not torch); main() and __main__ do

MODULE, HOW = sys.argv[1], sys.argv[2]

class CtrlC:
    def find_spec(self, name, path=None, target=None):
        if name == MODULE:
            os.kill(os.getpid(), signal.SIGINT)  # a real Ctrl-C, while that module is being imported
        return None

sys.meta_path.insert(0, CtrlC())
if HOW == "entry":
    from regvggt.app.cli.main import main
    sys.exit(main(["info"]))
import runpy
sys.argv = ["regvggt", "info"]
runpy.run_module("regvggt", run_name="__main__", alter_sys=True)
"""


@pytest.mark.parametrize("module, how", [("regvggt.app.cli.parser", "entry"), ("regvggt.app.cli.parser", "-m"),
                                         ("regvggt.app.cli.main", "-m"), ("torch", "entry"), ("torch", "-m")])
def test_ctrl_c_during_imports(module, how):
    r = subprocess.run([sys.executable, "-c", _CTRL_C_DURING_IMPORT, module, how], capture_output=True, text=True,
                       cwd=ROOT, timeout=120)
    assert r.returncode == 130, r.stderr
    assert "Traceback" not in r.stderr and "KeyboardInterrupt" not in r.stderr
    assert r.stderr.strip().endswith("regvggt: interrupted")


# --------------------------------------------------------------------------- 5: no weights, carried configs


def test_checkpoint_random(tmp_path, capsys, imgs):
    out = tmp_path / "out"
    code, _, err = _random(capsys, imgs, out, "--max-frames", "1", "--retention", "0.2")
    assert code == 0, err
    assert err.count("predictions are meaningless") == 1 and "regvggt: warning: --checkpoint random" in err
    run = json.loads((out / "run.json").read_text())
    # the tiny sizes at 252-wide frames, so that floor(γN) >= 1 (RANDOM_CONFIG)
    assert run["status"] == "completed" and run["model_config"] == dict(TINY, img_size=252)
    assert run["settings"]["image_size"] == [252, 196]
    # the same weights every run: seed 0
    torch.manual_seed(0)
    ref = StreamVGGT.from_config(TINY).state_dict()
    from regvggt.app.cli.model import random_model

    got = random_model().state_dict()
    assert all(torch.equal(ref[k], got[k]) for k in ref)


def test_checkpoint_random_with_config(tmp_path, capsys, imgs):
    cfg = StreamVGGTConfig.tiny(depth=2, img_size=28).to_dict()
    code, _, err = _random(capsys, imgs, tmp_path / "out", "--max-frames", "1", "--config", json.dumps(cfg))
    assert code == 0, err
    run = json.loads((tmp_path / "out" / "run.json").read_text())
    assert run["model_config"]["depth"] == 2 and run["settings"]["image_size"] == [28, 28]


def test_checkpoint_with_its_own_config(tmp_path, capsys, imgs):
    # the fixture: {"config": {... and unrelated keys}, "state_dict": ..., "images": ...}
    code, _, err = _run(capsys, "reconstruct", imgs, "--checkpoint", FIXTURE, "--out", tmp_path / "a",
                        "--device", "cpu", "--max-frames", "1")
    assert code == 0, err
    carried = torch.load(FIXTURE, weights_only=True)["config"]
    run = json.loads((tmp_path / "a" / "run.json").read_text())
    assert run["model_config"]["embed_dim"] == carried["embed_dim"] == 64
    # an explicit --config wins, with a warning naming how it differs
    cfg = dict(StreamVGGTConfig.from_dict(carried).to_dict(), rope_freq=50.0)
    code, _, err = _run(capsys, "reconstruct", imgs, "--checkpoint", FIXTURE, "--out", tmp_path / "b",
                        "--device", "cpu", "--max-frames", "1", "--config", json.dumps(cfg))
    assert code == 0, err
    assert "regvggt: warning: the config given differs" in err and "rope_freq 50.0 (checkpoint: 100.0)" in err
    assert json.loads((tmp_path / "b" / "run.json").read_text())["model_config"]["rope_freq"] == 50.0




# --------------------------------------------------------------------------- 6: files that are no checkpoint


def test_empty_and_foreign_checkpoints(tmp_path, capsys, imgs):
    (tmp_path / "empty.pt").write_bytes(b"")
    (tmp_path / "noise.pt").write_bytes(np.random.default_rng(0).integers(1, 127, 4096, dtype=np.uint8).tobytes())
    for name, expect in (("empty.pt", "empty file"), ("noise.pt", "not a PyTorch/safetensors checkpoint")):
        with pytest.raises(CheckpointError, match=expect):
            StreamVGGT.from_pretrained(tmp_path / name, config=TINY)
        code, _, err = _run(capsys, "reconstruct", imgs, "--checkpoint", tmp_path / name, "--out",
                            tmp_path / "out", "--device", "cpu", "--config", json.dumps(TINY))
        line = _error(err)
        assert code == 2 and expect in line and name in line
        assert "weights_only" not in err and "EOFError" not in err
        assert not (tmp_path / "out").exists()






# --------------------------------------------------------------------------- 7: shapes before the build




def test_cli_mismatch_names_shapes(tmp_path, capsys, imgs, ckpt):
    code, _, err = _run(capsys, "reconstruct", imgs, "--checkpoint", ckpt[0], "--out", tmp_path / "out",
                        "--device", "cpu", "--config", json.dumps(dict(TINY, embed_dim=32)))
    assert code == 2 and "does not match" in err
    assert "camera_token (checkpoint [1, 2, 1, 64] vs model [1, 2, 1, 32])" in err
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- 8: unknown --config keys


def test_unknown_config_key(tmp_path, capsys, imgs, ckpt):
    bad = dict(TINY)
    bad["embd_dim"] = bad.pop("embed_dim")
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    code, _, err = _run(capsys, "reconstruct", imgs, "--checkpoint", ckpt[0], "--out", tmp_path / "out",
                        "--device", "cpu", "--config", tmp_path / "bad.json")
    line = _error(err)
    assert code == 2 and "--config" in line and "bad.json" in line
    assert "unknown config key: 'embd_dim' (did you mean 'embed_dim'?)" in line
    assert not (tmp_path / "out").exists()
    # the library keeps ignoring extra keys (DESIGN.md), strict only when asked
    assert StreamVGGT.from_config({**TINY, "frames": 6}).config == StreamVGGTConfig.tiny()
    with pytest.raises(ValueError, match=r"'frames'"):
        StreamVGGTConfig.from_dict({**TINY, "frames": 6}, strict=True)


# --------------------------------------------------------------------------- 9: what RegVGGT does on small models


def test_zero_tokens_per_frame_and_regulated_layers(tmp_path, capsys, imgs):
    # the tiny sizes at their own 56-wide frames: N = 17 tokens per frame, gamma = 0.01: floor(0.17) = 0
    tiny = ("--config", json.dumps(TINY))
    code, _, err = _random(capsys, imgs, tmp_path / "out", *tiny)
    assert code == 0, err
    assert err.count("floor(retention x N) = floor(0.01 x 17) = 0") == 1
    assert "keeps only the first frame; --retention 0.05883 or more" in err
    assert "RegVGGT regulates global layer 2 of 0-3 (the official model's 10-16 of 24" in err
    assert "RegVGGT: floor" not in err  # the policy's own warning is not said twice
    code, _, err = _random(capsys, imgs, tmp_path / "out2", "--retention", "0.06", "--max-frames", "1", *tiny)
    assert code == 0 and "floor(" not in err
    code, _, err = _random(capsys, imgs, tmp_path / "out3", "--max-frames", "1")  # random's own sizes keep 2
    assert code == 0 and "floor(" not in err


def test_policy_warns_once_when_nothing_is_kept():
    model = StreamVGGT.from_config(TINY)
    frames = torch.rand(3, 3, 42, 56)
    with warnings.catch_warnings(record=True) as got:
        warnings.simplefilter("always")
        session = model.stream(policy=regvggt.RegVGGT(retention=0.01, regulated_layers=[2]), device="cpu",
                               dtype=torch.float32)
        for f in frames:
            session.step(f)
    msgs = [str(w.message) for w in got if "RegVGGT: floor" in str(w.message)]
    assert len(msgs) == 1 and "floor(0.01 * 17) = 0" in msgs[0] and "at least 0.05883 keeps one" in msgs[0]
    assert retained_per_frame(0.05883, 17) == 1  # the retention it suggests keeps a token
    assert session.memory().tokens_per_layer == [17, 17, 17, 17]
    with warnings.catch_warnings(record=True) as got:
        warnings.simplefilter("always")
        session = model.stream(policy=regvggt.RegVGGT(retention=0.2, regulated_layers=[2]), device="cpu",
                               dtype=torch.float32)
        for f in frames[:2]:
            session.step(f)
    assert not [w for w in got if "RegVGGT: floor" in str(w.message)]


# --------------------------------------------------------------------------- 10-12: eval trajectory


def _smooth(n=12, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n, dtype=float)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, 3] = np.stack([np.cos(t / 3), np.sin(t / 4), 0.1 * t], 1)
    for i in range(n):
        poses[i, :3, :3] = T.quat_to_rotmat([0, np.sin(0.05 * i), 0, np.cos(0.05 * i)])
    noisy = T.apply_sim3(poses, 2.0, np.eye(3), np.array([1.0, 2.0, 3.0]))
    noisy[:, :3, 3] += rng.normal(0, 0.05, (n, 3))
    return T.Trajectory(t, poses), T.Trajectory(t, noisy)


def test_trajectory_parse_errors_name_file_and_line(tmp_path, capsys):
    gt, _ = _smooth()
    T.write_tum(tmp_path / "gt.txt", gt)
    cases = {
        "nan.txt": ("# header\n0 0 0 0 0 0 0 1\n1 nan 0 0 0 0 0 1\n", "nan.txt:3: a value is not finite"),
        "zeroq.txt": ("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 0\n", "zeroq.txt:2: zero quaternion"),
        "binary.txt": (b"\xff\xfe\x00\x01garbage", "binary.txt: not a text file"),
        "short.txt": ("0 1 2 3\n", "short.txt:1: expected 8 values"),
        "none.txt": ("# nothing\n\n", "none.txt: no poses"),
    }
    for name, (body, expect) in cases.items():
        (tmp_path / name).write_bytes(body if isinstance(body, bytes) else body.encode())
        code, _, err = _run(capsys, "eval", "trajectory", "--ref", tmp_path / "gt.txt", "--est", tmp_path / name)
        assert code == 2 and expect in _error(err), (name, err)


def test_too_few_poses_says_why(tmp_path, capsys):
    gt, est = _smooth(n=2)
    T.write_tum(tmp_path / "gt.txt", gt)
    T.write_tum(tmp_path / "est.txt", est)
    code, _, err = _run(capsys, "eval", "trajectory", "--ref", tmp_path / "gt.txt", "--est", tmp_path / "est.txt")
    line = _error(err)
    assert code == 2 and "2 matched poses" in line and "sim3 alignment needs at least 3 poses" in line
    assert "max_diff" not in line and "gt.txt" in line and "est.txt" in line
    # alignment none needs delta + 1 only
    code, out, err = _run(capsys, "eval", "trajectory", "--ref", tmp_path / "gt.txt", "--est", tmp_path / "est.txt",
                          "--align", "none", "--json")
    assert code == 0 and json.loads(out)["pairs"] == 2
    # really a timestamp problem: said as such
    T.write_tum(tmp_path / "late.txt", T.Trajectory(_smooth()[1].timestamps + 0.5, _smooth()[1].poses))
    T.write_tum(tmp_path / "gt12.txt", _smooth()[0])
    code, _, err = _run(capsys, "eval", "trajectory", "--ref", tmp_path / "gt12.txt", "--est", tmp_path / "late.txt")
    assert code == 2 and "only 0 of 12 poses matched by timestamp" in err and "--max-diff" in err


def test_eval_trajectory_follows_evo_order(tmp_path, capsys):
    gt, est = _smooth()
    T.write_tum(tmp_path / "gt.txt", gt)
    T.write_tum(tmp_path / "est.txt", est)
    want = T.trajectory_metrics(est, gt)  # library: estimate first
    swapped = T.trajectory_metrics(gt, est)
    assert abs(want["ate"] - swapped["ate"]) > 1e-3  # the order matters
    code, out, err = _run(capsys, "eval", "trajectory", tmp_path / "gt.txt", tmp_path / "est.txt", "--json")
    assert code == 0 and json.loads(out)["ate"] == pytest.approx(want["ate"], rel=1e-6)
    assert f"regvggt: reference: {tmp_path / 'gt.txt'}; estimate: {tmp_path / 'est.txt'}" in err
    for argv in (["--ref", tmp_path / "gt.txt", "--est", tmp_path / "est.txt"],
                 ["--est", tmp_path / "est.txt", tmp_path / "gt.txt"],
                 [tmp_path / "est.txt", "--ref", tmp_path / "gt.txt"]):
        code, out, err = _run(capsys, "eval", "trajectory", *argv, "--json")
        r = json.loads(out)
        assert code == 0 and r["ate"] == pytest.approx(want["ate"], rel=1e-6) and "reference:" not in err
        assert r["ref"] == str(tmp_path / "gt.txt") and r["est"] == str(tmp_path / "est.txt")
    code, _, err = _run(capsys, "eval", "trajectory", "--ref", tmp_path / "gt.txt", "--est", tmp_path / "est.txt",
                        tmp_path / "gt.txt")
    assert code == 2 and "drop the positional" in err
    code, _, err = _run(capsys, "eval", "trajectory", tmp_path / "gt.txt")
    assert code == 2 and "REF EST" in err


def test_eval_trajectory_refuses_an_estimate_given_as_reference(tmp_path, capsys):
    gt, est = _smooth()
    T.write_tum(tmp_path / "gt.txt", gt)
    w = writers.TumWriter(str(tmp_path / "mine.txt"))  # what reconstruct writes, under another name
    for ts, pose in zip(est.timestamps, est.poses):
        w.write(ts, pose)
    w.close()
    (tmp_path / "run").mkdir()
    T.write_tum(tmp_path / "run" / "poses_tum.txt", est)
    for name in (tmp_path / "mine.txt", tmp_path / "run" / "poses_tum.txt"):
        code, _, err = _run(capsys, "eval", "trajectory", name, tmp_path / "gt.txt")
        line = _error(err)
        assert code == 2 and "looks like the estimate" in line and f"--ref {tmp_path / 'gt.txt'} --est {name}" in line
        code, out, _ = _run(capsys, "eval", "trajectory", "--ref", name, "--est", tmp_path / "gt.txt", "--json")
        assert code == 0  # said explicitly: done as asked




def test_rpe_delta_hand_computed(tmp_path, capsys):
    # camera centres x = i, no rotation; the estimate moves pose 4 by e in y.
    # default pairs (0,3), (3,6) never see pose 4: RPE 0. All pairs (0,3), (1,4), (2,5), (3,6): only (1,4)
    # errs, by a translation (0, e, 0): RMSE = sqrt(e^2 / 4) = e / 2.
    n, e = 7, 0.3
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 0, 3] = np.arange(n)
    est = gt.copy()
    est[4, 1, 3] = e
    ts = np.arange(n, dtype=float)
    T.write_tum(tmp_path / "gt.txt", T.Trajectory(ts, gt))
    T.write_tum(tmp_path / "est.txt", T.Trajectory(ts, est))
    base = ["eval", "trajectory", "--ref", tmp_path / "gt.txt", "--est", tmp_path / "est.txt", "--align", "none",
            "--delta", "3", "--json"]
    code, out, _ = _run(capsys, *base)
    r = json.loads(out)
    assert code == 0 and r["rpe_trans"] == pytest.approx(0, abs=1e-9) and r["rpe_pairs"] == 2
    code, out, _ = _run(capsys, *base, "--all-pairs")
    r = json.loads(out)
    assert code == 0 and r["rpe_trans"] == pytest.approx(e / 2, rel=1e-6) and r["rpe_pairs"] == 4
    assert r["rpe_rot"] == pytest.approx(0, abs=1e-6)
    code, out, _ = _run(capsys, "eval", "trajectory", "--ref", tmp_path / "gt.txt", "--est", tmp_path / "est.txt",
                        "--align", "none", "--delta", "3")
    assert code == 0 and "RPE pairs" in out and "(0, 3), (3, 6), ..." in out
    code, _, err = _run(capsys, *base[:-3], "--delta", "0")
    assert code == 2 and "delta must be a positive int" in err


# --------------------------------------------------------------------------- 13: files, lines, the hub


def test_intrinsics_writer_marks_degenerate_fov(tmp_path, capsys):
    w = writers.IntrinsicsWriter(str(tmp_path / "k.txt"))
    w.write(0, 0.0, 56, 42, np.array([[50.0, 0, 28], [0, 50.0, 21], [0, 0, 1]]))
    assert capsys.readouterr().err == ""
    w.write(1, 1.0, 56, 42, np.array([[np.inf, 0, 28], [0, 50.0, 21], [0, 0, 1]]))
    w.write(2, 2.0, 56, 42, np.array([[1e9, 0, 28], [0, np.nan, 21], [0, 0, 1]]))
    w.close()
    err = capsys.readouterr().err
    assert err.count("regvggt: warning:") == 1 and "frame 1: the predicted field of view is 0 x" in err
    k = writers.read_intrinsics(str(tmp_path / "k.txt"))
    assert np.isnan(k[1, 4]) and k[1, 5] == 50 and k[2, 4] == 1e9 and np.isnan(k[2, 5])
    assert "inf" not in (tmp_path / "k.txt").read_text()


def test_csv_has_unix_line_endings(tmp_path):
    w = writers.CsvWriter(str(tmp_path / "m.csv"), ["a", "b"])
    w.write({"a": 1, "b": 2})
    w.close()
    assert (tmp_path / "m.csv").read_bytes() == b"a,b\n1,2\n"


def _at_line_starts(err: str, marker: str = "regvggt: ") -> None:
    hits = [m.start() for m in re.finditer(re.escape(marker), err)]
    assert hits
    assert all(i == 0 or err[i - 1] in "\n\r" for i in hits), repr(err)


@pytest.mark.parametrize("tqdm", [True, False])
@pytest.mark.parametrize("tty", [False, True])
def test_messages_start_on_their_own_line(capsys, monkeypatch, tqdm, tty):
    if tqdm:
        pytest.importorskip("tqdm")
    else:
        monkeypatch.setitem(sys.modules, "tqdm", None)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: tty)
    p = Progress(4, "reconstruct")
    p.update("KV 1 MiB")
    warn("skipping unreadable image b.png")
    p.update("KV 2 MiB")
    p.update("KV 3 MiB")
    warn("one")
    warn("two")
    p.close()
    warn("after")
    err = capsys.readouterr().err
    _at_line_starts(err)
    if not tty:  # a pipe or a log file: every message is a line of its own, and none is blank
        lines = err.replace("\r", "\n").split("\n")
        assert "regvggt: warning: skipping unreadable image b.png" in lines
        assert "regvggt: warning: one" in lines and "regvggt: warning: two" in lines
        assert "\n\n" not in err.replace("\r", "")


def test_skip_warning_in_a_piped_run(tmp_path, capsys, imgs):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for name in sorted(os.listdir(imgs)):
        (folder / name).write_bytes(open(os.path.join(imgs, name), "rb").read())
    (folder / "frame_0b.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")  # the second frame, after the bar started
    code, _, err = _random(capsys, folder, tmp_path / "out", "--retention", "0.2")
    assert code == 0 and "skipping unreadable image" in err
    _at_line_starts(err, "regvggt: warning: skipping")
    assert b"\r" not in (tmp_path / "out" / "memory.csv").read_bytes()




def test_hub_without_network_fails_fast(tmp_path, monkeypatch, capsys, imgs):
    pytest.importorskip("huggingface_hub")
    monkeypatch.setenv("HF_ENDPOINT", "http://127.0.0.1:9")
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "cache"))
    for var in ("HTTP_PROXY", "HTTPS_PROXY", "http_proxy", "https_proxy", "ALL_PROXY", "all_proxy"):
        monkeypatch.delenv(var, raising=False)
    t0 = time.perf_counter()
    code, _, err = _run(capsys, "reconstruct", imgs, "--checkpoint", "nobody/no-such-model", "--out",
                        tmp_path / "out", "--device", "cpu")
    assert time.perf_counter() - t0 < 10
    line = _error(err)
    assert code == 2 and "nobody/no-such-model" in line and "cannot reach the hub at 127.0.0.1:9" in line


# --------------------------------------------------------------------------- --intrinsics










def test_reconstruct_with_intrinsics(tmp_path, capsys, imgs):
    out = tmp_path / "out"
    code, _, err = _random(capsys, imgs, out, "--max-frames", "1", "--intrinsics", "60,60,35,28",
                           "--conf-percentile", "0", "--points-per-frame", "100000", "--config", json.dumps(TINY))
    assert code == 0, err
    # 70x56 -> 56x42: sx = 0.8, sy = 0.75
    used = [48.0, 45.0, 35.5 * 0.8 - 0.5, 28.5 * 0.75 - 0.5]
    k = writers.read_intrinsics(str(out / "intrinsics.txt"))
    np.testing.assert_allclose(k[0, 4:], used, atol=1e-5)
    run = json.loads((out / "run.json").read_text())
    assert run["settings"]["intrinsics"]["given"] == "60,60,35,28"
    assert run["settings"]["intrinsics"]["input_size"] == [70, 56]
    np.testing.assert_allclose(run["settings"]["intrinsics"]["used"], used)
    # points.ply = the saved depth unprojected through K at the saved pose (c2w of poses_tum.txt)
    depth = np.load(out / "depth" / "000000.npy").astype(np.float64)
    c2w = T.read_tum(out / "poses_tum.txt").poses[0]
    v, u = np.mgrid[0:42, 0:56]
    cam = np.stack([(u - used[2]) / used[0] * depth, (v - used[3]) / used[1] * depth, depth], -1).reshape(-1, 3)
    world = cam @ c2w[:3, :3].T + c2w[:3, 3]
    ply = read_ply(str(out / "points.ply"))["points"]
    ok = np.isfinite(world).all(1)
    assert len(ply) == ok.sum() == 56 * 42
    np.testing.assert_allclose(ply, world[ok], rtol=1e-4, atol=1e-4 * np.abs(world).max())


def test_reconstruct_bad_intrinsics(tmp_path, capsys, imgs):
    code, _, err = _random(capsys, imgs, tmp_path / "out", "--intrinsics", "60,60,35")
    assert code == 2 and "--intrinsics:" in _error(err)
    assert not (tmp_path / "out").exists()
