"""The paper's tables from ``results.jsonl``: CSV, Markdown, and a PNG of each metric against sequence length.

Per (dataset, stride, length, policy) the metrics are averaged over the
sequences that finished (``ok``): a plain mean for camera pose and 3D
reconstruction, weighted by valid pixels for video depth (as CUT3R / TTT3R
average). A cell whose every sequence ran out of memory reads ``OOM``; a cell
averaged over fewer sequences than the dataset has (the others are shorter
than that length) is marked ``†``. The rows must all have one fingerprint
(:mod:`.results`): the tables never mix settings.

Every policy is given RegVGGT's total (``budget_total``); what it held is
``kv_tokens_max`` (the most over the sequences), its ratio to the total
(``held_ratio``: XStreamVGGT always keeps the first and the current frame, so
on short sequences it holds more) and the K/V bytes of that many rows
(``kv_gib``: rows x embed_dim x 2 (K and V) x the dtype's size).

Files: ``results.csv`` (every row), ``summary.csv`` (the averages),
``tables.md`` (one table per dataset and metric: policies x lengths; the memory
held; then the paper's tables), ``tables.tex`` (the paper's tables: LaTeX,
booktabs) and ``<dataset>_s<stride>.png``.
"""

from __future__ import annotations

import csv
import os
from collections import defaultdict

from ..errors import MissingExtra, warn
from .tasks import METRICS

__all__ = ["summarize", "write_tables", "paper_tables"]

_ITEMSIZE = {"float32": 4, "float16": 2, "bfloat16": 2, "float64": 8}


def _row_gib(row: dict, tokens: int) -> float | None:
    """GiB of ``tokens`` K/V rows per head summed over layers, from the row's model config and dtype."""
    settings = row.get("settings") or {}
    dim, size = (settings.get("config") or {}).get("embed_dim"), _ITEMSIZE.get(settings.get("dtype"))
    return None if dim is None or size is None else tokens * dim * 2 * size / 2**30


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
        held = [r for r in ok if r.get("kv_tokens_max") is not None]
        if held:
            top = max(held, key=lambda r: r["kv_tokens_max"])
            s["kv_tokens_max"] = top["kv_tokens_max"]
            s["held_ratio"] = max(r["kv_tokens_max"] / r["budget_total"] for r in held if r["budget_total"])
            gib = _row_gib(top, top["kv_tokens_max"])
            if gib is not None:
                s["kv_gib"] = gib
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
             "Every policy is given RegVGGT's total memory for the sequence (rows per head over all global layers, "
             "`budget_total`); what each held is in the memory tables (held / RegVGGT's total: a policy whose own "
             "rule keeps more, as XStreamVGGT's first and current frames on short sequences, shows it above 1). "
             "Means over the sequences of each dataset. A length longer than every sequence has no column.", "",
             _settings_line(settings), ""]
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
        lines += [f"## {dataset} (stride {stride}): memory held (K/V rows per head, all layers; × RegVGGT's total)",
                  "", "| policy | " + " | ".join(lengths) + " |", "|---|" + "---|" * len(lengths)]
        for p in policies:
            lines.append(f"| {p} | " + " | ".join(_held(cell.get((p, x))) for x in lengths) + " |")
        lines.append("")
    return "\n".join(lines)


def _held(s: dict | None) -> str:
    if s is None or "kv_tokens_max" not in s:
        return "–"
    return f"{s['kv_tokens_max']:,} ({s['held_ratio']:.2f}×)"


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
    paths = [os.path.join(out, n) for n in ("results.csv", "summary.csv", "tables.md", "tables.tex")]
    _write_csv(paths[0], [{k: v for k, v in r.items() if k != "settings"} for r in rows])
    _write_csv(paths[1], summary)
    with open(paths[2], "w", encoding="utf-8") as f:
        f.write(_markdown(summary, rows[0].get("settings") if rows else None) + "\n" + paper_tables(summary, "md"))
    with open(paths[3], "w", encoding="utf-8") as f:
        f.write(paper_tables(summary, "tex"))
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


# --------------------------------------------------------------------------- #
# The paper's layout: one table per task, a row per (length, policy), a column group per dataset
# --------------------------------------------------------------------------- #

_PAPER = {  # task -> caption, (result key, column title, LaTeX title, lower is better)
    "pose": ("Camera pose", [("ate", "ATE", "ATE", True), ("rpe_trans", "RPE-trans", "RPE-trans", True),
                             ("rpe_rot", "RPE-rot", "RPE-rot", True)]),
    "depth": ("Video depth (per-sequence scale)", [("abs_rel", "Abs Rel", "Abs Rel", True),
                                                   ("delta_1.25", "δ<1.25", "$\\delta<1.25$", False)]),
    "recon": ("3D reconstruction", [("acc", "Acc", "Acc", True), ("acc_med", "Acc med", "Acc med.", True),
                                    ("comp", "Comp", "Comp", True), ("comp_med", "Comp med", "Comp med.", True),
                                    ("nc", "NC", "NC", False), ("nc_med", "NC med", "NC med.", False)]),
}
_NAMES = {"regvggt": "RegVGGT", "xstream": "XStreamVGGT", "infinite": "InfiniteVGGT", "evict3r": "Evict3R",
          "regulated_evict3r": "Regulated Evict3R", "full": "StreamVGGT (full cache)"}


