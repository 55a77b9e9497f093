"""The paper's evaluation of a network on batches: top-ranked grasp under the rectangle metric.

The category is the top label: where the model has a dense ``class_map`` (``(N, C, H, W)`` logits at the
grasp maps' resolution) the one at the top grasp's centre, else the image's ``class_logits``. A dense model's
category is also read pooled (:func:`pooled_category`): the class map's probabilities averaged over the
object's grasp region, weighted by the grasp quality map, so that one stray pixel under the top grasp
cannot name the object alone.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from service.geometry import is_correct
from service.readout import decode_grasps
from training.views import Batch


@torch.no_grad()
def predict(module: nn.Module, batches: Iterable[Batch]) -> Iterator[tuple[Batch, dict[str, np.ndarray]]]:
    """Eval-mode outputs of every batch as numpy."""
    module.eval()
    for b in batches:
        out = module(b.x)
        yield b, {k: v.float().numpy() for k, v in out.items()}


def top_category(out: dict[str, np.ndarray], i: int, top_grasp: np.ndarray | None, input_size: int) -> int | None:
    """Index of sample ``i``'s top category (module docstring); None when the model has no class output.

    ``top_grasp`` is ``[x, y, theta, h, w]`` in input pixels (None when no grasp was found: the class map
    is then pooled over the whole image).
    """
    if "class_map" in out:
        cmap = out["class_map"][i]
        if top_grasp is None:
            return int(np.argmax(cmap.mean(axis=(1, 2))))
        h, w = cmap.shape[1:]
        col = min(max(int(top_grasp[0] * w / input_size), 0), w - 1)
        row = min(max(int(top_grasp[1] * h / input_size), 0), h - 1)
        return int(np.argmax(cmap[:, row, col]))
    if "class_logits" in out:
        return int(np.argmax(out["class_logits"][i]))
    return None


def pooled_category(out: dict[str, np.ndarray], i: int) -> int | None:
    """Index of sample ``i``'s category pooled over its grasp region: ``softmax(class_map)`` averaged over the
    map, each pixel weighted by its grasp quality (channel 0 of the dense ``grasp`` maps, clipped at 0; a
    map with no positive quality is averaged evenly). None without a ``class_map``."""
    if "class_map" not in out:
        return None
    logits = out["class_map"][i].astype(np.float64)
    probs = np.exp(logits - logits.max(axis=0, keepdims=True))
    probs /= probs.sum(axis=0, keepdims=True)
    quality = np.clip(np.nan_to_num(out["grasp"][i][0].astype(np.float64)), 0.0, None)
    if quality.shape != probs.shape[1:] or quality.sum() <= 0:
        quality = np.ones(probs.shape[1:])
    return int(np.argmax((probs * quality).sum(axis=(1, 2))))


def evaluate(
    module: nn.Module, batches: Iterable[Batch], head: str, input_size: int, categories: Sequence[str]
) -> dict[str, Any]:
    """Rectangle metric on the top-ranked grasp, and classification accuracy where labels are known.

    Returns ``{"images", "grasp_accuracy", "class_accuracy" (None without labels or head),
    "correct" (per image, in order), "class_correct" (per image: None where the label or the head is
    missing), "pooled_class_correct" (the same for :func:`pooled_category`; None without a class map),
    "ms_per_image"}``.
    """
    correct: list[bool] = []
    class_correct: list[bool | None] = []
    pooled_correct: list[bool | None] = []
    t0 = time.perf_counter()
    for b, out in predict(module, batches):
        for i, gt in enumerate(b.corners):
            params, _ = decode_grasps(head, out["grasp"][i], input_size, top_k=1)
            correct.append(bool(len(gt)) and len(params) > 0 and is_correct(params[0], gt))
            lab = int(b.labels[i])
            top = top_category(out, i, params[0] if len(params) else None, input_size) if categories else None
            class_correct.append(None if top is None or lab < 0 else top == lab)
            pooled = pooled_category(out, i) if categories else None
            pooled_correct.append(None if pooled is None or lab < 0 else pooled == lab)
    cls_hits = [c for c in class_correct if c is not None]
    n = len(correct)
    return {
        "images": n,
        "grasp_accuracy": float(np.mean(correct)) if n else float("nan"),
        "class_accuracy": float(np.mean(cls_hits)) if cls_hits else None,
        "correct": correct,
        "class_correct": class_correct,
        "pooled_class_correct": pooled_correct,
        "ms_per_image": 1000 * (time.perf_counter() - t0) / max(n, 1),
    }
