"""The results of an evaluation in ``--out``: one JSON line per (dataset, sequence, stride, length, policy).

Appended as each one is done (one whole line, flushed and fsynced), so an
interrupted run keeps what it finished and a later run with the same
``--out`` skips it. Every row carries the settings it was computed with
(``settings``: the weights' digest, retention, dtype, image size, ... — what
changes a number) and their hash (``fingerprint``); a store opened with other
settings than its rows' refuses to go on, so one ``--out`` never mixes them.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Optional

import torch

from ..errors import InputError, warn

__all__ = ["RESULTS_FILE", "ResultStore", "SettingsMismatch", "fingerprint", "result_key", "weights_digest"]

RESULTS_FILE = "results.jsonl"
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


class ResultStore:
    """``out/results.jsonl``: rows by key, all of one fingerprint; a later row of a key replaces an earlier one.

    Opening it repairs a last line cut short by an interrupted write (dropped with a warning; that result
    is run again). With ``settings``, rows of other settings raise :class:`SettingsMismatch` and nothing
    in ``out`` is changed.
    """

    def __init__(self, out: str, settings: Optional[dict] = None):
        self.path = os.path.join(out, RESULTS_FILE)
        # as read back from JSON (tuples as lists), so the rows it writes compare equal to those it reads
        self.settings = json.loads(json.dumps(settings, default=str)) if settings is not None else None
        self.fingerprint = fingerprint(settings) if settings is not None else None
        self.rows: dict[tuple, dict] = {}
        complete, torn = self._read()
        for row in self.rows.values():
            if settings is not None and row.get("fingerprint") != self.fingerprint:
                raise _mismatch(out, row.get("settings"), settings)
        os.makedirs(out, exist_ok=True)
        if torn:
            with open(self.path, "r+b") as f:
                f.truncate(complete)
                os.fsync(f.fileno())
            warn(f"{self.path}: dropped an incomplete last line (a write cut short: {torn!r:.60}); "
                 "that result will be run again")

    def _read(self) -> tuple[int, bytes]:
        """Load the complete lines -> (their length in bytes, the incomplete tail)."""
        if not os.path.isfile(self.path):
            return 0, b""
        with open(self.path, "rb") as f:
            data = f.read()
        end = data.rfind(b"\n") + 1
        for i, line in enumerate(data[:end].splitlines(), 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
                self.rows[result_key(row)] = row
            except (ValueError, KeyError, TypeError, AttributeError):
                warn(f"{self.path} line {i}: not a result row, skipped (that result will be run again)")
        return end, data[end:]

    def has(self, dataset: str, sequence: str, stride: int, length, policy: str) -> bool:
        return (dataset, sequence, int(stride), str(length), policy) in self.rows

    def add(self, row: dict) -> None:
        if self.settings is not None:
            row = {**row, "fingerprint": self.fingerprint, "settings": self.settings}
        self.rows[result_key(row)] = row
        line = (json.dumps(row, sort_keys=True) + "\n").encode("utf-8")
        with open(self.path, "ab") as f:  # one write of the whole line, on disk before the next row starts
            f.write(line)
            f.flush()
            os.fsync(f.fileno())

    def all(self) -> list[dict]:
        return list(self.rows.values())
