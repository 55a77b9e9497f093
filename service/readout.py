"""Network outputs to ranked grasp rectangles: every head's raw output read out (numpy only; shared by
training and serving).

Output conventions of the models (the ONNX outputs carry the same names):

* ``grasp`` for head ``direct``: ``(N, 6)`` = ``[x, y, h, w, sin 2t, cos 2t]``,
  ``x, y, h, w`` as fractions of the network input side.
* ``grasp`` for head ``multigrasp``: ``(N, 7, S, S)`` channels-first; per cell
  ``(i, j)`` (row ``i``, column ``j``): ``[logit, dx, dy, h, w, sin 2t, cos 2t]``
  with the grasp centre at ``((j + dx) / S, (i + dy) / S)`` of the input side
  (``dx, dy`` in ``[0, 1]`` put the grasp in its own cell), ``h, w`` fractions of
  the input side, ``sigmoid(logit)`` the probability that the cell holds a good grasp.
* ``grasp`` for head ``dense``: ``(N, 5, M, M)`` channels-first maps; per map pixel
  ``(i, j)``: ``[quality, cos 2t, sin 2t, w, h]``, quality in ``[0, 1]`` (the sigmoid is
  inside the graph), ``w, h`` fractions of the input side. Pixel ``(i, j)`` sits at the
  input pixel centre ``((j + 0.5) s - 0.5, (i + 0.5) s - 0.5)``, stride ``s = input / M``.
  Read out by local maxima of the quality map with non-maximum suppression
  (:func:`dense_peaks`); a peak's centre is then moved by a fraction of a map pixel to the
  vertex of the parabola through it and its neighbours (:func:`subpixel_offsets`).
* ``class_logits`` (optional): ``(N, C)``.

Read-out grasps are ``(K, 5)`` ``[x, y, theta, h, w]`` in network-input pixels
(see :mod:`service.geometry`), ranked by score, highest first.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from service.geometry import FloatArray, decode_angle

HEADS = ("direct", "multigrasp", "dense")
GRASP_VALUES = 6
DENSE_MAPS = 5
#: Defaults of the card's ``dense`` entry (:class:`service.card.DenseDecoding`).
DENSE_NMS_RADIUS = 2
#: the same over a region or a whole frame (card ``dense.region_nms_radius``)
DENSE_REGION_NMS_RADIUS = 4
DENSE_MIN_QUALITY = 0.0
DENSE_SUBPIXEL = True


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
    head: str,
    grasp_out: npt.ArrayLike,
    input_size: int,
    top_k: int | None = None,
    *,
    nms_radius: int = DENSE_NMS_RADIUS,
    min_quality: float = DENSE_MIN_QUALITY,
    subpixel: bool = DENSE_SUBPIXEL,
) -> tuple[FloatArray, FloatArray]:
    """One sample's ``grasp`` output -> ``(params (K, 5), scores (K,))`` in input pixels, best first.

    ``direct`` gives one grasp with score 1.0 (the head has no confidence);
    ``multigrasp`` gives one grasp per cell, scored by its heatmap probability;
    ``dense`` one grasp per quality peak (:func:`dense_peaks`; ``nms_radius`` and
    ``min_quality`` and ``subpixel`` apply to it only), possibly none (``K = 0``).
    """
    if head == "dense":
        return decode_dense(
            grasp_out, input_size, top_k, nms_radius=nms_radius, min_quality=min_quality, subpixel=subpixel
        )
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


_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


def _shift(a: npt.NDArray[Any], di: int, dj: int, fill: Any) -> npt.NDArray[Any]:
    """``out[i, j] = a[i + di, j + dj]``, ``fill`` outside the map."""
    out = np.full_like(a, fill)
    h, w = a.shape
    out[max(0, -di) : h - max(0, di), max(0, -dj) : w - max(0, dj)] = a[
        max(0, di) : h + min(0, di), max(0, dj) : w + min(0, dj)
    ]
    return out


def _plateau_labels(q: FloatArray, valid: npt.NDArray[np.bool_]) -> npt.NDArray[np.intp]:
    """``(H, W)`` labels: each valid pixel gets the raster index of the first pixel of its plateau
    (8-connected pixels of exactly equal value); invalid pixels get ``H * W``."""
    h, w = q.shape
    big = np.intp(h * w)
    labels = np.where(valid, np.arange(h * w, dtype=np.intp).reshape(h, w), big)
    links = [
        (di, dj, _shift(valid, di, dj, False) & (_shift(q, di, dj, np.nan) == q) & valid) for di, dj in _NEIGHBOURS
    ]
    links = [(di, dj, m) for di, dj, m in links if m.any()]
    # Min-label propagation with pointer jumping (each round also follows labels to their own labels),
    # so a long plateau converges in far fewer rounds than its length.
    while links:
        new = labels.copy()
        for di, dj, link in links:
            np.minimum(new, np.where(link, _shift(labels, di, dj, big), big), out=new)
        flat = new.reshape(-1)
        inside = flat < big
        flat[inside] = flat[flat[inside]]
        if np.array_equal(new, labels):
            break
        labels = new
    return labels


def _representatives(idx: npt.NDArray[np.intp], lab: npt.NDArray[np.intp], width: int) -> npt.NDArray[np.intp]:
    """One raster index per plateau (``idx`` its pixels, ``lab`` their labels): the member nearest the
    plateau's centroid, the first in raster order among equals. A saturated sigmoid gives flat tops of
    1.0 over an object, and the first pixel of such a top would sit on its edge, not in its middle."""
    roots, counts = np.unique(lab, return_counts=True)
    reps = list(idx[np.isin(lab, roots[counts == 1])])
    rows, cols = np.divmod(idx, width)
    for root in roots[counts > 1]:
        members = lab == root
        r, c = rows[members], cols[members]
        d2 = (r - r.mean()) ** 2 + (c - c.mean()) ** 2
        reps.append(idx[members][np.argmin(d2)])  # argmin: the first (raster order) among equal distances
    return np.sort(np.asarray(reps, dtype=np.intp))


def _window_max(q: FloatArray, r: int) -> FloatArray:
    """Maximum over each pixel's ``(2r+1) x (2r+1)`` neighbourhood (``-inf`` outside the map), separably:
    ``4r`` elementwise maxima instead of a ``(2r+1)^2`` window reduction."""
    h, w = q.shape
    padded = np.pad(q, r, constant_values=-np.inf)
    rows = padded[:, :w].copy()
    for d in range(1, 2 * r + 1):
        np.maximum(rows, padded[:, d : d + w], out=rows)
    out = rows[:h].copy()
    for d in range(1, 2 * r + 1):
        np.maximum(out, rows[d : d + h], out=out)
    return out


def _has_equal_neighbour(q: FloatArray, cand: npt.NDArray[np.bool_]) -> bool:
    """Whether any candidate pixel has an 8-neighbour of exactly its value (a plateau to resolve)."""
    h, w = q.shape
    # Whole-map comparisons with each shifted copy: a handful of small array operations, where gathering
    # the neighbours of each candidate cost half of a dense read-out (bench/preprocess_bench.py).
    padded = np.full((h + 2, w + 2), np.nan)  # outside the map: equal to nothing
    padded[1:-1, 1:-1] = q
    return any((cand & (padded[1 + di : 1 + di + h, 1 + dj : 1 + dj + w] == q)).any() for di, dj in _NEIGHBOURS)


def dense_peaks(
    quality: npt.ArrayLike,
    nms_radius: int = DENSE_NMS_RADIUS,
    min_quality: float = DENSE_MIN_QUALITY,
    limit: int | None = None,
) -> npt.NDArray[np.intp]:
    """Peaks of a quality map ``(H, W)``: ``(K, 2)`` ``[row, col]``, best first, at most ``limit``.

    A peak is a pixel equal to the maximum of its ``(2r+1) x (2r+1)`` neighbourhood and at
    least ``min_quality``; a plateau (8-connected equal values) is one peak when every pixel of
    it is such a maximum, and none otherwise. Then greedy non-maximum
    suppression: a peak within ``r`` pixels (centre distance) of a better one is dropped.
    Equal qualities rank in raster order, so the result is deterministic. Non-finite
    quality is never a peak and suppresses nothing.
    """
    q = np.array(quality, dtype=np.float64)  # a copy: the caller's map stays as it was
    if q.ndim != 2:
        raise ValueError(f"quality map must have shape (H, W), got {q.shape}")
    if nms_radius < 0:
        raise ValueError(f"nms_radius must be >= 0, got {nms_radius}")
    valid = np.isfinite(q)
    q[~valid] = -np.inf
    r = int(nms_radius)
    is_max = valid & (q >= _window_max(q, r))
    cand = is_max & (q >= min_quality)
    if not cand.any():
        return np.zeros((0, 2), dtype=np.intp)
    if _has_equal_neighbour(q, cand):
        labels = _plateau_labels(q, valid)
        # A plateau is a peak only as a whole: one with any pixel that sees a higher value (a shoulder, or
        # the flat background around a peak) is none, however far from that value its other pixels lie.
        cand &= ~np.isin(labels, labels[valid & ~is_max])
        if not cand.any():
            return np.zeros((0, 2), dtype=np.intp)
        idx = np.flatnonzero(cand)
        idx = _representatives(idx, labels.reshape(-1)[idx], q.shape[1])
    else:  # every candidate is a plateau of its own (the usual case of a trained map): nothing to merge
        idx = np.flatnonzero(cand)
    order = idx[np.argsort(-q.reshape(-1)[idx], kind="stable")]  # stable over raster order: ties by raster
    rows, cols = np.divmod(order, q.shape[1])
    kept: list[int] = []
    for k in range(len(order)):
        if limit is not None and len(kept) >= limit:
            break
        if kept:
            d2 = (rows[kept] - rows[k]) ** 2 + (cols[kept] - cols[k]) ** 2
            if (d2 <= r * r).any():
                continue
        kept.append(k)
    return np.stack([rows[kept], cols[kept]], axis=-1)


def _vertex(before: FloatArray, peak: FloatArray, after: FloatArray) -> FloatArray:
    """Abscissa of the vertex of the parabola through ``(-1, before), (0, peak), (1, after)``, in
    ``[-0.5, 0.5]``; 0 where the three are no strict maximum (a flat top, a slope) or one is not finite."""
    curvature = before - 2.0 * peak + after
    ok = np.isfinite(curvature) & (curvature < 0.0)
    safe = np.where(ok, curvature, -1.0)
    # For a maximum (peak >= both) |before - after| <= -curvature, so the vertex is within half a pixel;
    # the clip only guards rounding.
    return np.where(ok, np.clip(0.5 * (before - after) / safe, -0.5, 0.5), 0.0)


def subpixel_offsets(quality: npt.ArrayLike, rows: npt.ArrayLike, cols: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Sub-pixel refinement of peaks of a quality map ``(H, W)`` at ``rows, cols`` (``(K,)`` each):
    ``(d_row, d_col)``, each ``(K,)`` in ``[-0.5, 0.5]`` map pixels.

    Along each axis, the vertex of the parabola through the peak and its two neighbours (the
    quarter-pixel refinement of keypoint heatmaps, without its fixed step). The offset is 0 along an
    axis where a neighbour is outside the map or not finite, or where the three values are no strict
    maximum, e.g. in the middle of a flat top. A map pixel is 4 input pixels at stride 4, as much as
    a small grasp's jaw: the quantised centre alone can cost a grasp its overlap.
    """
    q = np.asarray(quality, dtype=np.float64)
    r = np.asarray(rows, dtype=np.intp)
    c = np.asarray(cols, dtype=np.intp)
    if q.ndim != 2:
        raise ValueError(f"quality map must have shape (H, W), got {q.shape}")
    padded = np.full((q.shape[0] + 2, q.shape[1] + 2), np.nan)  # outside the map: no neighbour
    padded[1:-1, 1:-1] = q
    rp, cp = r + 1, c + 1
    peak = padded[rp, cp]
    return (
        _vertex(padded[rp - 1, cp], peak, padded[rp + 1, cp]),
        _vertex(padded[rp, cp - 1], peak, padded[rp, cp + 1]),
    )


