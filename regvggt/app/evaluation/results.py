"""The results of an evaluation in ``--out``: one JSON line per (dataset, sequence, stride, length, policy).

Appended as each one is done, so an interrupted run keeps what it finished
and a later run with the same ``--out`` skips it.
"""

from __future__ import annotations

import json
import os

__all__ = ["RESULTS_FILE", "ResultStore", "result_key"]

RESULTS_FILE = "results.jsonl"


def result_key(row: dict) -> tuple:
    return (row["dataset"], row["sequence"], int(row["stride"]), str(row["length"]), row["policy"])


class ResultStore:
    """``out/results.jsonl``: rows by key; a later row of the same key replaces an earlier one."""

    def __init__(self, out: str):
        os.makedirs(out, exist_ok=True)
        self.path = os.path.join(out, RESULTS_FILE)
        self.rows: dict[tuple, dict] = {}
        if os.path.isfile(self.path):
            with open(self.path, encoding="utf-8") as f:
                for line in f:
                    try:
                        row = json.loads(line)
                        self.rows[result_key(row)] = row
                    except (ValueError, KeyError, TypeError):
                        continue  # a line cut short by an interrupted write

    def has(self, dataset: str, sequence: str, stride: int, length, policy: str) -> bool:
        return (dataset, sequence, int(stride), str(length), policy) in self.rows

    def add(self, row: dict) -> None:
        self.rows[result_key(row)] = row
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(row, sort_keys=True) + "\n")

    def all(self) -> list[dict]:
        return list(self.rows.values())
