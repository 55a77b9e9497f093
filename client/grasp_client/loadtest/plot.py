"""The sweep plot: latency (p50, p99) against throughput, one point per level."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any


def plot_sweep(results: list[dict[str, Any]], path: Path) -> bool:
    """Latency (p50, p99) against throughput, one point per level; ``False`` when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    over = "rate" if results[0]["mode"] == "open" else "concurrency"
    tput = [r["throughput_rps"] for r in results]
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
    for key, style in (("p50", "o-"), ("p99", "s--")):
        lat = [(r["latency_ms"] or {}).get(key, math.nan) for r in results]
        ax.plot(tput, lat, style, label=key)
    for r, x in zip(results, tput, strict=True):
        y = (r["latency_ms"] or {}).get("p99", math.nan)
        ax.annotate(f"{over[0]}={r[over]:g}", (x, y), textcoords="offset points", xytext=(4, 6), fontsize=8)
    ax.set_xlabel("throughput (answered requests/s)")
    ax.set_ylabel("latency (ms)")
    ax.set_yscale("log")
    from matplotlib.ticker import FuncFormatter

    plain = FuncFormatter(lambda v, _pos: f"{v:g}")  # 20, 50, 100 rather than 2x10^1
    ax.yaxis.set_major_formatter(plain)
    ax.yaxis.set_minor_formatter(plain)
    ax.tick_params(axis="y", which="minor", labelsize=7)
    ax.set_title(f"{results[0]['target']} {results[0]['transport']}: latency vs throughput ({over} sweep)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return True
