"""``eval run`` resuming: rows fingerprinted by their settings, a torn last line repaired, lengths longer than
a sequence left out, and a retention suggestion that keeps a token."""

import json
import os
import re

import pytest
import torch

import regvggt
from regvggt.app.cli.main import main
from regvggt.app.errors import InputError
from regvggt.app.evaluation import open_dataset, run_evaluation, write_tables
from regvggt.memory.policy import least_retention
from regvggt.app.evaluation.replica import make_scannet, make_tum
from regvggt.memory.policy import retained_per_frame
from regvggt.model.config import StreamVGGTConfig

pytest.importorskip("PIL.Image")


def _model(seed):
    torch.manual_seed(seed)
    return regvggt.StreamVGGT.from_config(StreamVGGTConfig.tiny())


@pytest.fixture(scope="module")
def tiny(one_thread):
    return _model(0)


@pytest.fixture
def steps(monkeypatch):
    from regvggt.model.streamvggt import StreamSession

    count = []
    real = StreamSession.step
    monkeypatch.setattr(StreamSession, "step", lambda self, *a, **k: count.append(1) or real(self, *a, **k))
    return count


def _lines(out):
    return (out / "results.jsonl").read_text().splitlines()


def test_resume_refuses_rows_of_other_settings(tmp_path, tiny, steps):
    ds = open_dataset("tum", make_tum(tmp_path / "tum", n=4))
    out = tmp_path / "out"
    kw = dict(policies=["regvggt"], lengths=[3], retention=0.6, progress=False)
    (row,) = run_evaluation(tiny, ds, str(out), **kw)
    assert row["settings"]["retention"] == 0.6 and row["fingerprint"]
    before = {p: (out / p).read_bytes() for p in ("results.jsonl", "tables.md")}
    changes = [(dict(retention=0.5), "retention 0.6 there, 0.5 now"),
               (dict(dtype=torch.float64), "dtype float32 there, float64 now"),
               (dict(image_size=70), "image_size 56 there, 70 now"),
               (dict(model=_model(1)), "weights ")]
    for change, said in changes:
        steps.clear()
        args = {**kw, **change}
        with pytest.raises(InputError, match="choose another --out") as e:
            run_evaluation(args.pop("model", tiny), ds, str(out), **args)
        assert said in str(e.value) and not steps
        assert {p: (out / p).read_bytes() for p in before} == before  # nothing in --out touched
    # the same settings resume, also with a new length; one fingerprint throughout
    rows = run_evaluation(tiny, ds, str(out), **{**kw, "lengths": [3, 4]})
    assert sorted(r["length"] for r in rows) == [3, 4] and len({r["fingerprint"] for r in rows}) == 1


def test_resume_refuses_rows_without_settings(tmp_path, tiny, steps):
    ds = open_dataset("tum", make_tum(tmp_path / "tum", n=4))
    out = tmp_path / "out"
    (row,) = run_evaluation(tiny, ds, str(out), policies=["regvggt"], lengths=[3], retention=0.6, progress=False)
    legacy = {k: v for k, v in row.items() if k not in ("settings", "fingerprint")}
    (out / "results.jsonl").write_text(json.dumps(legacy) + "\n")
    steps.clear()
    with pytest.raises(InputError, match="without their settings"):
        run_evaluation(tiny, ds, str(out), policies=["regvggt"], lengths=[3, 4], retention=0.6, progress=False)
    assert not steps
    with pytest.raises(ValueError, match="one setting"):
        write_tables(str(tmp_path / "t"), [row, legacy])


