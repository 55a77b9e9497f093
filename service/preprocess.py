"""RGB-D preprocessing: one implementation for training, evaluation and serving.

Pipeline (docs/architecture.md, "Grasp conventions"; Redmon & Angelova 2015, section IV):

1. decode RGB (PNG/JPEG, 8-bit; :mod:`service.imdecode`) and depth (16-bit PNG
   in millimetres, float32 TIFF in metres, or ``.npy``; :mod:`service.depth`),
   refusing images whose header declares more than ``max_pixels`` before any
   pixel is decoded (:mod:`service.formats`);
2. invalid depth (0, negative, NaN, inf) becomes 0, as in the paper;
3. centre crop: a square of ``crop_fraction`` of the short side (320 px of a
   480 px-high Cornell image), placed without looking at any label;
4. resize to ``input_size`` (224), still uint8;
5. depth normalised to ``1..255`` inside the crop (near is bright; invalid
   stays 0) and put in the blue channel (``rgd``) or as a fourth channel
   (``rgbd``). ``depth_mode`` ``range`` spreads the depth between robust
   percentiles; ``table`` spreads the height above the crop's dominant smooth
   surface (the table), so that a tilted camera's table gradient does not
   take the range the objects need;
6. float32 ``(x / 255 - mean) / std`` per channel, channels first.

:class:`CropBox` maps grasps between network pixels and the pixels of the
image that was sent, exactly as ``cv2.resize`` maps pixel centres.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from service.arrays import F32, U8
from service.depth import StoredDepth
from service.formats import ImageDecodeError
from service.geometry import FloatArray, scale_params

LAYOUTS = ("rgd", "rgbd")
# ImageNet statistics for R and G; depth has its own (it is a spread 1..255 map).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
DEPTH_MEAN, DEPTH_STD = 0.5, 0.25
# TensorFlow Lite's EfficientNet-Lite inputs: (x - 127) / 128 on every channel, x in 0..255.
TFLITE_MEAN, TFLITE_STD = 127.0 / 255.0, 128.0 / 255.0
NORMALIZATIONS = ("imagenet", "tflite")
#: How depth becomes the uint8 depth channel (:func:`depth_to_u8`, :func:`height_to_u8`).
DEPTH_MODES = ("range", "table")


@dataclass(frozen=True)
class PreprocessSpec:
    """What a model expects; stored in (and rebuilt from) the model card's ``preprocess`` entry."""

    input_size: int = 224
    crop_fraction: float = 2.0 / 3.0
    layout: str = "rgd"
    mean: tuple[float, ...] = (IMAGENET_MEAN[0], IMAGENET_MEAN[1], DEPTH_MEAN)
    std: tuple[float, ...] = (IMAGENET_STD[0], IMAGENET_STD[1], DEPTH_STD)
    depth_percentiles: tuple[float, float] = field(default=(1.0, 99.0))
    depth_mode: str = "range"

    def __post_init__(self) -> None:
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")
        if self.depth_mode not in DEPTH_MODES:
            raise ValueError(f"depth_mode must be one of {', '.join(DEPTH_MODES)}, got {self.depth_mode!r}")
        n = self.channels
        if len(self.mean) != n or len(self.std) != n:
            raise ValueError(f"layout {self.layout!r} needs {n} mean/std values")
        if not 0 < self.crop_fraction <= 1:
            raise ValueError(f"crop_fraction must be in (0, 1], got {self.crop_fraction}")

    @property
    def channels(self) -> int:
        return 3 if self.layout == "rgd" else 4

    @classmethod
    def for_layout(cls, layout: str, normalization: str = "imagenet", **kw: Any) -> PreprocessSpec:
        """``imagenet``: ImageNet mean/std for colour, 0.5/0.25 for depth; ``tflite``: (x - 127) / 128 for all."""
        if normalization not in NORMALIZATIONS:
            raise ValueError(f"unknown normalization {normalization!r}; valid: {', '.join(NORMALIZATIONS)}")
        n = 3 if layout == "rgd" else 4
        if normalization == "tflite":
            return cls(layout=layout, mean=(TFLITE_MEAN,) * n, std=(TFLITE_STD,) * n, **kw)
        if layout == "rgbd":
            return cls(layout=layout, mean=(*IMAGENET_MEAN, DEPTH_MEAN), std=(*IMAGENET_STD, DEPTH_STD), **kw)
        return cls(layout=layout, **kw)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["mean"], d["std"] = list(self.mean), list(self.std)
        d["depth_percentiles"] = list(self.depth_percentiles)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PreprocessSpec:
        return cls(
            input_size=int(d["input_size"]),
            crop_fraction=float(d["crop_fraction"]),
            layout=str(d["layout"]),
            mean=tuple(float(v) for v in d["mean"]),
            std=tuple(float(v) for v in d["std"]),
            depth_percentiles=tuple(float(v) for v in d.get("depth_percentiles", (1.0, 99.0))),  # type: ignore[arg-type]
            depth_mode=str(d.get("depth_mode", "range")),  # cards written before the option: range
        )


