"""Training curves: ``metrics.jsonl`` read back, and every loss term and the validation accuracy as a PNG."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def plot_curves(history: Sequence[dict[str, Any]], path: Path) -> None:
    """Loss and validation accuracy against epochs, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [h["epoch"] for h in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    # Every loss term on its own curve: a term that does not fall is visible, not hidden in the sum.
    terms = sorted({k for h in history for k in h if k.startswith("train_") and k != "train_images_per_s"})
    for k in terms:
        a.plot(epochs, [h.get(k, float("nan")) for h in history], marker="o", label=k.removeprefix("train_"))
    a.set(xlabel="epoch", ylabel="training loss terms", yscale="log", title="loss")
    a.legend(fontsize=8)
    b.plot(epochs, [h.get("val_grasp_accuracy", float("nan")) for h in history], marker="o", label="grasp")
    if any(h.get("val_class_accuracy") is not None for h in history):
        b.plot(epochs, [h.get("val_class_accuracy") or float("nan") for h in history], marker="s", label="class")
    b.set(xlabel="epoch", ylabel="validation accuracy", ylim=(0, 1), title="rectangle metric (top-1)")
    b.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def read_history(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
