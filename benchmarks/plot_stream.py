"""Plot a streaming benchmark CSV: latency and memory against frame index, one line per policy.

    python benchmarks/plot_stream.py benchmarks/out/stream.csv [--png benchmarks/out/stream.png]

Reads the rows ``bench_stream.py`` writes (policy, frame, latency_ms,
max_allocated_mib, kv_mib, other_mib, status); frames that did not run (out of memory,
time cap) end their policy's line and are marked.
"""

from __future__ import annotations

import argparse
import csv
from collections import defaultdict
from pathlib import Path


def load(path: Path) -> dict[str, dict[str, list]]:
    """-> {policy: {"frame": [...], "latency_ms": [...], "max_allocated_mib": [...], "kv_mib": [...], "end": str}}"""
    series: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    with path.open() as fh:
        for row in csv.DictReader(fh):
            s = series[row["policy"]]
            if row.get("latency_ms"):
                s["frame"].append(int(row["frame"]))
                for key in ("latency_ms", "max_allocated_mib", "kv_mib", "other_mib"):
                    s[key].append(float(row[key]) if row.get(key) else float("nan"))
            elif row.get("status"):
                s["end"] = f"{row['status']} @ {row['frame']}"
    return series


def plot(series, png: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(21, 4.2))
    panels = (("latency_ms", "latency per frame (ms)"), ("max_allocated_mib", "peak GPU memory (MiB)"),
              ("kv_mib", "KV memory allocated (MiB)"), ("other_mib", "allocated beyond the KV memory (MiB)"))
    for ax, (key, label) in zip(axes, panels):
        for policy, s in series.items():
            end = s.get("end")
            ax.plot(s["frame"], s[key], label=policy + (f" ({end})" if end else ""))
        ax.set_title(label)
        ax.set_xlabel("frame")
        ax.set_xscale("log")  # frames 1..10,000 beside a policy that stops near 400
        ax.grid(alpha=0.3)
    axes[0].set_yscale("log")  # the first frame (compiles) and the capture frame sit far above the rest
    axes[0].legend()
    fig.suptitle(title)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("csv", type=Path)
    ap.add_argument("--png", type=Path, default=None, help="default: beside the CSV, .png")
    ap.add_argument("--title", default="StreamVGGT streaming, random weights, 518x392")
    args = ap.parse_args(argv)
    series = load(args.csv)
    if not series:
        print(f"plot_stream: no rows in {args.csv}")
        return 1
    png = args.png or args.csv.with_suffix(".png")
    plot(series, png, args.title)
    print(f"plot_stream: wrote {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
