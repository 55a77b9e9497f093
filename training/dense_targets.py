"""Per-pixel training targets of the dense head, rendered from grasp rectangles (numpy only).

Every ground-truth rectangle ``[x, y, theta, h, w]`` (network pixels) lays an oriented Gaussian on
the quality map, centred on the grasp: ``sigma = w / 6`` along the closing direction (so the centre
third of the opening stays above 0.6) and ``h / 4`` along the jaws, never under half a map pixel.
Where grasps overlap, quality is the highest of their Gaussians and the pixel's ``cos 2t``,
``sin 2t``, ``log w``, ``log h`` (sizes as fractions of the input side) are those of that grasp: a
pixel holds one grasp, never an average. The mask (angle and size are trained there) is where
quality exceeds ``MASK_QUALITY``. A peaked target puts the map's maximum on the grasp centre; a flat
one lets the maximum wander anywhere in the region, a map pixel or more off for small grasps.

The category target (:func:`dense_class_targets`) follows the same ownership: a pixel of the mask takes the
category of the grasp that owns it, so one label per rectangle (several objects in a frame) works as well as
the image's one label given to all its rectangles; elsewhere (and for unknown categories) it is -1, ignored.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from service.geometry import corners_to_params

#: channels of :func:`dense_targets`: quality, cos 2t, sin 2t, log w, log h, mask (1 where a grasp is)
TARGET_CHANNELS = 6
MASK_QUALITY = 0.1


def _owners(
    c: npt.NDArray[np.float64], input_size: int, map_size: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.intp], npt.NDArray[np.float64]]:
    """``(M, 4, 2)`` corners (M >= 1) -> ``(params (M, 5), owner (S*S,), quality (S*S,))`` per map pixel."""
    stride = input_size / map_size
    centres = (np.arange(map_size) + 0.5) * stride - 0.5  # network pixel of each map row / column
    py, px = np.meshgrid(centres, centres, indexing="ij")
    p = corners_to_params(c)  # (M, 5) [x, y, theta, h, w]
    dx = px.reshape(1, -1) - p[:, 0:1]
    dy = py.reshape(1, -1) - p[:, 1:2]
    cos, sin = np.cos(p[:, 2:3]), np.sin(p[:, 2:3])
    u = dx * cos + dy * sin  # along the closing direction
    v = -dx * sin + dy * cos  # along the jaws
    su = np.maximum(p[:, 4:5] / 6.0, stride / 2)
    sv = np.maximum(p[:, 3:4] / 4.0, stride / 2)
    g = np.exp(-0.5 * ((u / su) ** 2 + (v / sv) ** 2))  # (M, S*S)
    k = g.argmax(axis=0)
    return p, k, g[k, np.arange(g.shape[1])]


def dense_targets(
    corners: Sequence[npt.ArrayLike], input_size: int, map_size: int, size_unit: int | None = None
) -> npt.NDArray[np.float32]:
    """List of ``(M_i, 4, 2)`` corners in network pixels -> ``(N, 6, map_size, map_size)`` float32 targets.

    ``input_size``: the views' side (``map_size`` map pixels span it); sizes are fractions of ``size_unit``
    (default ``input_size``): the model's own input side, also for views wider than it (``--view-size``),
    as the service reads sizes at any region's size.
    """
    unit = float(size_unit or input_size)
    out = np.zeros((len(corners), TARGET_CHANNELS, map_size, map_size), np.float32)
    for b, c in enumerate(corners):
        c = np.asarray(c, dtype=np.float64).reshape(-1, 4, 2)
        if not len(c):
            continue
        p, k, q = _owners(c, input_size, map_size)
        t = p[k, 2]
        values = np.stack(
            [
                q,
                np.cos(2 * t),
                np.sin(2 * t),
                np.log(np.maximum(p[k, 4], 1.0) / unit),
                np.log(np.maximum(p[k, 3], 1.0) / unit),
                (q > MASK_QUALITY).astype(np.float64),
            ]
        )
        out[b] = values.reshape(TARGET_CHANNELS, map_size, map_size)
    return out


def dense_class_targets(
    corners: Sequence[npt.ArrayLike], labels: Sequence[int | npt.ArrayLike], input_size: int, map_size: int
) -> npt.NDArray[np.int64]:
    """Per-pixel category targets ``(N, map_size, map_size)`` int64: the label of the grasp owning each mask pixel.

    ``labels[i]``: image ``i``'s category index (given to every one of its rectangles), or ``(M_i,)`` one per
    rectangle; -1 is unknown. Pixels outside the mask (:data:`MASK_QUALITY`) are -1.
    """
    out = np.full((len(corners), map_size * map_size), -1, np.int64)
    for b, (c, lab) in enumerate(zip(corners, labels, strict=True)):
        c = np.asarray(c, dtype=np.float64).reshape(-1, 4, 2)
        if not len(c):
            continue
        per_grasp = np.broadcast_to(np.asarray(lab, dtype=np.int64), (len(c),))
        _, k, q = _owners(c, input_size, map_size)
        out[b] = np.where(q > MASK_QUALITY, per_grasp[k], -1)
    return out.reshape(len(corners), map_size, map_size)
