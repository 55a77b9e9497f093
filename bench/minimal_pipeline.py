"""The minimal in-process pipeline that issue 27 holds the served HTTP path against: one frame with nothing
but OpenCV, numpy and the model.

    x = minimal_input(rgb_file, depth_file, spec)   # (C, S, S) float32, the network input
    run = minimal(rt, rgb_file, depth_file)          # one frame: decode, crop, resize, model, argmax

* decode: plain ``cv2.imdecode`` of both files as sent (PNG RGB, float32 TIFF or 16-bit PNG depth), no header
  checks and none of the service's fast decoders (``service/imdecode.py``);
* the default centred crop (:func:`service.preprocess.center_crop_box`) resized as the service resizes it:
  ``INTER_AREA`` for colour, ``INTER_NEAREST`` for depth;
* the depth channel spread linearly over the crop's valid range (near is bright, invalid 0), *not* the card's
  ``depth_mode`` (the bundled model's ``table`` fit costs about a millisecond more): the cheapest channel that
  is still a depth image;
* the card's mean and std, channels first (``(x / 255 - mean) / std``);
* the model: :meth:`service.runtime.OnnxRuntime.predict_alone` (the server's session settings, the session a
  lone request runs on);
* read-out: the argmax of the first output map (a dense model's quality), not the service's :func:`rank`.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from service.arrays import F32
from service.preprocess import PreprocessSpec, center_crop_box
from service.runtime import OnnxRuntime


def minimal_input(rgb_file: bytes, depth_file: bytes, spec: PreprocessSpec) -> F32:
    """The two files as sent -> the ``(C, S, S)`` float32 network input (``spec.layout``: R, G, depth or R, G, B,
    depth)."""
    bgr = cv2.imdecode(np.frombuffer(rgb_file, np.uint8), cv2.IMREAD_COLOR)
    depth = cv2.imdecode(np.frombuffer(depth_file, np.uint8), cv2.IMREAD_UNCHANGED)
    if bgr is None or depth is None:
        raise ValueError("cv2.imdecode could not decode the rgb or the depth file")
    box = center_crop_box(bgr.shape[0], bgr.shape[1], spec)
    sl = (slice(box.y0, box.y0 + box.side), slice(box.x0, box.x0 + box.side))
    size = (spec.input_size, spec.input_size)
    colour = cv2.resize(bgr[sl], size, interpolation=cv2.INTER_AREA)
    d = cv2.resize(depth[sl], size, interpolation=cv2.INTER_NEAREST).astype(np.float32)
    valid = d > 0  # NaN compares false: invalid, as 0 and negatives are
    d8 = np.zeros(size, np.uint8)
    if valid.any():
        near, far = d[valid].min(), d[valid].max()
        d8[valid] = 1 + np.round(254 * (far - d[valid]) / max(far - near, 1e-6))
    planes = [colour[..., 2], colour[..., 1]] + ([colour[..., 0]] if spec.layout == "rgbd" else []) + [d8]
    mean = np.asarray(spec.mean, np.float32)[:, None, None]
    std = np.asarray(spec.std, np.float32)[:, None, None]
    return np.asarray((np.stack(planes).astype(np.float32) / np.float32(255.0) - mean) / std, np.float32)


def minimal(rt: OnnxRuntime, rgb_file: bytes, depth_file: bytes) -> Callable[[], tuple[int, ...]]:
    """One frame through the minimal pipeline, in-process: -> the argmax's index in the first output map."""

    def run() -> tuple[int, ...]:
        out = rt.predict_alone(minimal_input(rgb_file, depth_file, rt.spec)[None])
        first = out["grasp"][0][0]
        return tuple(int(i) for i in np.unravel_index(np.argmax(first), first.shape))

    return run
