"""``regvggt reconstruct`` of several inputs: one folder each under ``--out`` and ``jobs.json``, list files, stem
collisions, reruns that skip what is done and redo what a dead rank left, and the split over ``torchrun`` ranks
(the same files as one process)."""

import functools
import json
import os

import numpy as np
import pytest

from regvggt.app.cli.reconstruct_many import folder_names

from helpers import run_cli, torchrun, write_images

_images = functools.partial(write_images, prefix="f")

Image = pytest.importorskip("PIL.Image")


@pytest.fixture(scope="module", autouse=True)
def _one_thread(one_thread):
    yield


def _video(path, n):
    av = pytest.importorskip("av")
    with av.open(str(path), "w") as c:
        s = c.add_stream("mpeg4", rate=10)
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        for i in range(n):
            f = av.VideoFrame.from_ndarray(np.full((48, 64, 3), 20 * i, np.uint8), format="rgb24")
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return str(path)


def _reconstruct(capsys, ckpt, out, *inputs_and_flags):
    return run_cli(capsys, "reconstruct", *inputs_and_flags, "--checkpoint", ckpt[0], "--config", ckpt[1],
                   "--out", out, "--device", "cpu")


def _json(path):
    return json.loads(open(path, encoding="utf-8").read())


def _poses(path):
    return np.loadtxt(path, ndmin=2)


def _inputs(tmp_path):
    """Three image folders, two of them called seq, with 3, 2 and 1 frames."""
    return [_images(tmp_path / "in" / "a", 3), _images(tmp_path / "in" / "x" / "seq", 2, seed=1),
            _images(tmp_path / "in" / "y" / "seq", 1, seed=2)]


def test_folder_names_stems_and_collisions(tmp_path):
    for d in ("x/seq", "y/seq", "z/seq-2", "w/SEQ", "frames", "scene.v2"):
        (tmp_path / d).mkdir(parents=True)
    for f in ("clip.mp4", "jobs.json.mp4", "w/clip.mov"):
        (tmp_path / f).write_bytes(b"")
    names = folder_names([str(tmp_path / p) for p in
                          ("x/seq", "y/seq/", "z/seq-2", "w/SEQ", "frames/*.png", "scene.v2", "clip.mp4",
                           "w/clip.mov", "jobs.json.mp4")])
    assert names == ["seq", "seq-2", "seq-2-2", "SEQ-3", "frames", "scene.v2", "clip", "clip-2", "jobs.json-2"]


def test_several_inputs_one_process(tmp_path, capsys, ckpt):
    inputs = _inputs(tmp_path)
    try:
        inputs.append(_video(tmp_path / "in" / "clip.mp4", 4))
    except pytest.skip.Exception:  # no PyAV: the folders alone
        pass
    out = tmp_path / "out"
    code, _, err = _reconstruct(capsys, ckpt, out, *inputs)
    assert code == 0, err
    names = ["a", "seq", "seq-2", "clip"][:len(inputs)]
    assert sorted(os.listdir(out)) == sorted(names + ["jobs.json"])
    jobs = _json(out / "jobs.json")
    assert [(r["input"], r["out"], r["status"]) for r in jobs["inputs"]] == \
        [(i, n, "completed") for i, n in zip(inputs, names)]
    assert [r["frames"] for r in jobs["inputs"]] == [3, 2, 1, 4][:len(inputs)]
    assert (jobs["done"], jobs["total"]) == (len(inputs), len(inputs))
    assert f"job: {len(inputs)}/{len(inputs)} inputs done" in err
    for i, n in zip(inputs, names):
        run = _json(out / n / "run.json")
        assert run["status"] == "completed" and run["input"]["spec"] == i
    # each folder holds what a run of that input alone writes
    code, _, err = _reconstruct(capsys, ckpt, tmp_path / "alone", inputs[1])
    assert code == 0, err
    np.testing.assert_allclose(_poses(out / "seq" / "poses_tum.txt"), _poses(tmp_path / "alone" / "poses_tum.txt"),
                               atol=1e-6)


