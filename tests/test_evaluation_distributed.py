"""``eval run`` under ``torchrun``: the items split over the ranks (gloo on the CPU), each rank's rows in its own
file, merged by rank 0 into what one process writes; a killed job resumed without redoing its finished rows."""

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from regvggt.app.evaluation.distributed import assign
from regvggt.app.evaluation.replica import make_tum
from regvggt.app.evaluation.results import SettingsMismatch, merge_results, part_paths, read_results

pytest.importorskip("PIL.Image")

TIMING = ("fps", "peak_gpu_mib")
ENV = dict(os.environ, OMP_NUM_THREADS="1", TRITON_INTERPRET=os.environ.get("TRITON_INTERPRET", "1"))
TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone"]


def _args(root, out, policies, lengths):
    return ["-m", "regvggt", "eval", "run", "tum", str(root), "--checkpoint", "random", "--out", str(out),
            "--lengths", lengths, "--policies", policies, "--device", "cpu", "--retention", "0.2"]


def _run(cmd):
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=ENV)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc.stderr


def _single(root, out, policies, lengths):
    return _run([sys.executable] + _args(root, out, policies, lengths))


def _job(root, out, policies, lengths, ranks=2):
    return _run(TORCHRUN + ["--nproc-per-node", str(ranks)] + _args(root, out, policies, lengths))


def _rows(out):
    return [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]


def _assert_same_as_single(out, single):
    """The merged results are one process's, bar timing; its tables are the same bytes; no rank's file is left."""
    strip = lambda rows: [{k: v for k, v in r.items() if k not in TIMING} for r in rows]  # noqa: E731
    assert strip(_rows(out)) == strip(_rows(single))
    for name in ("tables.md", "tables.tex", "summary.csv"):
        assert (out / name).read_bytes() == (single / name).read_bytes(), name
    assert not part_paths(str(out)) and not (out / "results.jsonl.tmp").exists()


def _job_lines(err):
    return re.findall(r"^regvggt: job: (\d+)/(\d+) items done$", err, re.M)


@pytest.fixture(scope="module")
def six(tmp_path_factory):
    """3 sequences x 2 policies (6 items) and one process's results of them."""
    d = tmp_path_factory.mktemp("six")
    root = make_tum(d / "tum", names=("seq_a", "seq_b", "seq_c"), n=8)
    _single(root, d / "single", "regvggt,xstream", "4,8")
    return root, d / "single"


# --------------------------------------------------------------------------- #
# The split and the merge, without processes
# --------------------------------------------------------------------------- #

def test_assign_longest_first_to_the_least_loaded():
    costs, keys = [2, 9, 4, 4, 7, 3], list("abcdef")
    split = assign(costs, keys, 2)
    assert split == [[1, 3, 0], [4, 2, 5]]  # 9 | 7 | 4 (c before d) | 4 | 3 | 2
    assert [sum(costs[i] for i in s) for s in split] == [15, 14]
    assert assign(costs, keys, 2) == split and sorted(sum(split, [])) == list(range(6))
    more = assign([5, 1], ["x", "y"], 4)  # more ranks than items: the others have none
    assert more == [[0], [1], [], []]
    assert assign([], [], 3) == [[], [], []]


def _row(seq, length, fp="f1"):
    return {"dataset": "tum", "sequence": seq, "stride": 1, "length": length, "policy": "regvggt",
            "status": "ok", "fingerprint": fp, "settings": {"retention": 0.2}}


def test_merge_results_orders_repairs_and_refuses(tmp_path, capsys):
    from regvggt.app.evaluation.results import fingerprint

    fp = fingerprint({"retention": 0.2})
    line = lambda r: json.dumps(r) + "\n"  # noqa: E731
    (tmp_path / "results.jsonl").write_text(line(_row("a", 3, fp)))
    (tmp_path / "results.rank0.jsonl").write_text(line(_row("c", 3, fp)) + line(_row("b", 4, fp)))
    (tmp_path / "results.rank1.jsonl").write_text(line(_row("b", 3, fp)) + line(_row("d", 3, fp))[:20])  # torn
    (tmp_path / "results.rank5.jsonl").write_text(line(_row("e", 3, fp)))  # of a larger job
    key = lambda s, n: ("tum", s, 1, str(n), "regvggt")  # noqa: E731
    assert len(read_results(str(tmp_path), {"retention": 0.2})) == 5
    rows = merge_results(str(tmp_path), {"retention": 0.2}, order=[key("b", 3), key("b", 4), key("c", 3)])
    assert [(r["sequence"], r["length"]) for r in rows] == [("a", 3), ("e", 3), ("b", 3), ("b", 4), ("c", 3)]
    assert "dropped an incomplete last line" in capsys.readouterr().err
    assert not part_paths(str(tmp_path)) and (tmp_path / "results.jsonl").read_text() == "".join(map(line, rows))
    # a rank's row of other settings: nothing changes
    (tmp_path / "results.rank0.jsonl").write_text(line(_row("z", 3, "other")))
    before = (tmp_path / "results.jsonl").read_bytes()
    with pytest.raises(SettingsMismatch):
        merge_results(str(tmp_path), {"retention": 0.2})
    assert (tmp_path / "results.jsonl").read_bytes() == before and len(part_paths(str(tmp_path))) == 1


