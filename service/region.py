"""Where to look: a region of interest (``roi``) or the whole frame, seen at the default crop's scale.

A request with no ``roi`` keeps the paper's centred square crop (:func:`service.preprocess.center_crop_box`).
With one, the model looks at that region of the sent image, resized by the same factor as the default crop
of that frame (``input_size`` over ``crop_fraction`` of the short side, 224 / 320 for a 640 x 480 frame), so
that objects look as they did in training whatever the region's shape; the network input is then padded to a
multiple of the encoder's stride (:data:`REGION_STRIDE`) for a fully convolutional model. The maps are read
only inside the region (:mod:`service.region_readout`). See docs/api.md for the contract.

Pure functions: parse a ``roi`` from a form field, a JSON value or a proto message (:func:`parse_roi_text`,
:func:`parse_roi_json`, :func:`roi_from_proto`), place it in a frame (:func:`region_box`, which refuses a bad
one with a message that says why) and build the network input (:func:`region_input`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from service.arrays import F32, U8
from service.depth import StoredDepth
from service.errors import BadInput
from service.geometry import FloatArray
from service.preprocess import (
    PreprocessSpec,
    combine_channels,
    depth_to_u8,
    height_to_u8,
    normalize,
)

#: The encoder's output stride: a fully convolutional input's height and width are padded to a multiple of it.
REGION_STRIDE = 32

_RECT_KEYS = ("x", "y", "width", "height")
_SYNTAX = 'roi must be "full" or "x,y,width,height" (four integers)'


@dataclass(frozen=True)
class Roi:
    """The whole frame (``full``) or a rectangle ``[x, x + width) x [y, y + height)`` in the sent image's pixels."""

    full: bool = False
    x: int = 0
    y: int = 0
    width: int = 0
    height: int = 0

    @classmethod
    def whole(cls) -> Roi:
        return cls(full=True)

    def text(self) -> str:
        """The form field's spelling: ``full`` or ``x,y,width,height``."""
        return "full" if self.full else f"{self.x},{self.y},{self.width},{self.height}"


def parse_roi_text(value: str) -> Roi:
    """A form field (or a command line's ``--roi``): ``full`` or ``x,y,width,height`` integers."""
    s = value.strip()
    if s.lower() == "full":
        return Roi.whole()
    parts = [p.strip() for p in s.split(",")]
    if len(parts) != 4:
        raise BadInput(f"{_SYNTAX}, got {value[:40]!r}")
    try:
        x, y, w, h = (int(p) for p in parts)
    except ValueError:
        raise BadInput(f"{_SYNTAX}, got {value[:40]!r}") from None
    return _rect(x, y, w, h)


def parse_roi_json(value: Any) -> Roi | None:
    """A JSON body's ``roi``: absent (``None``), ``"full"`` or ``{"x", "y", "width", "height"}`` integers."""
    if value is None:
        return None
    if isinstance(value, str):
        if value.strip().lower() == "full":
            return Roi.whole()
        raise BadInput(f'roi must be "full" or an object {{x, y, width, height}}, got {value[:40]!r}')
    if not isinstance(value, dict):
        raise BadInput(f'roi must be "full" or an object {{x, y, width, height}}, got a {type(value).__name__}')
    keys = set(value)
    if keys != set(_RECT_KEYS):
        missing, extra = sorted(set(_RECT_KEYS) - keys), sorted(keys - set(_RECT_KEYS))
        what = "; ".join(
            [f"missing {', '.join(missing)}"] * bool(missing) + [f"unknown {', '.join(extra)}"] * bool(extra)
        )
        raise BadInput(f"roi needs exactly the keys x, y, width, height ({what})")
    vals = [value[k] for k in _RECT_KEYS]
    # bool is an int to Python, not to a client; a float such as 10.0 is refused like "10.5" in a form
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
        raise BadInput("roi: x, y, width and height must be integers")
    return _rect(*vals)


def roi_from_proto(msg: Any, is_set: bool) -> Roi | None:
    """``DetectRequest.roi`` (a ``grasp.v1.Roi``): unset = the default crop (``None``); ``full``; or a rectangle."""
    if not is_set:
        return None
    if msg.full:
        return Roi.whole()
    return _rect(int(msg.x), int(msg.y), int(msg.width), int(msg.height))


def _rect(x: int, y: int, w: int, h: int) -> Roi:
    if x < 0 or y < 0:
        raise BadInput(f"roi: x and y must be >= 0, got x={x}, y={y} (the region is outside the image)")
    if w <= 0 or h <= 0:
        raise BadInput(f"roi: the region is empty (width={w}, height={h}); both must be > 0")
    return Roi(False, x, y, w, h)