def decode_region_maps(
    maps: npt.ArrayLike,
    stride: float,
    size_unit: float,
    top_k: int | None = None,
    *,
    nms_radius: int,
    min_quality: float,
    subpixel: bool,
) -> tuple[FloatArray, FloatArray]:
    """Dense maps ``(5, Hm, Wm)`` of any shape -> ``(params (K, 5), scores (K,))`` in network pixels, best first.

    As :func:`decode_dense` for a square map, with the map's ``stride`` (network pixels per map
    pixel) and ``size_unit`` (the network pixels a width or height of 1.0 is: the model's input size) given.
    """
    g = np.asarray(maps, dtype=np.float64)
    if g.ndim != 3 or g.shape[0] != DENSE_MAPS or 0 in g.shape:
        raise ValueError(f"dense maps must have shape (5, H, W), got {g.shape}")
    quality = np.where(np.isfinite(g[1:]).all(axis=0), g[0], np.nan)
    peaks = dense_peaks(quality, nms_radius, min_quality, None if top_k is None else max(0, top_k))
    rows, cols = peaks[:, 0], peaks[:, 1]
    v = g[:, rows, cols]
    d_row, d_col = subpixel_offsets(quality, rows, cols) if subpixel else (0.0, 0.0)
    params = np.stack(
        [
            (cols + d_col + 0.5) * stride - 0.5,
            (rows + d_row + 0.5) * stride - 0.5,
            decode_angle(v[2], v[1]),
            np.maximum(v[4], 0.0) * size_unit,
            np.maximum(v[3], 0.0) * size_unit,
        ],
        axis=-1,
    ).reshape(-1, 5)
    return params, v[0].copy()