def test_cli_resume_names_the_differing_setting(tmp_path, capsys):
    root = make_scannet(tmp_path / "sn", n=9)
    out = tmp_path / "out"
    args = ["eval", "run", "scannet", str(root), "--checkpoint", "random", "--out", str(out), "--lengths", "3",
            "--policies", "regvggt", "--device", "cpu", "--retention", "0.2"]
    assert main(args) == 0, capsys.readouterr().err
    capsys.readouterr()
    assert main(args[:-1] + ["0.3"]) == 2
    err = capsys.readouterr().err
    assert "regvggt: error:" in err and "retention 0.2 there, 0.3 now" in err and "--out" in err
    ckpt = tmp_path / "other.pth"
    other = _model(3)
    torch.save({"model": other.state_dict(), "config": other.config.to_dict()}, ckpt)
    assert main(args[:5] + [str(ckpt)] + args[6:]) == 2
    err = capsys.readouterr().err
    assert "weights" in err and "random (seed 0) there" in err and str(ckpt) in err
    assert len(_lines(out)) == 1


def test_torn_last_line_is_dropped_and_redone(tmp_path, tiny, monkeypatch, capsys):
    ds = open_dataset("tum", make_tum(tmp_path / "tum", n=4))
    out = tmp_path / "out"
    kw = dict(policies=["regvggt"], lengths=[3, 4], retention=0.6, progress=False)
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: synced.append(fd) or real_fsync(fd))
    run_evaluation(tiny, ds, str(out), **kw)
    synced_first = len(synced)
    first, second = _lines(out)
    (out / "results.jsonl").write_text(first + "\n" + second[: len(second) // 2])  # killed mid-write
    capsys.readouterr()
    rows = run_evaluation(tiny, ds, str(out), **kw)
    assert "dropped an incomplete last line" in capsys.readouterr().err
    lines = _lines(out)
    assert len(lines) == 2 and lines[0] == first
    assert sorted(json.loads(x)["length"] for x in lines) == [3, 4] and len(rows) == 2
    assert synced_first == 2  # each row on disk as it is written


def test_lengths_longer_than_the_sequence_have_no_rows(tmp_path, tiny, steps):
    root = tmp_path / "tum"
    make_tum(root, names=("long_seq",), n=7)
    make_tum(root, names=("short_seq",), n=4)
    ds = open_dataset("tum", str(root))
    out = tmp_path / "out"
    rows = run_evaluation(tiny, ds, str(out), policies=["regvggt", "xstream"], lengths=[4, 7, 50, 1000, "all"],
                          retention=0.6, progress=False)
    got = {(r["sequence"], r["policy"], r["length"]) for r in rows}
    want = {(s, p, x) for p in ("regvggt", "xstream") for s, xs in (("long_seq", (4, 7, "all")),
                                                                     ("short_seq", (4, "all"))) for x in xs}
    assert got == want and all(r["status"] == "ok" for r in rows)
    # regvggt once per sequence; xstream at 4 and 7 (7 and 'all' are one run) and at 4 for the short one
    assert len(steps) == (7 + 4) + (4 + 7) + 4
    md = (out / "tables.md").read_text()
    assert "| policy | 4 | 7 | all |" in md and "50" not in md.split("\n## ")[1]
    assert re.search(r"\| regvggt \| [0-9.]+ \| [0-9.]+† \| [0-9.]+ \|", md)
    assert "† mean over fewer than the 2 sequences" in md


def test_least_retention_keeps_a_token():
    for n in list(range(1, 3000)) + [1041, 10410, 37 * 41]:
        r = least_retention(n)
        assert retained_per_frame(r, n) >= 1 and r <= 1.001 / n, n
    assert least_retention(17) == 0.05883  # 1/17 = 0.0588235..., and 0.05882 keeps none of 17


def test_cli_suggests_a_retention_that_keeps_a_token(tmp_path, capsys):
    root = make_scannet(tmp_path / "sn", n=6)
    args = ["eval", "run", "scannet", str(root), "--checkpoint", "random", "--out", str(tmp_path / "out"),
            "--lengths", "2", "--policies", "regvggt", "--device", "cpu"]  # default retention 0.01: 0 of 17
    assert main(args) == 0
    hints = [ln for ln in capsys.readouterr().err.splitlines() if "keeps one" in ln]
    suggested = [float(x) for ln in hints for x in re.findall(r"\b0\.\d+", ln) if float(x) != 0.01]
    assert suggested and all(retained_per_frame(r, 17) >= 1 for r in suggested), hints