def check_roi_allowed(roi: Roi | None, name: str, version: str, regions: bool) -> None:
    """A model whose card does not say ``"regions": true`` sees only the default crop: ``roi`` is refused."""
    if roi is not None and not regions:
        raise BadInput(
            f'roi: model {name} {version} sees only the default centred crop (its card says "regions": false); '
            'leave roi out, or serve a fully convolutional dense model whose card says "regions": true'
        )


# --------------------------------------------------------------------------- placing a region in a frame


def region_scale(height: int, width: int, spec: PreprocessSpec) -> float:
    """Network pixels per image pixel of the default crop of a ``height x width`` frame (224 / 320 at 640 x 480)."""
    side = max(1, round(min(height, width) * spec.crop_fraction))
    return spec.input_size / side


@dataclass(frozen=True)
class RegionBox:
    """A region ``[x0, x0 + width) x [y0, y0 + height)`` of the image resized to ``out_w x out_h`` network pixels
    (the default crop's scale), then padded to ``pad_w x pad_h`` (multiples of :data:`REGION_STRIDE`).

    Pixel-centre convention of ``cv2.resize`` per axis: network column ``u`` covers the image pixels around
    ``x0 + (u + 0.5) * sx - 0.5`` with ``sx = width / out_w`` (and so for rows); ``sx`` and ``sy`` differ from
    the nominal scale only by rounding the output size to whole pixels.
    """

    x0: int
    y0: int
    width: int
    height: int
    out_w: int
    out_h: int
    pad_w: int
    pad_h: int
    #: ``(out_h, out_w)`` network pixels where something stands above the table (:func:`region_input`, ``table``
    #: depth only): the read-out ranks grasps with nothing raised near them last (:mod:`service.region_readout`)
    raised: npt.NDArray[np.bool_] | None = field(default=None, compare=False, repr=False)

    @property
    def sx(self) -> float:
        return self.width / self.out_w

    @property
    def sy(self) -> float:
        return self.height / self.out_h

    @property
    def scale(self) -> float:
        """Image pixels per network pixel, for lengths (the geometric mean of ``sx`` and ``sy``)."""
        return math.sqrt(self.sx * self.sy)

    def to_image(self, params: Any) -> FloatArray:
        """Network-pixel grasps ``(..., 5)`` ``[x, y, theta, h, w]`` -> the sent image's pixels (a new array)."""
        p = np.array(params, dtype=np.float64)
        out = p.copy()
        out[..., 0] = self.x0 + (p[..., 0] + 0.5) * self.sx - 0.5
        out[..., 1] = self.y0 + (p[..., 1] + 0.5) * self.sy - 0.5
        out[..., 3] = p[..., 3] * self.scale
        out[..., 4] = p[..., 4] * self.scale
        return out


