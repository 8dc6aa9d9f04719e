"""The memory plot (``memory.png``, ``demo_memory.png``); matplotlib is imported only here, lazily."""

from __future__ import annotations

from .errors import MissingExtra


def require_matplotlib():
    try:
        import matplotlib

        matplotlib.use("Agg")  # files only, never a window
        import matplotlib.pyplot as plt
    except ImportError:
        raise MissingExtra("matplotlib", "plotting memory.png") from None
    return plt


def plot_memory(series: dict, path: str, title: str) -> None:
    """Plot per-frame KV tokens, KV MiB and latency of one or more runs to a PNG.

    Args:
        series: ``{label: {"frame": [...], "tokens": [...], "kv_mib": [...], "latency_ms": [...]}}``.
    """
    plt = require_matplotlib()
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    panels = [("tokens", "KV tokens per head (all global layers)"), ("kv_mib", "KV memory (MiB)"),
              ("latency_ms", "latency per frame (ms)")]
    for ax, (key, label) in zip(axes, panels):
        for name, s in series.items():
            if s.get(key):
                ax.plot(s["frame"], s[key], label=name, lw=1.5)
        ax.set_xlabel("frame")
        ax.set_ylim(bottom=0)  # from zero, so a flat curve does not look like growth
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    if len(series) > 1:
        axes[0].legend()
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    from .writers import atomic_open

    try:
        with atomic_open(path) as f:  # a kill mid-write leaves the old plot or none
            fig.savefig(f, format="png", dpi=110)
    finally:
        plt.close(fig)
