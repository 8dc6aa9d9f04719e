"""The results of an evaluation in ``--out``: one JSON line per (dataset, sequence, stride, length, policy).

Appended as each one is done (one whole line, flushed and fsynced), so an
interrupted run keeps what it finished and a later run with the same
``--out`` skips it. Each rank of a ``torchrun`` job appends to its own file
(``results.rank<r>.jsonl``, one writer per file); :func:`merge_results` folds
them into ``results.jsonl``, and :func:`read_results` reads them all. Every
row carries the settings it was computed with (``settings``: the weights'
digest, retention, dtype, image size, ... — what changes a number) and their hash (``fingerprint``); a store opened with other
settings than its rows' refuses to go on, so one ``--out`` never mixes them.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from typing import Iterable, Optional

import torch

from ..errors import InputError, warn
from ..writers import atomic_open

__all__ = ["RESULTS_FILE", "ResultStore", "SettingsMismatch", "fingerprint", "merge_results", "part_file",
           "part_paths", "read_results", "result_key", "weights_digest"]

RESULTS_FILE = "results.jsonl"
_PART = re.compile(r"results\.rank(\d+)\.jsonl")
_SAMPLES = 4096  # elements read per tensor for the weights' digest
_DISPLAY_ONLY = ("checkpoint",)  # shown beside the settings, not compared: a moved file is the same weights


class SettingsMismatch(InputError):
    """``--out`` holds rows computed with other settings."""


def result_key(row: dict) -> tuple:
    return (row["dataset"], row["sequence"], int(row["stride"]), str(row["length"]), row["policy"])


def weights_digest(model: torch.nn.Module) -> str:
    """A hash of the model's weights: names, shapes and up to 4096 evenly spaced values of each tensor.

    Values are read as bfloat16, so the digest is the same after a bfloat16 stream has cast the weights
    in place, and on any device; a different checkpoint changes the sampled values of nearly every tensor.
    """
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        h.update(f"{name}:{tuple(t.shape)};".encode())
        flat = t.detach().reshape(-1)
        sample = flat[:: max(1, flat.numel() // _SAMPLES)][:_SAMPLES]
        if sample.is_floating_point():
            sample = sample.to(torch.bfloat16).view(torch.int16)
        h.update(sample.cpu().numpy().tobytes())
    return h.hexdigest()[:16]


def fingerprint(settings: dict) -> str:
    """The hash of the settings that change a number (``checkpoint``, a label, left out)."""
    compared = {k: v for k, v in settings.items() if k not in _DISPLAY_ONLY}
    return hashlib.sha256(json.dumps(compared, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(old) | set(new)):
        if k in _DISPLAY_ONLY:
            continue
        a, b = old.get(k, "unset"), new.get(k, "unset")
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k} {a} there, {b} now")
    return out


def _mismatch(out: str, old: Optional[dict], new: dict) -> SettingsMismatch:
    if old is None:
        what = "results written without their settings (by an older regvggt)"
    else:
        diff = _differences(old, new)
        if "weights" in (d.split(" ")[0] for d in diff):
            diff.append(f"(checkpoint {old.get('checkpoint', '?')} there, {new.get('checkpoint', '?')} now)")
        what = "results of other settings: " + "; ".join(diff or [f"fingerprint {fingerprint(old)}"])
    return SettingsMismatch(f"--out {out} holds {what}. Its tables must come from one setting: choose another "
                            f"--out (or move {os.path.join(out, RESULTS_FILE)} away to start over)")


def part_file(rank: int) -> str:
    """The file rank ``rank`` of a job appends its rows to."""
    return f"results.rank{rank}.jsonl"


def part_paths(out: str) -> list[str]:
    """The ranks' files in ``out``, by rank (also those of a job of more ranks than this one)."""
    names = [n for n in os.listdir(out) if _PART.fullmatch(n)] if os.path.isdir(out) else []
    return [os.path.join(out, n) for n in sorted(names, key=lambda n: int(_PART.fullmatch(n).group(1)))]


