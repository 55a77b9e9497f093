"""Per-pixel training targets of the dense head, rendered from grasp rectangles (numpy + OpenCV).

For every ground-truth rectangle ``[x, y, theta, h, w]`` (network pixels) the pixels of its centre
third (the rectangle shrunk to a third of its opening width ``w``, full jaw size ``h``, as GG-CNN
does) get quality 1 and that grasp's ``cos 2t``, ``sin 2t``, ``log w``, ``log h`` (sizes as fractions
of the input side); the centre pixel is always set, so thin rectangles are not lost at stride 4.
Where rectangles overlap, the later one in the file wins (a pixel holds one grasp, never an average).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import numpy.typing as npt

from service.geometry import corners_to_params, params_to_corners

#: channels of :func:`dense_targets`: quality, cos 2t, sin 2t, log w, log h, mask (1 where a grasp is)
TARGET_CHANNELS = 6
_SHIFT = 4  # fixed-point bits for cv2.fillPoly's sub-pixel corners


def dense_targets(corners: Sequence[npt.ArrayLike], input_size: int, map_size: int) -> npt.NDArray[np.float32]:
    """List of ``(M_i, 4, 2)`` corners in network pixels -> ``(N, 6, map_size, map_size)`` float32 targets."""
    n = len(corners)
    out = np.zeros((n, TARGET_CHANNELS, map_size, map_size), np.float32)
    stride = input_size / map_size
    for b, c in enumerate(corners):
        c = np.asarray(c, dtype=np.float64).reshape(-1, 4, 2)
        if not len(c):
            continue
        params = corners_to_params(c)
        third = params.copy()
        third[:, 4] = params[:, 4] / 3.0
        # Network pixel p lies at map pixel (p + 0.5) / stride - 0.5.
        poly = (params_to_corners(third) + 0.5) / stride - 0.5
        for k in range(len(params)):
            x, y, t, h, w = params[k]
            values = (1.0, np.cos(2 * t), np.sin(2 * t), np.log(max(w, 1.0) / input_size),
                      np.log(max(h, 1.0) / input_size), 1.0)  # fmt: skip
            mask = np.zeros((map_size, map_size), np.uint8)
            cv2.fillPoly(mask, [np.round(poly[k] * (1 << _SHIFT)).astype(np.int32)], 1, cv2.LINE_8, _SHIFT)
            ci, cj = round((y + 0.5) / stride - 0.5), round((x + 0.5) / stride - 0.5)
            if 0 <= ci < map_size and 0 <= cj < map_size:
                mask[ci, cj] = 1
            sel = mask.astype(bool)
            for ch, v in enumerate(values):
                out[b, ch][sel] = v
    return out