def _policy_name(label: str) -> str:
    name, _, rest = label.partition(":")
    return _NAMES.get(name, name) + (f" ({rest})" if rest else "")


def _tex(text: str) -> str:
    return text.replace("\\", "\\textbackslash{}").replace("_", "\\_").replace("&", "\\&").replace("%", "\\%")


def _memory(s: dict | None, tex: bool) -> str:
    if s is None or "kv_tokens_max" not in s:
        return "–" if not tex else "--"
    gib = f" / {s['kv_gib']:.2f} GiB" if "kv_gib" in s else ""
    return f"{s['kv_tokens_max']:,}{gib} / {s['held_ratio']:.2f}" + ("$\\times$" if tex else "×")


def paper_tables(summary: list[dict], fmt: str = "md") -> str:
    """The paper's tables of ``summary`` (``fmt`` ``md`` or ``tex``): per task, rows (length, policy), per
    dataset its metrics (3 decimals; the best bounded policy of each length in bold) and the memory each
    policy held: K/V rows per head summed over layers, their GiB, and their ratio to RegVGGT's total."""
    tex = fmt == "tex"
    from .datasets import DATASETS

    out = [] if tex else ["# The paper's tables", ""]
    for task, (caption, metrics) in _PAPER.items():
        ss = [s for s in summary if s["task"] == task]
        if not ss:
            continue
        groups = list(dict.fromkeys((s["dataset"], s["stride"]) for s in ss))
        lengths = sorted({s["length"] for s in ss}, key=_length_key)
        policies = list(dict.fromkeys(s["policy"] for s in ss))
        cell = {(s["dataset"], s["stride"], s["length"], s["policy"]): s for s in ss}

        def title(group):
            d = DATASETS.get(group[0])
            stride = "" if d is not None and d.stride == group[1] else f" (stride {group[1]})"
            return (d.title if d is not None else group[0]) + stride

        def best(group, length, key, lower):
            vals = [cell[(*group, length, p)][key] for p in policies
                    if p != "full" and key in cell.get((*group, length, p), {})]
            return (min(vals) if lower else max(vals)) if vals else None

        def value(group, length, policy, key, lower):
            s = cell.get((*group, length, policy))
            if s is None or key not in s:
                text = _cell(s, key)
                return text.replace("–", "--") if tex else text
            v = f"{s[key]:.3f}" + (("$^\\dagger$" if tex else "†") if s["sequences"] < s["of"] else "")
            if policy != "full" and s[key] == best(group, length, key, lower):
                v = f"\\textbf{{{v}}}" if tex else f"**{v}**"
            return v

        arrows = lambda lower: ("$\\downarrow$" if lower else "$\\uparrow$") if tex else ("↓" if lower else "↑")  # noqa
        heads = [(t_tex if tex else t) + " " + arrows(lower) for _, t, t_tex, lower in metrics] + ["Memory"]
        body = []
        for x in lengths:
            for i, p in enumerate(policies):
                row = [str(x) if i == 0 else "", _tex(_policy_name(p)) if tex else _policy_name(p)]
                for g in groups:
                    row += [value(g, x, p, key, lower) for key, _, _, lower in metrics]
                    row.append(_memory(cell.get((*g, x, p)), tex))
                body.append(row)
            body.append(None)  # a rule between lengths
        width = len(heads)
        if tex:
            out += ["\\begin{table*}[t]", "\\centering", "\\small",
                    f"\\caption{{{caption}: every policy at RegVGGT's total; Memory = K/V rows per head over all "
                    "global layers held / GiB / held $\\div$ RegVGGT's total.}",
                    "\\begin{tabular}{ll" + ("c" * width) * len(groups) + "}", "\\toprule",
                    " & & " + " & ".join(f"\\multicolumn{{{width}}}{{c}}{{{_tex(title(g))}}}" for g in groups)
                    + " \\\\",
                    "".join(f"\\cmidrule(lr){{{3 + k * width}-{2 + (k + 1) * width}}}" for k in range(len(groups))),
                    "Frames & Policy & " + " & ".join(heads * len(groups)) + " \\\\", "\\midrule"]
            for r in body[:-1]:
                out.append("\\midrule" if r is None else " & ".join(r) + " \\\\")
            out += ["\\bottomrule", "\\end{tabular}", "\\end{table*}", ""]
        else:
            out += [f"## {caption}", "",
                    "Every policy at RegVGGT's total; Memory = K/V rows per head over all global layers held / "
                    "GiB / held ÷ RegVGGT's total.", "",
                    "| frames | policy | " + " | ".join(f"{title(g)}: {h}" for g in groups for h in heads) + " |",
                    "|---|---|" + "---|" * (width * len(groups))]
            out += ["| " + " | ".join(r) + " |" for r in body if r is not None]
            out.append("")
    return "\n".join(out) + ("\n" if out else "")