def test_one_input_keeps_its_out_folder(tmp_path, capsys, ckpt):
    code, _, err = _reconstruct(capsys, ckpt, tmp_path / "out", _images(tmp_path / "a", 1))
    assert code == 0, err
    assert (tmp_path / "out" / "run.json").is_file() and not (tmp_path / "out" / "jobs.json").exists()


def test_list_file(tmp_path, capsys, ckpt):
    _images(tmp_path / "data" / "a", 1)
    _images(tmp_path / "data" / "b", 1)
    (tmp_path / "data" / "list.txt").write_text("# the scenes\na\n\n  b  \n")  # relative to the list's folder
    out = tmp_path / "out"
    code, _, err = _reconstruct(capsys, ckpt, out, "@" + str(tmp_path / "data" / "list.txt"))
    assert code == 0, err
    assert [r["out"] for r in _json(out / "jobs.json")["inputs"]] == ["a", "b"]
    # a list of one input still makes the job's layout
    (tmp_path / "one.txt").write_text(str(tmp_path / "data" / "a") + "\n")
    code, _, err = _reconstruct(capsys, ckpt, tmp_path / "out1", "@" + str(tmp_path / "one.txt"))
    assert code == 0, err
    assert (tmp_path / "out1" / "a" / "run.json").is_file()


def test_rerun_skips_completed_and_redoes_unfinished(tmp_path, capsys, ckpt):
    inputs = _inputs(tmp_path)
    out = tmp_path / "out"
    assert _reconstruct(capsys, ckpt, out, *inputs)[0] == 0
    # a rank that died mid-input: its run.json says running, a frame file of it half there
    run = _json(out / "seq" / "run.json")
    run["status"], run["frames_done"] = "running", 1
    (out / "seq" / "run.json").write_text(json.dumps(run))
    (out / "seq" / "poses_tum.txt").write_text("garbage\n")
    kept = os.stat(out / "a" / "poses_tum.txt").st_mtime_ns
    code, _, err = _reconstruct(capsys, ckpt, out, *inputs)
    assert code == 0, err
    assert "(2 completed earlier)" in err and "job: 3/3 inputs done" in err
    assert os.stat(out / "a" / "poses_tum.txt").st_mtime_ns == kept
    assert _json(out / "seq" / "run.json")["status"] == "completed" and len(_poses(out / "seq" / "poses_tum.txt")) == 2
    assert [r["skipped"] for r in _json(out / "jobs.json")["inputs"]] == [True, False, True]
    # other settings: a completed folder is not silently replaced
    code, _, err = _reconstruct(capsys, ckpt, out, *inputs, "--retention", "0.2")
    assert code == 2 and "with other settings: retention" in err and "--overwrite" in err
    code, _, err = _reconstruct(capsys, ckpt, out, *inputs, "--retention", "0.2", "--overwrite")
    assert code == 0, err
    assert "(0 completed earlier)" in err
    assert all(_json(out / n / "run.json")["job"]["settings"]["retention"] == 0.2 for n in ("a", "seq", "seq-2"))


def test_a_failed_input_does_not_stop_the_others(tmp_path, capsys, ckpt):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "f0.png").write_bytes(b"not a png")
    good = _images(tmp_path / "good", 1)
    out = tmp_path / "out"
    code, _, err = _reconstruct(capsys, ckpt, out, str(bad), good, "--on-bad-image", "stop")
    assert code == 2 and "INPUT " + str(bad) + " failed" in err
    rows = {r["out"]: r["status"] for r in _json(out / "jobs.json")["inputs"]}
    assert rows == {"bad": "failed", "good": "completed"}