# --------------------------------------------------------------------------- crop geometry


@dataclass(frozen=True)
class CropBox:
    """A square crop ``[x0, x0 + side) x [y0, y0 + side)`` resized to ``out_size``.

    Pixel-centre convention of ``cv2.resize``: network pixel ``u`` covers the
    crop pixels around ``(u + 0.5) * s - 0.5`` with ``s = side / out_size``.
    """

    x0: int
    y0: int
    side: int
    out_size: int

    @property
    def scale(self) -> float:
        """Image pixels per network pixel."""
        return self.side / self.out_size

    def to_image(self, params: npt.ArrayLike) -> FloatArray:
        """Network-pixel grasps ``(..., 5)`` -> grasps in the sent image's pixels."""
        s = self.scale
        return scale_params(params, s, (self.x0 + 0.5 * s - 0.5, self.y0 + 0.5 * s - 0.5))

    def to_network(self, params: npt.ArrayLike) -> FloatArray:
        """Image-pixel grasps ``(..., 5)`` -> network pixels (inverse of :meth:`to_image`)."""
        s = self.scale
        return scale_params(params, 1.0 / s, ((0.5 - self.x0) / s - 0.5, (0.5 - self.y0) / s - 0.5))


def center_crop_box(height: int, width: int, spec: PreprocessSpec) -> CropBox:
    """The test-time crop: centred, ``crop_fraction`` of the short side. Never depends on labels."""
    side = max(1, round(min(height, width) * spec.crop_fraction))
    return CropBox(x0=(width - side) // 2, y0=(height - side) // 2, side=side, out_size=spec.input_size)


def crop_box_at(cx: float, cy: float, height: int, width: int, spec: PreprocessSpec) -> CropBox:
    """A crop of the test-time size centred near ``(cx, cy)``, clamped inside the image (augmentation)."""
    side = max(1, round(min(height, width) * spec.crop_fraction))
    x0 = int(np.clip(round(cx - side / 2), 0, width - side))
    y0 = int(np.clip(round(cy - side / 2), 0, height - side))
    return CropBox(x0=x0, y0=y0, side=side, out_size=spec.input_size)


# --------------------------------------------------------------------------- channels


def _median(x: npt.NDArray[np.float32]) -> np.float32:
    """``np.median`` of a non-empty 1-D array, bit for bit, without its overhead (a fifth of this call's cost)."""
    k = x.size // 2
    if x.size % 2:
        return np.float32(np.partition(x, k)[k])
    p = np.partition(x, (k - 1, k))
    return np.float32((p[k - 1] + p[k]) / np.float32(2.0))


def _percentiles(x: npt.NDArray[np.float32], qs: tuple[float, ...], wide: bool = False) -> tuple[np.floating[Any], ...]:
    """``np.percentile(x, q)`` (its default linear method) of a non-empty 1-D array for each ``q``, bit for bit,
    from one partition. ``wide``: as numpy computes it for a sequence of ``q`` (the interpolation in float64)."""
    ats = [q / 100.0 * (x.size - 1) for q in qs]
    kth = sorted({k for at in ats for k in (math.floor(at), min(math.floor(at) + 1, x.size - 1))})
    # Every kth position of one partition holds the value a sort would put there: one pass for all of them.
    p = np.partition(x, kth)
    out = []
    for at in ats:
        lo = math.floor(at)
        a, b = p[lo], p[min(lo + 1, x.size - 1)]
        t = np.float64(at - lo) if wide else at - lo
        # numpy's own lerp, which is exact at both ends
        out.append(b - (b - a) * (1 - t) if t >= 0.5 else a + (b - a) * t)
    return tuple(out)


def _percentile(x: npt.NDArray[np.float32], q: float, wide: bool = False) -> np.floating[Any]:
    """``np.percentile(x, q)`` of a non-empty 1-D array, bit for bit, at a third of the cost (:func:`_percentiles`)."""
    return _percentiles(x, (q,), wide)[0]


def depth_to_u8(depth: npt.NDArray[np.float32], percentiles: tuple[float, float] = (1.0, 99.0)) -> U8:
    """Metres -> uint8: valid pixels spread over ``1..255`` (near bright) between robust percentiles; invalid 0."""
    valid = depth > 0
    if not valid.any():
        return np.zeros(depth.shape, dtype=np.uint8)
    # Percentiles of a 1-in-4 subsample: the same robust range at a quarter of the cost.
    sub = depth[::2, ::2]
    sub_vals = sub[sub > 0]
    sample = sub_vals if sub_vals.size else depth[valid]
    lo, hi = _percentiles(sample, percentiles, wide=True)
    span = max(float(hi - lo), 1e-6)
    # Over the whole crop, then invalid pixels zeroed: cheaper than a gather and a scatter of the valid ones.
    # In place in the float64 array np.clip makes (lo and hi are float64): the same operations and values as
    # 255 - (clip - lo) * (254 / span), without three more arrays of the crop's size.
    v = np.clip(depth, lo, hi)
    v -= lo
    v *= 254.0 / span
    np.subtract(255.0, v, out=v)
    out = v.astype(np.uint8)
    out *= valid
    return out


#: Pixel step of the grid the table surface is fitted on: 1 pixel in 36 of a 224 x 224 crop, about 1,400 points.
_TABLE_STEP = 6
#: Fits of a plane, then of the quadric, each on the ``_TABLE_KEEP`` of the grid's pixels nearest the last
#: fit (a trimmed least squares: objects and raised scenery, a fraction of the crop, fall out).
_TABLE_REFITS = 3
_TABLE_KEEP = 0.7


def _quadric_terms(u: npt.NDArray[np.float64], v: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """``(n,)`` pixel coordinates -> ``(6, n)``: the terms u², v², uv, u, v, 1 of the table's quadric."""
    t = np.empty((6, u.size))
    np.multiply(u, u, out=t[0])
    np.multiply(v, v, out=t[1])
    np.multiply(u, v, out=t[2])
    t[3], t[4], t[5] = u, v, 1.0
    return t


@functools.lru_cache(maxsize=8)
def _grid_terms(h: int, w: int) -> npt.NDArray[np.float64]:
    """:func:`_quadric_terms` of every point of the fitting grid of an ``(h, w)`` crop, row by row (read-only)."""
    # np.nonzero's order (row by row) and arithmetic (integer index times the step in crop sides)
    k = _TABLE_STEP * (1.0 / max(h, w))
    rows, cols = len(range(0, h, _TABLE_STEP)), len(range(0, w, _TABLE_STEP))
    us = np.tile(np.arange(cols), rows) * np.float64(k)
    vs = np.repeat(np.arange(rows), cols) * np.float64(k)
    at = _quadric_terms(us, vs)
    at.setflags(write=False)
    return at


def height_above_table(depth: npt.NDArray[np.float32]) -> F32 | None:
    """Metres toward the camera from the dominant smooth surface of the valid pixels (the table).

    ``(H, W)`` metres (0 = invalid) -> ``(H, W)`` float32 (meaningless at invalid pixels), or ``None``
    with fewer than 6 valid pixels on the fitting grid. The surface is a quadric in pixel coordinates,
    not a plane, because a range image (Cornell's depth is each point's distance, not its z) of a flat
    table is curved. Trimmed least squares on a sub-grid, so that what stands on the table does not lift it.
    """
    h, w = depth.shape
    sub = depth[::_TABLE_STEP, ::_TABLE_STEP]
    m = sub > 0
    # Coordinates in units of the crop side keep the normal equations well conditioned.
    scale = 1.0 / max(h, w)
    if m.all():  # no hole on the grid (every Cornell crop): the terms of the whole grid, made once
        at = _grid_terms(h, w)
        z = sub.astype(np.float64).ravel()
    else:
        if int(m.sum()) < 6:
            return None
        vs, us = np.nonzero(m)
        at = _quadric_terms(us * (_TABLE_STEP * scale), vs * (_TABLE_STEP * scale))  # (6, n)
        z = sub[m].astype(np.float64)
    a = at.T
    keep = np.ones(z.size, dtype=bool)
    kth = int(_TABLE_KEEP * (z.size - 1))
    coef = np.zeros(6)
    # A plane first (columns u, v, 1): too stiff to bend towards a raised band, so the refits drop it;
    # then the quadric on the plane's inliers.
    for first in (3,) * _TABLE_REFITS + (0,) * _TABLE_REFITS:
        # Zeroing the trimmed points' terms leaves the sums of the kept ones; a boolean gather of rows costs 3x.
        wt = at[first:] * keep
        coef[:first] = 0.0
        try:  # normal equations: a 3x3 or 6x6 solve, a tenth of lstsq's SVD on this small a system
            coef[first:] = np.linalg.solve(wt @ a[:, first:], wt @ z)
        except np.linalg.LinAlgError:  # degenerate grid (one row or column of valid pixels)
            coef[first:] = np.linalg.lstsq(a[keep][:, first:], z[keep], rcond=None)[0]
        r = np.abs(z - coef @ at)
        keep = r <= np.partition(r, kth)[kth]
    # The surface is separable into a column term, a row term and the cross term u * v.
    u = np.arange(w, dtype=np.float64) * scale
    v = np.arange(h, dtype=np.float64) * scale
    col_term = (coef[0] * u * u + coef[3] * u + coef[5]).astype(np.float32)
    row_term = (coef[1] * v * v + coef[4] * v).astype(np.float32)
    surface = np.outer((coef[2] * v).astype(np.float32), u.astype(np.float32))
    surface += row_term[:, None]
    surface += col_term[None, :]
    surface -= depth
    return surface


#: Heights under this many robust sigmas of the table's noise are the table.
_NOISE_FLOOR = 2.0

#: A raised region is scenery, not an object, where it runs along more than this fraction of one crop side.
_BORDER_RUN = 0.5


def _scenery(raised: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """The connected regions of ``raised`` that run along more than ``_BORDER_RUN`` of a side of the crop.

    The back edge of Cornell's table enters every frame from the top as a band some 10 cm above the
    table: as bright as the objects, and where a network trusting depth placed its top grasp. An object
    at the crop's edge touches a side over its own width only.
    """
    n, labels = cv2.connectedComponents(raised.view(np.uint8), connectivity=4)
    if n <= 1:
        return np.zeros(raised.shape, dtype=bool)
    h, w = raised.shape
    run = np.zeros(n, dtype=bool)
    for side, length in ((labels[0], w), (labels[-1], w), (labels[:, 0], h), (labels[:, -1], h)):
        run |= np.bincount(side, minlength=n) > _BORDER_RUN * length
    run[0] = False  # the background label
    ids = np.flatnonzero(run)
    if ids.size == 0:  # most crops: nothing runs along a side
        return np.zeros(raised.shape, dtype=bool)
    # One comparison per scenery region (there are one or two) is cheaper than a gather over every pixel.
    scenery = labels == ids[0]
    for i in ids[1:]:
        scenery |= labels == i
    # and its rim, which the threshold that found it left out
    return np.asarray(cv2.dilate(scenery.view(np.uint8), np.ones((5, 5), np.uint8)) > 0)


def height_to_u8(depth: npt.NDArray[np.float32], top_percentile: float = 99.5) -> U8:
    """Metres -> uint8 by height above the table (:func:`height_above_table`): the table and below 1, the
    ``top_percentile`` of the heights (at least 6 robust sigmas of the table's noise) 255; invalid 0.
    Raised scenery along a side of the crop (:func:`_scenery`) is set to the table's level.

    Falls back to :func:`depth_to_u8` when too few pixels are valid to fit a table.
    """
    height = height_above_table(depth)
    if height is None:
        return depth_to_u8(depth)
    valid = depth > 0
    # Without holes (every Cornell crop) the valid heights are all of them, in the same order: no gathers.
    all_valid = bool(valid.all())
    heights = height.ravel() if all_valid else height[valid]
    noise = 1.4826 * float(_median(np.abs(heights[::4])))

    def top_of(vals: npt.NDArray[np.float32]) -> float:
        sample = vals[::4] if vals.size >= 256 else vals
        return max(float(_percentile(sample, top_percentile)), 6.0 * noise, 1e-6)

    top = top_of(heights)  # before the next line: heights may be a view of height
    if not all_valid:
        height[~valid] = 0.0
    height[_scenery(height > 0.2 * top)] = 0.0
    # A sensor's speckle (Kinect: a few mm) would be spread into texture the objects do not have.
    height = np.asarray(cv2.medianBlur(height, 5), dtype=np.float32)
    height[height < _NOISE_FLOOR * noise] = 0.0
    top = top_of(height.ravel() if all_valid else height[valid])
    # Over the whole crop, then invalid pixels zeroed: cheaper than a gather and a scatter of the valid ones.
    # In place, float32 throughout (top is a Python float): the values of 1 + clip(height, 0, top) * (254 / top).
    np.clip(height, 0.0, top, out=height)
    height *= 254.0 / top
    height += 1.0
    out = height.astype(np.uint8)
    if not all_valid:
        out[~valid] = 0
    return out


def crop_depth_u8(depth: F32 | StoredDepth, box: CropBox, spec: PreprocessSpec) -> U8:
    """:func:`crop_resize`'s depth channel alone: ``(H, W)`` metres (or as stored) -> ``(S, S)`` uint8,
    encoded by ``spec.depth_mode``."""
    # Nearest keeps holes as holes instead of blending them into the surface.
    raw = depth.values if isinstance(depth, StoredDepth) else depth
    sl = (slice(box.y0, box.y0 + box.side), slice(box.x0, box.x0 + box.side))
    # OpenCV reads the crop where it lies (a strided view): copying it out first cost as much as the resize.
    picked = cv2.resize(raw[sl], (spec.input_size,) * 2, interpolation=cv2.INTER_NEAREST)
    depth_c: F32 = depth.metres(picked) if isinstance(depth, StoredDepth) else np.asarray(picked, dtype=np.float32)
    return height_to_u8(depth_c) if spec.depth_mode == "table" else depth_to_u8(depth_c, spec.depth_percentiles)


def crop_resize(rgb: U8, depth: F32 | StoredDepth, box: CropBox, spec: PreprocessSpec) -> U8:
    """Crop first, then resize and combine: ``(H, W, 3)`` uint8 + ``(H, W)`` metres -> ``(S, S, C)`` uint8.

    ``depth`` may stay as stored (:class:`StoredDepth`): only the pixels the network sees are converted.
    """
    if rgb.shape[:2] != depth.shape[:2]:
        raise ImageDecodeError(f"rgb is {rgb.shape[1]}x{rgb.shape[0]} but depth is {depth.shape[1]}x{depth.shape[0]}")
    return combine_channels(crop_rgb(rgb, box, spec), crop_depth_u8(depth, box, spec), spec)


def crop_rgb(rgb: U8, box: CropBox, spec: PreprocessSpec) -> U8:
    """:func:`crop_resize`'s colour channels alone: ``(H, W, 3)`` uint8 -> ``(S, S, 3)`` uint8, area-averaged."""
    sl = (slice(box.y0, box.y0 + box.side), slice(box.x0, box.x0 + box.side))
    size = (spec.input_size, spec.input_size)
    if box.side > spec.input_size and box.side % spec.input_size:
        # A shrink by a non-integer factor: OpenCV's area resize sums in float32 for uint8 as for float32
        # pixels (the same template), then rounds; on float32 pixels it runs in 0.8x the time, conversions
        # included. Integer factors and enlargements take uint8-only paths (integer sums, fixed point) and
        # stay there. Bit for bit the same pixels (tests/service/test_preprocess_exact.py).
        crop = np.empty((box.side, box.side, rgb.shape[2]), dtype=np.float32)
        np.copyto(crop, rgb[sl], casting="unsafe")
        return np.asarray(cv2.convertScaleAbs(cv2.resize(crop, size, interpolation=cv2.INTER_AREA)), dtype=np.uint8)
    return np.asarray(cv2.resize(rgb[sl], size, interpolation=cv2.INTER_AREA), dtype=np.uint8)


def combine_channels(rgb_c: U8, d8: U8, spec: PreprocessSpec) -> U8:
    """``(S, S, 3)`` colour + ``(S, S)`` depth channel -> the network's ``(S, S, C)`` layout (``spec.layout``)."""
    if spec.layout == "rgd":
        out = rgb_c.copy()
        out[..., 2] = d8
        return out
    return np.concatenate([rgb_c, d8[..., None]], axis=2)


@functools.lru_cache(maxsize=16)
def _lut(spec: PreprocessSpec) -> F32:
    # (C, 256): the float value of every uint8 level per channel; a gather beats float arithmetic 3x.
    levels = np.arange(256, dtype=np.float32) / np.float32(255.0)
    mean = np.asarray(spec.mean, np.float32)[:, None]
    std = np.asarray(spec.std, np.float32)[:, None]
    lut = ((levels[None, :] - mean) / std).astype(np.float32)
    lut.setflags(write=False)
    return lut


def normalize(images: U8, spec: PreprocessSpec) -> F32:
    """``(S, S, C)`` or ``(N, S, S, C)`` uint8 -> float32 channels-first ``(x / 255 - mean) / std`` per channel."""
    if images.dtype != np.uint8 or images.shape[-1] != spec.channels:
        raise ValueError(f"expected uint8 (..., {spec.channels}) images, got {images.dtype} {images.shape}")
    lut = _lut(spec)
    out = np.empty((*images.shape[:-3], spec.channels, *images.shape[-3:-1]), dtype=np.float32)
    if images.ndim == 3:
        # One frame (the service's case): OpenCV's table look-up into each output plane, twice numpy's speed.
        for c, plane in enumerate(cv2.split(images)):
            cv2.LUT(plane, lut[c], dst=out[c])
        return out
    for c in range(spec.channels):
        np.take(lut[c], images[..., c], out=out[..., c, :, :])
    return out


def preprocess(rgb: U8, depth: F32 | StoredDepth, spec: PreprocessSpec) -> tuple[F32, CropBox]:
    """Decoded RGB-D -> network input ``(C, S, S)`` float32 and the crop that maps results back."""
    box = center_crop_box(rgb.shape[0], rgb.shape[1], spec)
    if rgb.shape[:2] != depth.shape[:2]:
        raise ImageDecodeError(f"rgb is {rgb.shape[1]}x{rgb.shape[0]} but depth is {depth.shape[1]}x{depth.shape[0]}")
    # normalize(crop_resize(...)) without the combined uint8 image: each plane goes through its table as it is.
    planes = [*cv2.split(crop_rgb(rgb, box, spec)), crop_depth_u8(depth, box, spec)]
    if spec.layout == "rgd":
        planes[2] = planes.pop()
    lut = _lut(spec)
    out = np.empty((spec.channels, spec.input_size, spec.input_size), dtype=np.float32)
    for c, plane in enumerate(planes):
        cv2.LUT(plane, lut[c], dst=out[c])
    return out, box
