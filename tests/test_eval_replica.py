"""``regvggt eval make-replica``: a synthetic dataset in each layout, which ``regvggt eval run`` reads end to end."""

import json
import os
import re
import shlex

import pytest

from regvggt.app.cli.main import main
from regvggt.app.evaluation import DATASETS, open_dataset
from regvggt.app.evaluation.replica import REPLICAS, make_replica

pytest.importorskip("PIL.Image")

DOCS = os.path.join(os.path.dirname(__file__), "..", "docs", "evaluation.md")

# dataset -> (sequences, frames of the first at its stride) of the default replica
EXPECTED = {"tum": (1, 8), "scannet": (1, 4), "7scenes": (2, 4), "nrgbd": (1, 4), "bonn": (5, 4)}


def test_every_dataset_has_a_replica():
    assert set(REPLICAS) == set(DATASETS) == set(EXPECTED)


@pytest.mark.parametrize("dataset", sorted(EXPECTED))
def test_replica_is_read_as_the_dataset(tmp_path, dataset):
    ds = open_dataset(dataset, make_replica(dataset, str(tmp_path / dataset)))
    seq = next(iter(ds.sequences()))
    assert (len(ds.sequence_names), len(seq)) == EXPECTED[dataset]
    assert all(os.path.isfile(f.image) for f in seq.frames)


def _documented_commands(dataset: str, root) -> list[list[str]]:
    """The commands of the docs' "Try it without the datasets" loop, for one dataset, paths under ``root``."""
    text = open(DOCS, encoding="utf-8").read()
    section = text.split("## Try it without the datasets", 1)[1].split("\n## ", 1)[0]
    lines = [ln.strip() for ln in section.splitlines() if ln.strip().startswith("regvggt eval ")]
    assert [ln.split()[2] for ln in lines] == ["make-replica", "run"], lines
    argv = [shlex.split(ln.replace("$d", dataset)) for ln in lines]
    return [[a if not re.match(r"(replica|results)/", a) else str(root / a) for a in cmd[1:]] for cmd in argv]


# a video-depth row's scale & shift fit and a 3D-reconstruction row's ICP take seconds each: fewer rows there
FEWER = {"bonn": ["--policies", "regvggt"], "7scenes": ["--policies", "regvggt", "--sequences", "chess/seq-01"]}


@pytest.mark.parametrize("dataset", sorted(EXPECTED))
def test_documented_commands_run(tmp_path, capsys, dataset):
    make, run = _documented_commands(dataset, tmp_path)
    assert main(make) == 0, capsys.readouterr().err
    assert main(run + ["--device", "cpu"] + FEWER.get(dataset, [])) == 0, capsys.readouterr().err
    out = tmp_path / "results" / f"replica-{dataset}"
    rows = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert rows and all(r["status"] == "ok" for r in rows)
    policies = {"regvggt"} if dataset in FEWER else {"regvggt", "xstream", "infinite", "evict3r", "full"}
    sequences = 1 if dataset == "7scenes" else EXPECTED[dataset][0]
    assert {r["policy"] for r in rows} == policies and len(rows) == len(policies) * sequences
    assert (out / "tables.md").is_file()


def test_make_replica_refusals(tmp_path, capsys):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    assert main(["eval", "make-replica", "tum", str(tmp_path / "full")]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["eval", "make-replica", "bonn", str(tmp_path / "b"), "--frames", "30"]) == 2
    err = capsys.readouterr().err
    assert "--frames" in err and "at least 31" in err and "got 30" in err
    assert main(["eval", "make-replica", "tum", str(tmp_path / "t"), "--frames", "3"]) == 0
    assert len(next(iter(open_dataset("tum", str(tmp_path / "t")).sequences()))) == 3