@pytest.mark.parametrize("case,message", [
    ("twice", "is given twice"),
    ("empty list", "the list file names no input"),
    ("missing list", "cannot read the list file"),
    ("live view", "--live-view watches one input; got 2 inputs"),
    ("foreign out", "holds no jobs.json of an earlier regvggt job"),
])
def test_refused_before_anything_is_written(tmp_path, capsys, ckpt, case, message):
    a, b = _images(tmp_path / "a", 1), _images(tmp_path / "b", 1)
    out = tmp_path / "out"
    args = {"twice": [a, b, a], "empty list": [a, "@" + str(tmp_path / "e.txt")],
            "missing list": ["@" + str(tmp_path / "nope.txt")], "live view": [a, b, "--live-view", "0"],
            "foreign out": [a, b]}[case]
    (tmp_path / "e.txt").write_text("# nothing\n")
    if case == "foreign out":
        out.mkdir()
        (out / "notes.txt").write_text("mine")
    code, _, err = _reconstruct(capsys, ckpt, out, *args)
    assert code == 2 and message in err, err
    left = sorted(os.listdir(out)) if out.exists() else []
    assert left == (["notes.txt"] if case == "foreign out" else [])


def test_random_checkpoint_names_its_sizes(tmp_path, capsys):
    inp = _images(tmp_path / "a", 1)
    code, _, err = run_cli(capsys, "reconstruct", inp, "--checkpoint", "random", "--out", tmp_path / "o",
                           "--device", "cpu", "--image-size", "56")
    assert code == 0, err
    assert "weights of the tiny test sizes at 252-wide frames" in err and "--config sizes" not in err


# --------------------------------------------------------------------------- under torchrun


def _torchrun(cwd, ranks, *argv):
    return torchrun(ranks, "-m", "regvggt", "reconstruct", *argv, cwd=cwd)


def test_torchrun_two_ranks_three_inputs_equal_one_process(tmp_path, capsys):
    inputs = _inputs(tmp_path)
    flags = ["--checkpoint", "random", "--image-size", "56", "--device", "cpu"]  # CPU ranks, also beside a GPU
    code, _, err = run_cli(capsys, "reconstruct", *inputs, *flags, "--out", tmp_path / "one")
    assert code == 0, err
    err = _torchrun(tmp_path, 2, *inputs, *flags, "--out", tmp_path / "two")
    assert "job: 3/3 inputs done" in err
    jobs = _json(tmp_path / "two" / "jobs.json")
    # longest first: a (3 frames) on rank 0, then seq (2) and seq-2 (1) on rank 1, the less loaded
    assert {r["out"]: (r["rank"], r["status"]) for r in jobs["inputs"]} == \
        {"a": (0, "completed"), "seq": (1, "completed"), "seq-2": (1, "completed")}
    for name in ("a", "seq", "seq-2"):
        one, two = _poses(tmp_path / "one" / name / "poses_tum.txt"), _poses(tmp_path / "two" / name / "poses_tum.txt")
        assert one.shape == two.shape and len(one) > 0 and np.isfinite(one).all()
        np.testing.assert_allclose(two, one, atol=1e-6, rtol=0)
    # a rank died in seq: the rerun redoes that input only, on the ranks again
    run = _json(tmp_path / "two" / "seq" / "run.json")
    run["status"] = "running"
    (tmp_path / "two" / "seq" / "run.json").write_text(json.dumps(run))
    err = _torchrun(tmp_path, 2, *inputs, *flags, "--out", tmp_path / "two")
    assert "(2 completed earlier)" in err and "job: 3/3 inputs done" in err
    rows = {r["out"]: (r["skipped"], r["status"]) for r in _json(tmp_path / "two" / "jobs.json")["inputs"]}
    assert rows == {"a": (True, "completed"), "seq": (False, "completed"), "seq-2": (True, "completed")}
    np.testing.assert_allclose(_poses(tmp_path / "two" / "seq" / "poses_tum.txt"),
                               _poses(tmp_path / "one" / "seq" / "poses_tum.txt"), atol=1e-6, rtol=0)