def _read(path: str, rows: dict, quiet: bool = False) -> tuple[int, bytes]:
    """Load the complete lines of ``path`` into ``rows`` -> (their length in bytes, the incomplete tail)."""
    if not os.path.isfile(path):
        return 0, b""
    with open(path, "rb") as f:
        data = f.read()
    end = data.rfind(b"\n") + 1
    for i, line in enumerate(data[:end].splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            rows[result_key(row)] = row
        except (ValueError, KeyError, TypeError, AttributeError):
            if not quiet:
                warn(f"{path} line {i}: not a result row, skipped (that result will be run again)")
    return end, data[end:]


def _line(row: dict) -> bytes:
    # keys in the row's own order, so a row read back (and its table columns) is the row as written
    return (json.dumps(row) + "\n").encode("utf-8")


def _check(out: str, rows: dict, settings: Optional[dict]) -> None:
    if settings is None:
        return
    fp = fingerprint(settings)
    for row in rows.values():
        if row.get("fingerprint") != fp:
            raise _mismatch(out, row.get("settings"), settings)


def _dropped(path: str, torn: bytes) -> None:
    warn(f"{path}: dropped an incomplete last line (a write cut short: {torn!r:.60}); that result will be run again")


def read_results(out: str, settings: Optional[dict] = None, quiet: bool = False) -> dict[tuple, dict]:
    """Every row in ``out``: ``results.jsonl`` then each rank's file, by key; nothing is changed.

    A last line cut short (or being written by a running rank) is left out. With ``settings``, rows of
    other settings raise :class:`SettingsMismatch`.
    """
    rows: dict[tuple, dict] = {}
    for path in [os.path.join(out, RESULTS_FILE)] + part_paths(out):
        _read(path, rows, quiet)
    _check(out, rows, settings)
    return rows


def merge_results(out: str, settings: Optional[dict] = None, order: Iterable[tuple] = ()) -> list[dict]:
    """Fold the ranks' files into ``results.jsonl`` (replaced atomically), then delete them -> every row.

    The rows of ``order``'s keys (one dataset's, in the order one process computes them) come last, in that
    order, whichever file and run they come from; the others keep theirs. Nothing changes when a row is of
    other settings (:class:`SettingsMismatch`) or when there is no rank's file.
    """
    path, parts = os.path.join(out, RESULTS_FILE), part_paths(out)
    rows: dict[tuple, dict] = {}
    torn = [(p, _read(p, rows)[1]) for p in [path] + parts]
    _check(out, rows, settings)
    if not parts:
        return list(rows.values())
    for p, tail in torn:
        if tail:
            _dropped(p, tail)
    rank = {k: i for i, k in enumerate(order)}
    rows = {k: rows[k] for k in sorted(rows, key=lambda k: (k in rank, rank.get(k, 0)))}
    with atomic_open(path, "wb", fsync=True) as f:  # a kill from here on leaves the same rows in both files
        f.write(b"".join(_line(r) for r in rows.values()))
    dir_fd = os.open(out, os.O_RDONLY)
    try:
        os.fsync(dir_fd)  # the rename on disk before the ranks' files go
    finally:
        os.close(dir_fd)
    for p in parts:
        os.remove(p)
    return list(rows.values())


class ResultStore:
    """``out/results.jsonl`` (or another file of ``out``, ``name``): rows by key, all of one fingerprint;
    a later row of a key replaces an earlier one.

    Opening it repairs a last line cut short by an interrupted write (dropped with a warning; that result
    is run again). With ``settings``, rows of other settings raise :class:`SettingsMismatch` and nothing
    in ``out`` is changed.
    """

    def __init__(self, out: str, settings: Optional[dict] = None, name: str = RESULTS_FILE):
        self.path = os.path.join(out, name)
        # as read back from JSON (tuples as lists), so the rows it writes compare equal to those it reads
        self.settings = json.loads(json.dumps(settings, default=str)) if settings is not None else None
        self.fingerprint = fingerprint(settings) if settings is not None else None
        self.rows: dict[tuple, dict] = {}
        complete, torn = _read(self.path, self.rows)
        _check(out, self.rows, settings)
        os.makedirs(out, exist_ok=True)
        if torn:
            with open(self.path, "r+b") as f:
                f.truncate(complete)
                os.fsync(f.fileno())
            _dropped(self.path, torn)

    def has(self, dataset: str, sequence: str, stride: int, length, policy: str) -> bool:
        return (dataset, sequence, int(stride), str(length), policy) in self.rows

    def add(self, row: dict) -> None:
        if self.settings is not None:
            row = {**row, "fingerprint": self.fingerprint, "settings": self.settings}
        self.rows[result_key(row)] = row
        line = _line(row)
        with open(self.path, "ab") as f:  # one write of the whole line, on disk before the next row starts
            f.write(line)
            f.flush()
            os.fsync(f.fileno())

    def all(self) -> list[dict]:
        return list(self.rows.values())