# --------------------------------------------------------------------------- #
# torchrun, 2 CPU ranks
# --------------------------------------------------------------------------- #

def test_two_ranks_equal_one_process(tmp_path, six):
    root, single = six
    err = _job(root, tmp_path / "out", "regvggt,xstream", "4,8")
    _assert_same_as_single(tmp_path / "out", single)
    jobs = _job_lines(err)
    assert len(jobs) > 1 and all(y == "6" for _, y in jobs) and jobs[-1][0] == "6"  # every rank's rows counted
    assert "[rank 1] regvggt: warning: --checkpoint random" in err  # rank 1: prefixed warnings, no information
    assert not [ln for ln in err.splitlines() if ln.startswith("[rank 1] regvggt: ") and ": warning:" not in ln]


def _children(pid):
    out = []
    for d in os.listdir("/proc"):
        try:
            with open(f"/proc/{d}/stat") as f:
                if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d))
        except (OSError, ValueError, IndexError):
            pass
    return out


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="finds torchrun's workers in /proc")
def test_killed_job_resumes_without_redoing_rows(tmp_path, six):
    root, single = six
    out = tmp_path / "out"
    cmd = TORCHRUN + ["--nproc-per-node", "2"] + _args(root, out, "regvggt,xstream", "4,8")
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 240
        while not any(b"\n" in open(p, "rb").read() for p in part_paths(str(out))):
            assert proc.poll() is None and time.monotonic() < deadline, "no row before the job ended"
            time.sleep(0.01)
    finally:
        workers = _children(proc.pid)  # torchrun starts each worker in a session of its own
        os.killpg(proc.pid, signal.SIGKILL)
        for w in workers:
            os.killpg(w, signal.SIGKILL)
        proc.wait()
    kept = [ln for p in part_paths(str(out)) for ln in open(p, "rb").read().splitlines(keepends=True)
            if ln.endswith(b"\n")]
    done = {(r["sequence"], r["policy"], str(r["length"])) for r in map(json.loads, kept)}
    want = {(s, p, x) for s in ("seq_a", "seq_b", "seq_c") for p in ("regvggt", "xstream") for x in ("4", "8")}
    assert done and done < want, "the job was not cut short"
    missing_items = {(s, p) for s, p, _ in want - done}

    err = _job(root, out, "regvggt,xstream", "4,8")
    jobs = _job_lines(err)
    assert jobs and all(int(y) == len(missing_items) for _, y in jobs)  # only the unfinished items ran
    lines = (out / "results.jsonl").read_bytes().splitlines(keepends=True)
    assert all(ln in lines for ln in kept)  # the finished rows as they were written, timings included
    _assert_same_as_single(out, single)


def test_three_items_on_two_ranks(tmp_path):
    root = tmp_path / "tum"
    for name, n in (("seq_a", 3), ("seq_b", 6), ("seq_c", 4)):
        make_tum(root, names=(name,), n=n)
    _single(root, tmp_path / "single", "xstream", "all")
    err = _job(root, tmp_path / "out", "xstream", "all")
    _assert_same_as_single(tmp_path / "out", tmp_path / "single")
    # longest first: rank 0 streams seq_b (6 frames), rank 1 seq_c then seq_a (4 + 3); rank 0 says so after its
    # one item and at the end
    assert [y for _, y in _job_lines(err)] == ["3", "3"] and _job_lines(err)[-1][0] == "3"


def test_one_process_takes_over_a_jobs_rows(tmp_path, one_thread, monkeypatch):
    import torch

    import regvggt
    from regvggt.app.evaluation import open_dataset, run_evaluation
    from regvggt.model.config import StreamVGGTConfig
    from regvggt.model.streamvggt import StreamSession

    torch.manual_seed(0)
    model = regvggt.StreamVGGT.from_config(StreamVGGTConfig.tiny())
    ds = open_dataset("tum", make_tum(tmp_path / "tum", n=4))
    out = tmp_path / "out"
    kw = dict(policies=["regvggt"], lengths=[3, 4], retention=0.6, progress=False)
    run_evaluation(model, ds, str(out), **kw)
    written = (out / "results.jsonl").read_bytes()
    first, second = written.splitlines(keepends=True)
    (out / "results.jsonl").write_bytes(first)
    (out / "results.rank1.jsonl").write_bytes(second)  # a killed job's row
    steps = []
    real = StreamSession.step
    monkeypatch.setattr(StreamSession, "step", lambda self, *a, **k: steps.append(1) or real(self, *a, **k))
    assert len(run_evaluation(model, ds, str(out), **kw)) == 2
    assert not steps and not part_paths(str(out)) and (out / "results.jsonl").read_bytes() == written
