"""The paper's tables from ``results.jsonl``: CSV, Markdown, and a PNG of each metric against sequence length.

Per (dataset, stride, length, policy) the metrics are averaged over the
sequences that finished (``ok``): a plain mean for camera pose and 3D
reconstruction, weighted by valid pixels for video depth (as CUT3R / TTT3R
average). A cell whose every sequence ran out of memory reads ``OOM``; a cell
averaged over fewer sequences than the dataset has (the others are shorter
than that length) is marked ``†``. The rows must all have one fingerprint
(:mod:`.results`): the tables never mix settings.

Files: ``results.csv`` (every row), ``summary.csv`` (the averages),
``tables.md`` (one table per dataset and metric: policies x lengths) and
``<dataset>_s<stride>.png``.
"""

from __future__ import annotations

import csv
import os
from collections import defaultdict

from ..errors import MissingExtra, warn
from .tasks import METRICS

__all__ = ["summarize", "write_tables"]


def _length_key(x) -> tuple:
    return (1, 0) if str(x) == "all" else (0, int(x))


def summarize(rows: list[dict]) -> list[dict]:
    """Average rows over sequences -> one dict per (dataset, stride, length, policy), in a stable order."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["dataset"], int(r["stride"]), str(r["length"]), r["policy"])].append(r)
    policy_order: dict[str, int] = {}
    names: dict[tuple, set] = defaultdict(set)
    for r in rows:
        policy_order.setdefault(r["policy"], len(policy_order))
        names[(r["dataset"], int(r["stride"]))].add(r["sequence"])
    out = []
    for (dataset, stride, length, policy), rs in groups.items():
        task = rs[0]["task"]
        ok = [r for r in rs if r["status"] == "ok"]
        s = {"dataset": dataset, "task": task, "stride": stride, "length": length, "policy": policy,
             "sequences": len(rs), "of": len(names[(dataset, stride)]), "ok": len(ok),
             "oom": sum(r["status"] == "oom" for r in rs),
             "budget_total": round(sum(r["budget_total"] for r in rs) / len(rs), 1)}
        weights = [r.get("pixels", 1) if task == "depth" else 1 for r in ok]
        for key, _, _ in METRICS[task]:
            vals = [(r[key], w) for r, w in zip(ok, weights) if r.get(key) is not None]
            if vals:
                s[key] = sum(v * w for v, w in vals) / sum(w for _, w in vals)
        kv = [r["kv_tokens_max"] for r in ok if r.get("kv_tokens_max") is not None]
        if kv:
            s["kv_tokens_max"] = max(kv)
        out.append(s)
    out.sort(key=lambda s: (s["dataset"], s["stride"], _length_key(s["length"]), policy_order[s["policy"]]))
    return out


def _write_csv(path: str, rows: list[dict]) -> None:
    fields: list[str] = []
    for r in rows:
        fields += [k for k in r if k not in fields]
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


def _cell(s: dict | None, key: str) -> str:
    if s is None:
        return "–"
    if key in s:
        value = f"{s[key]:.4f}" if isinstance(s[key], float) else str(s[key])
        return value + ("†" if s["sequences"] < s["of"] else "")
    return "OOM" if s["oom"] and s["oom"] == s["sequences"] else "–"


def _settings_line(settings: dict | None) -> str:
    if not settings:
        return "Settings: not recorded."
    shown = {k: v for k, v in settings.items() if k != "config"}
    return "Settings: " + ", ".join(f"{k} `{v}`" for k, v in shown.items()) + "."


def _markdown(summary: list[dict], settings: dict | None = None) -> str:
    by_ds: dict[tuple, list[dict]] = defaultdict(list)
    for s in summary:
        by_ds[(s["dataset"], s["stride"])].append(s)
    lines = ["# Evaluation", "",
             "Every policy at RegVGGT's total memory for the sequence (rows per head over all global layers, "
             "`budget_total`); means over the sequences of each dataset. A length longer than every sequence "
             "has no column.", "", _settings_line(settings), ""]
    for (dataset, stride), ss in by_ds.items():
        lengths = sorted({s["length"] for s in ss}, key=_length_key)
        policies = list(dict.fromkeys(s["policy"] for s in ss))
        cell = {(s["policy"], s["length"]): s for s in ss}
        for key, title, lower in METRICS[ss[0]["task"]]:
            lines += [f"## {dataset} (stride {stride}): {title} {'↓' if lower else '↑'}", "",
                      "| policy | " + " | ".join(lengths) + " |", "|---|" + "---|" * len(lengths)]
            for p in policies:
                lines.append(f"| {p} | " + " | ".join(_cell(cell.get((p, x)), key) for x in lengths) + " |")
            if any(s["sequences"] < s["of"] for s in ss):
                lines += ["", f"† mean over fewer than the {ss[0]['of']} sequences: the others are shorter "
                              "than the length"]
            lines.append("")
    return "\n".join(lines)


def _plot(path: str, ss: list[dict]) -> None:
    from ..plots import require_matplotlib

    plt = require_matplotlib()
    metrics = METRICS[ss[0]["task"]]
    fig, axes = plt.subplots(1, len(metrics), figsize=(4 * len(metrics), 3.4), squeeze=False)
    lengths = sorted({s["length"] for s in ss}, key=_length_key)
    x_of = {x: i for i, x in enumerate(lengths)}
    for ax, (key, title, lower) in zip(axes[0], metrics):
        for p in dict.fromkeys(s["policy"] for s in ss):
            pts = [(x_of[s["length"]], s[key]) for s in ss if s["policy"] == p and key in s]
            if pts:
                ax.plot(*zip(*pts), marker="o", ms=3, lw=1.3, label=p)
        ax.set_xticks(range(len(lengths)), lengths, rotation=45, fontsize=7)
        ax.set_xlabel("sequence length (frames)")
        ax.set_title(f"{title} {'↓' if lower else '↑'}", fontsize=10)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{ss[0]['dataset']} (stride {ss[0]['stride']}), equal memory budget", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_tables(out: str, rows: list[dict]) -> list[str]:
    """Write the CSVs, the Markdown tables and the plots of ``rows`` into ``out``; -> the paths written."""
    prints = {r.get("fingerprint") for r in rows}
    if len(prints) > 1:
        raise ValueError(f"rows of {len(prints)} different settings (fingerprints "
                         f"{', '.join(sorted(map(str, prints)))}): tables are made of one setting's rows")
    os.makedirs(out, exist_ok=True)
    summary = summarize(rows)
    paths = [os.path.join(out, n) for n in ("results.csv", "summary.csv", "tables.md")]
    _write_csv(paths[0], [{k: v for k, v in r.items() if k != "settings"} for r in rows])
    _write_csv(paths[1], summary)
    with open(paths[2], "w", encoding="utf-8") as f:
        f.write(_markdown(summary, rows[0].get("settings") if rows else None) + "\n")
    by_ds: dict[tuple, list[dict]] = defaultdict(list)
    for s in summary:
        by_ds[(s["dataset"], s["stride"])].append(s)
    try:
        for (dataset, stride), ss in by_ds.items():
            path = os.path.join(out, f"{dataset}_s{stride}.png")
            _plot(path, ss)
            paths.append(path)
    except MissingExtra as e:  # the tables are written; only the plots need matplotlib
        warn(f"no plots: {e}")
    return paths