def _ceil_to(n: int, m: int) -> int:
    return -(-n // m) * m


def region_box(roi: Roi, height: int, width: int, spec: PreprocessSpec, max_pixels: int) -> RegionBox:
    """Place ``roi`` in a ``height x width`` frame at the default crop's scale; :class:`BadInput` says why not.

    Refused: a rectangle that reaches past the image, and a region whose padded network input would hold more
    than ``max_pixels`` pixels (the server's ``max_image_pixels``).
    """
    if roi.full:
        x0, y0, w, h = 0, 0, width, height
    else:
        x0, y0, w, h = roi.x, roi.y, roi.width, roi.height
        if x0 + w > width or y0 + h > height:
            raise BadInput(
                f"roi {roi.text()} is outside the image: it reaches x={x0 + w}, y={y0 + h} "
                f"but the image is {width}x{height}"
            )
    s = region_scale(height, width, spec)
    out_w, out_h = max(1, round(w * s)), max(1, round(h * s))
    pad_w, pad_h = _ceil_to(out_w, REGION_STRIDE), _ceil_to(out_h, REGION_STRIDE)
    if pad_w * pad_h > max_pixels:
        raise BadInput(
            f"roi {roi.text()} is too large: at this frame's scale ({s:.4g} network pixels per image pixel) the "
            f"model would see {pad_w}x{pad_h} = {pad_w * pad_h} pixels, more than max_image_pixels ({max_pixels})"
        )
    return RegionBox(x0, y0, w, h, out_w, out_h, pad_w, pad_h)


def _tile_origins(n: int, tile: int) -> list[int]:
    """Starts of tiles of side ``tile`` covering ``[0, n)``: side by side from 0, the last one ending at ``n``."""
    if n <= tile:
        return [0]
    return [*range(0, n - tile, tile), n - tile]


def _nearest_centre_spans(origins: list[int], tile: int, n: int) -> list[tuple[int, int]]:
    """For each tile, the span of ``[0, n)`` nearer its centre than any other tile's."""
    centres = [o + tile / 2 for o in origins]
    bounds = [0, *(round((a + b) / 2) for a, b in itertools.pairwise(centres)), n]
    return list(itertools.pairwise(bounds))


def table_heights_u8(depth: F32, tile: int) -> U8:
    """``(h, w)`` metres -> uint8 heights above the table (:func:`service.preprocess.height_to_u8`), tile by tile.

    The tiles are the default crop's network size (``tile = input_size``), so that every part of a region is
    encoded as the model saw its training crops; each pixel takes the value of the tile whose centre is nearest.
    A single fit over a whole frame bends towards the floor and the scenery around the table, and its noise
    estimate grows with them until a small object falls under the noise floor: on the off-centre development
    frames the objects vanished from the depth plane (docs/accuracy.md). A region no larger than ``tile`` is one
    tile: exactly the default crop's encoding.
    """
    h, w = depth.shape
    th, tw = min(tile, h), min(tile, w)
    ys, xs = _tile_origins(h, th), _tile_origins(w, tw)
    if len(ys) == 1 and len(xs) == 1:
        return height_to_u8(depth)
    out = np.empty((h, w), np.uint8)
    for y0, (a0, a1) in zip(ys, _nearest_centre_spans(ys, th, h), strict=True):
        for x0, (b0, b1) in zip(xs, _nearest_centre_spans(xs, tw, w), strict=True):
            part = height_to_u8(np.ascontiguousarray(depth[y0 : y0 + th, x0 : x0 + tw]))
            out[a0:a1, b0:b1] = part[a0 - y0 : a1 - y0, b0 - x0 : b1 - x0]
    return out


def region_input(rgb: U8, depth: F32 | StoredDepth, box: RegionBox, spec: PreprocessSpec) -> tuple[F32, RegionBox]:
    """The region of a decoded RGB-D pair -> network input ``(C, pad_h, pad_w)`` float32, and ``box`` with its
    ``raised`` pixels (``table`` depth: where the height plane is above the table's level; else ``None``).

    As :func:`service.preprocess.crop_resize` does for the default crop: colour area-averaged, depth picked by
    nearest neighbour (holes stay holes) and encoded in tiles of the default crop's size (``table``,
    :func:`table_heights_u8`) or spread over ``1..255`` inside the region (``range``), then normalised. The
    padding is 0 after normalisation (the channel means), as the convolutions' own zero padding sees.
    """
    if rgb.shape[:2] != depth.shape[:2]:
        raise BadInput(f"rgb is {rgb.shape[1]}x{rgb.shape[0]} but depth is {depth.shape[1]}x{depth.shape[0]}")
    sl = (slice(box.y0, box.y0 + box.height), slice(box.x0, box.x0 + box.width))
    size = (box.out_w, box.out_h)
    rgb_c = np.asarray(cv2.resize(np.ascontiguousarray(rgb[sl]), size, interpolation=cv2.INTER_AREA), np.uint8)
    raw = depth.values if isinstance(depth, StoredDepth) else depth
    picked = cv2.resize(np.ascontiguousarray(raw[sl]), size, interpolation=cv2.INTER_NEAREST)
    if picked.ndim == 1:  # cv2 drops a 1-pixel axis
        picked = picked.reshape(box.out_h, box.out_w)
    depth_c = depth.metres(picked) if isinstance(depth, StoredDepth) else np.asarray(picked, dtype=np.float32)
    raised = None
    if spec.depth_mode == "table":
        d8 = table_heights_u8(depth_c, spec.input_size)
        raised = d8 > 1  # 1 is the table's level (and below), 0 no depth
    else:
        d8 = depth_to_u8(depth_c, spec.depth_percentiles)
    if rgb_c.ndim == 2:
        rgb_c = rgb_c.reshape(box.out_h, box.out_w, 3)
    x = normalize(combine_channels(rgb_c, d8, spec), spec)
    out = np.zeros((spec.channels, box.pad_h, box.pad_w), np.float32)
    out[:, : box.out_h, : box.out_w] = x
    return out, replace(box, raised=raised)