def decode_dense(
    maps: npt.ArrayLike,
    input_size: int,
    top_k: int | None = None,
    *,
    nms_radius: int = DENSE_NMS_RADIUS,
    min_quality: float = DENSE_MIN_QUALITY,
    subpixel: bool = DENSE_SUBPIXEL,
) -> tuple[FloatArray, FloatArray]:
    """One sample's dense maps ``(5, M, M)`` -> ``(params (K, 5), scores (K,))`` in input pixels, best first.

    With ``subpixel`` each peak's centre is refined by :func:`subpixel_offsets`; its angle, sizes and
    score stay those of the peak's own map pixel. ``K`` may be 0 (nothing reaches ``min_quality``):
    arrays of shape ``(0, 5)`` and ``(0,)``.
    Peaks whose geometry is not finite are dropped (they could not be drawn or sent as JSON).
    """
    g = np.asarray(maps, dtype=np.float64)
    if g.ndim != 3 or g.shape[0] != DENSE_MAPS or g.shape[1] != g.shape[2] or g.shape[1] == 0:
        raise ValueError(
            f"dense head output must have shape (5, M, M) "
            f"(quality, cos 2t, sin 2t, width, height on a square map), got {g.shape}"
        )
    return decode_region_maps(
        g,
        input_size / g.shape[2],
        input_size,
        top_k,
        nms_radius=nms_radius,
        min_quality=min_quality,
        subpixel=subpixel,
    )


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
