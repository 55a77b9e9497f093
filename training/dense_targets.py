"""Per-pixel training targets of the dense head, rendered from grasp rectangles (numpy only).

Every ground-truth rectangle ``[x, y, theta, h, w]`` (network pixels) lays an oriented Gaussian on
the quality map, centred on the grasp: ``sigma = w / 6`` along the closing direction (so the centre
third of the opening stays above 0.6) and ``h / 4`` along the jaws, never under half a map pixel.
Where grasps overlap, quality is the highest of their Gaussians and the pixel's ``cos 2t``,
``sin 2t``, ``log w``, ``log h`` (sizes as fractions of the input side) are those of that grasp: a
pixel holds one grasp, never an average. The mask (angle and size are trained there) is where
quality exceeds ``MASK_QUALITY``. A peaked target puts the map's maximum on the grasp centre; a flat
one lets the maximum wander anywhere in the region, a map pixel or more off for small grasps.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from service.geometry import corners_to_params

#: channels of :func:`dense_targets`: quality, cos 2t, sin 2t, log w, log h, mask (1 where a grasp is)
TARGET_CHANNELS = 6
MASK_QUALITY = 0.1


def dense_targets(corners: Sequence[npt.ArrayLike], input_size: int, map_size: int) -> npt.NDArray[np.float32]:
    """List of ``(M_i, 4, 2)`` corners in network pixels -> ``(N, 6, map_size, map_size)`` float32 targets."""
    out = np.zeros((len(corners), TARGET_CHANNELS, map_size, map_size), np.float32)
    stride = input_size / map_size
    centres = (np.arange(map_size) + 0.5) * stride - 0.5  # network pixel of each map row / column
    py, px = np.meshgrid(centres, centres, indexing="ij")
    for b, c in enumerate(corners):
        c = np.asarray(c, dtype=np.float64).reshape(-1, 4, 2)
        if not len(c):
            continue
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
        q = g[k, np.arange(g.shape[1])]
        t = p[k, 2]
        values = np.stack(
            [
                q,
                np.cos(2 * t),
                np.sin(2 * t),
                np.log(np.maximum(p[k, 4], 1.0) / input_size),
                np.log(np.maximum(p[k, 3], 1.0) / input_size),
                (q > MASK_QUALITY).astype(np.float64),
            ]
        )
        out[b] = values.reshape(TARGET_CHANNELS, map_size, map_size)
    return out
