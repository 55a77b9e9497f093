"""Decoding of every head's raw output into ranked grasps (numpy only; shared by training and serving).

Output conventions of the models (the ONNX outputs carry the same names):

* ``grasp`` for head ``direct``: ``(N, 6)`` = ``[x, y, h, w, sin 2t, cos 2t]``,
  ``x, y, h, w`` as fractions of the network input side.
* ``grasp`` for head ``multigrasp``: ``(N, 7, S, S)`` channels-first; per cell
  ``(i, j)`` (row ``i``, column ``j``): ``[logit, dx, dy, h, w, sin 2t, cos 2t]``
  with the grasp centre at ``((j + dx) / S, (i + dy) / S)`` of the input side
  (``dx, dy`` in ``[0, 1]`` put the grasp in its own cell), ``h, w`` fractions of
  the input side, ``sigmoid(logit)`` the probability that the cell holds a good grasp.
* ``class_logits`` (optional): ``(N, C)``.

Decoded grasps are ``(K, 5)`` ``[x, y, theta, h, w]`` in network-input pixels
(see :mod:`service.geometry`), ranked by score, highest first.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from service.geometry import FloatArray, decode_angle

HEADS = ("direct", "multigrasp")
GRASP_VALUES = 6


def sigmoid(x: npt.ArrayLike) -> FloatArray:
    x = np.asarray(x, dtype=np.float64)
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def softmax(x: npt.ArrayLike, axis: int = -1) -> FloatArray:
    x = np.asarray(x, dtype=np.float64)
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


def _values_to_params(v: FloatArray, cx: FloatArray, cy: FloatArray, input_size: int) -> FloatArray:
    # v: (..., 4) = [h, w, sin, cos]; negative sizes are meaningless, clamp at 0.
    theta = decode_angle(v[..., 2], v[..., 3])
    h = np.maximum(v[..., 0], 0.0) * input_size
    w = np.maximum(v[..., 1], 0.0) * input_size
    return np.stack([cx * input_size, cy * input_size, theta, h, w], axis=-1)


def decode_grasps(
    head: str, grasp_out: npt.ArrayLike, input_size: int, top_k: int | None = None
) -> tuple[FloatArray, FloatArray]:
    """One sample's ``grasp`` output -> ``(params (K, 5), scores (K,))`` in input pixels, best first.

    ``direct`` gives one grasp with score 1.0 (the head has no confidence);
    ``multigrasp`` gives one grasp per cell, scored by its heatmap probability.
    """
    g = np.asarray(grasp_out, dtype=np.float64)
    if head == "direct":
        if g.shape != (GRASP_VALUES,):
            raise ValueError(f"direct head output must have shape (6,), got {g.shape}")
        params = _values_to_params(g[None, 2:6], g[0:1], g[1:2], input_size)
        return params, np.ones(1)
    if head == "multigrasp":
        if g.ndim != 3 or g.shape[0] != GRASP_VALUES + 1 or g.shape[1] != g.shape[2]:
            raise ValueError(f"multigrasp head output must have shape (7, S, S), got {g.shape}")
        s = g.shape[1]
        rows, cols = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")
        cx = (cols + np.clip(g[1], 0.0, 1.0)) / s
        cy = (rows + np.clip(g[2], 0.0, 1.0)) / s
        params = _values_to_params(np.moveaxis(g[3:7], 0, -1), cx, cy, input_size).reshape(-1, 5)
        scores = sigmoid(g[0]).reshape(-1)
        order = np.argsort(-scores, kind="stable")
        if top_k is not None:
            order = order[:top_k]
        return params[order], scores[order]
    raise ValueError(f"unknown head {head!r}; valid heads: {', '.join(HEADS)}")


def decode_categories(
    class_logits: npt.ArrayLike, labels: list[str], top_k: int | None = None
) -> list[tuple[str, float]]:
    """One sample's ``class_logits (C,)`` -> ``[(label, probability)]`` sorted, highest first."""
    logits = np.asarray(class_logits, dtype=np.float64)
    if logits.shape != (len(labels),):
        raise ValueError(f"class_logits must have shape ({len(labels)},), got {logits.shape}")
    p = softmax(logits)
    order = np.argsort(-p, kind="stable")
    if top_k is not None:
        order = order[:top_k]
    return [(labels[i], float(p[i])) for i in order]
