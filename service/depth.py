"""Depth as it is sent -> validated depth in metres, invalid pixels 0.

Encodings: 16-bit PNG (millimetres unless ``depth_scale`` says otherwise), float32 TIFF (metres),
``.npy`` (uint16 like PNG, float like TIFF) and raw arrays of the same types. :class:`StoredDepth`
keeps the pixels as stored until they are used.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from service.arrays import F32
from service.formats import DEFAULT_MAX_PIXELS, DEPTH_FORMATS, ImageDecodeError, ImageTooLargeError, check_header
from service.imdecode import decode_pixels


def decode_depth(data: bytes, depth_scale: float | None = None, max_pixels: int = DEFAULT_MAX_PIXELS) -> F32:
    """Depth bytes -> ``(H, W)`` float32 metres, invalid pixels 0.

    Formats: 16-bit PNG (millimetres unless ``depth_scale`` says otherwise:
    metres per unit), float32 TIFF (metres), ``.npy`` (uint16 like PNG, float
    like TIFF). ``depth_scale`` multiplies the stored values in every format.
    """
    return decode_stored_depth(data, depth_scale, max_pixels).metres()


def decode_stored_depth(
    data: bytes, depth_scale: float | None = None, max_pixels: int = DEFAULT_MAX_PIXELS
) -> StoredDepth:
    """As :func:`decode_depth`, but the pixels stay as stored until they are used (see :class:`StoredDepth`)."""
    if not data:
        raise ImageDecodeError("depth: empty image")
    fmt = check_header(data, max_pixels, "depth", DEPTH_FORMATS)
    if fmt == "NPY":
        arr = _load_npy(data, max_pixels)
    else:
        decoded = decode_pixels(data, fmt, "depth")
        if decoded is None or decoded.size == 0:
            raise ImageDecodeError("depth: not a decodable 16-bit PNG, float32 TIFF or .npy")
        arr = np.asarray(decoded)
    return stored_depth(arr, depth_scale=depth_scale, max_pixels=max_pixels)


def _load_npy(data: bytes, max_pixels: int) -> npt.NDArray[Any]:
    buf = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(buf)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _fortran, dtype = read_header(buf)
    except Exception as exc:  # numpy raises ValueError or others on garbage headers
        raise ImageDecodeError(f"depth: malformed .npy header ({exc})") from None
    if dtype.hasobject:
        raise ImageDecodeError("depth: .npy with Python objects is refused")
    if dtype not in (np.uint16, np.float32, np.float64):
        # Refused before loading: as_depth would refuse it after, but only once it sat in memory.
        raise ImageDecodeError(f"depth: expected uint16 (mm) or float32 (m), got {dtype}")
    if math.prod(shape) > max_pixels:  # exact: numpy's product wraps around for a forged shape
        raise ImageTooLargeError(f"depth: .npy of shape {shape} is larger than {max_pixels} pixels")
    buf.seek(0)
    try:
        return np.asarray(np.load(buf, allow_pickle=False))
    except Exception as exc:
        raise ImageDecodeError(f"depth: unreadable .npy ({exc})") from None


def as_depth(arr: npt.NDArray[Any], depth_scale: float | None = None, max_pixels: int = DEFAULT_MAX_PIXELS) -> F32:
    """Validate raw depth and convert to float32 metres with invalid pixels 0.

    uint16 is millimetres (``depth_scale`` default 0.001); floats are metres
    (default 1.0). A trailing channel axis of 1 is dropped.
    """
    return stored_depth(arr, depth_scale, max_pixels).metres()


@dataclass(frozen=True)
class StoredDepth:
    """A validated depth image as stored (``(H, W)`` uint16 or float) and the metres one stored unit is.

    Conversion to metres is per pixel, and cropping and nearest-neighbour resizing only pick pixels, so
    converting just the pixels that are used (the network's crop, a pose's window) gives exactly what
    converting the whole image first would: a 640 x 480 frame feeds 224 x 224 of them to the network.
    """

    values: npt.NDArray[Any]
    scale: float

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.values.shape)

    def metres(self, values: npt.NDArray[Any] | None = None) -> F32:
        """``values`` (default: all of them) in float32 metres, invalid pixels 0: :func:`as_depth`'s output."""
        v = self.values if values is None else values
        # Values past float32's range become inf and then 0 (invalid) in clean_depth: no warning needed for that.
        # The same values as clean_depth(v.astype(np.float32) * scale), in the one new array: x * 1 is x.
        with np.errstate(over="ignore", invalid="ignore"):
            d = v.astype(np.float32)
            if self.scale != 1.0:
                d *= np.float32(self.scale)
        d[~((d > 0) & (d < np.inf))] = 0.0
        return d

    def any_valid(self) -> bool:
        """``self.metres().any()``, without converting the image where the stored values tell."""
        v = self.values
        with np.errstate(over="ignore", under="ignore"):
            s = np.float32(self.scale)
            units_ok = np.float32(1.0) * s > 0 and np.float32(65535.0) * s < np.inf
        if v.dtype == np.uint16 and units_ok:
            return bool(v.any())  # every unit from 1 to 65535 is then a positive finite float32 depth
        if v.dtype == np.float32 and self.scale == 1.0:
            return bool(((v > 0) & (v < np.inf)).any())
        return bool(self.metres().any())


def stored_depth(
    arr: npt.NDArray[Any], depth_scale: float | None = None, max_pixels: int = DEFAULT_MAX_PIXELS
) -> StoredDepth:
    """:func:`as_depth`'s checks, without the conversion (see :class:`StoredDepth`)."""
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise ImageDecodeError(f"depth: expected one channel (H, W), got shape {tuple(arr.shape)}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ImageDecodeError("depth: zero-sized image")
    if arr.shape[0] * arr.shape[1] > max_pixels:
        raise ImageTooLargeError(f"depth: {arr.shape[1]}x{arr.shape[0]} pixels is more than {max_pixels}")
    if arr.dtype == np.uint16:
        scale = 0.001 if depth_scale is None else depth_scale
    elif arr.dtype in (np.float32, np.float64):
        scale = 1.0 if depth_scale is None else depth_scale
    else:
        raise ImageDecodeError(f"depth: expected uint16 (mm) or float32 (m), got {arr.dtype}")
    if not np.isfinite(scale) or scale <= 0:
        raise ImageDecodeError(f"depth: depth_scale must be a positive number, got {depth_scale}")
    return StoredDepth(arr, float(scale))


def clean_depth(depth: npt.NDArray[Any]) -> F32:
    """Copy of ``depth`` as float32 with NaN, inf, zero and negative values set to 0."""
    d = np.asarray(depth, dtype=np.float32)
    # NaN fails both comparisons, so one pass catches NaN, inf, zero and negatives.
    return np.where((d > 0) & (d < np.inf), d, np.float32(0.0)).astype(np.float32, copy=False)
