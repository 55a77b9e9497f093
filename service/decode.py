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

HEADS = ("direct", "multigrasp", "dense")
DENSE_CHANNELS = 5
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
    if head == "dense":
        return decode_dense(g, input_size, top_k)
    raise ValueError(f"unknown head {head!r}; valid heads: {', '.join(HEADS)}")


def decode_dense(
    maps: npt.ArrayLike, input_size: int, top_k: int | None = None, nms_radius: int = 2, min_quality: float = 0.0
) -> tuple[FloatArray, FloatArray]:
    """``(5, H, W)`` ``[quality, cos 2t, sin 2t, w, h]`` maps -> ranked grasps at the local maxima of quality.

    Peaks are pixels that equal the maximum of their ``(2r + 1)^2`` window and reach ``min_quality``;
    a peak within ``r`` pixels of a better one (ties: the first in raster order) is suppressed.
    Map pixel ``(i, j)`` lies at network pixel ``((j + 0.5) s - 0.5, (i + 0.5) s - 0.5)``, ``s = input / W``.
    """
    m = np.asarray(maps, dtype=np.float64)
    if m.ndim != 3 or m.shape[0] != DENSE_CHANNELS or m.shape[1] != m.shape[2]:
        raise ValueError(f"dense head output must have shape (5, S, S), got {m.shape}")
    q = np.where(np.isfinite(m[0]), m[0], -np.inf)
    r = max(0, int(nms_radius))
    padded = np.pad(q, r, constant_values=-np.inf)
    side = q.shape[0]
    window = np.lib.stride_tricks.sliding_window_view(padded, (2 * r + 1, 2 * r + 1)).max(axis=(-2, -1))
    cand = np.flatnonzero(((q >= window) & (q >= min_quality) & np.isfinite(q)).ravel())
    order = cand[np.argsort(-q.ravel()[cand], kind="stable")]
    keep: list[int] = []
    for idx in order:
        i, j = divmod(int(idx), side)
        if all(max(abs(i - ki), abs(j - kj)) > r for ki, kj in (divmod(k, side) for k in keep)):
            keep.append(int(idx))
            if top_k is not None and len(keep) >= top_k:
                break
    if not keep:
        return np.zeros((0, 5)), np.zeros(0)
    rows, cols = np.divmod(np.asarray(keep), side)
    stride = input_size / side
    v = m[:, rows, cols]  # (5, K)
    theta = decode_angle(v[2], v[1])
    params = np.stack(
        [
            (cols + 0.5) * stride - 0.5,
            (rows + 0.5) * stride - 0.5,
            theta,
            np.maximum(v[4], 0.0) * input_size,
            np.maximum(v[3], 0.0) * input_size,
        ],
        axis=-1,
    )
    return params, q[rows, cols]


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
