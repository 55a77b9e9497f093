"""Image bytes <-> pixels for the client, with OpenCV only where it cannot be helped.

The client's install has no image library (``pip install grasp-client``);
``pip install 'grasp-client[images]'`` adds OpenCV. Without it:

* encoding still works: RGB uint8 and uint16 depth become PNG through zlib
  (:func:`png_bytes`), float depth becomes ``.npy`` (the service takes both);
  JPEG needs OpenCV;
* decoding a PNG/JPEG/TIFF file into pixels needs OpenCV (``.npy`` does not),
  so a frame given as files travels as the files' own bytes instead
  (:func:`can_decode`; the gRPC transport checks it).

With OpenCV installed its encoders are used, as before this split, so payloads
are the same bytes whether the client came alone or with the project.
"""

from __future__ import annotations

import io
import struct
import zlib
from functools import cache
from types import ModuleType
from typing import Any

import numpy as np
import numpy.typing as npt

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
EXTRA_HINT = "pip install 'grasp-client[images]' (OpenCV)"


class MissingCodec(ImportError):
    """The operation needs OpenCV, which the client's own install leaves out."""


@cache
def _cv2() -> ModuleType | None:
    try:
        import cv2
    except ImportError:
        return None
    return cv2


def can_decode() -> bool:
    """Whether PNG/JPEG/TIFF bytes can be decoded here (OpenCV installed)."""
    return _cv2() is not None


def _need_cv2(what: str) -> ModuleType:
    cv2 = _cv2()
    if cv2 is None:
        raise MissingCodec(f"{what} needs OpenCV: {EXTRA_HINT}")
    return cv2


def png_bytes(arr: npt.NDArray[Any]) -> bytes:
    """PNG of an ``(H, W, 3)`` uint8 RGB or ``(H, W)`` uint8/uint16 image, with zlib only (no filter)."""
    a = np.asarray(arr)
    if a.ndim == 3 and a.shape[2] == 3 and a.dtype == np.uint8:
        colour_type, bit_depth = 2, 8
    elif a.ndim == 2 and a.dtype in (np.uint8, np.uint16):
        colour_type, bit_depth = 0, 8 * a.dtype.itemsize
    else:
        raise ValueError(f"PNG without OpenCV takes (H, W, 3) uint8 or (H, W) uint8/uint16, got {a.dtype} {a.shape}")
    h, w = a.shape[:2]
    rows = np.ascontiguousarray(a.astype(a.dtype.newbyteorder(">"), copy=False)).view(np.uint8).reshape(h, -1)
    scanlines = np.zeros((h, rows.shape[1] + 1), np.uint8)  # a leading 0 per row: filter type "none"
    scanlines[:, 1:] = rows

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    header = struct.pack(">IIBBBBB", w, h, bit_depth, colour_type, 0, 0, 0)
    return (
        PNG_SIGNATURE
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(scanlines.tobytes(), 1))
        + chunk(b"IEND", b"")
    )


def encode_png(arr: npt.NDArray[Any], rgb: bool) -> bytes:
    """PNG bytes of an RGB uint8 image (``rgb=True``) or a uint16 depth map in millimetres."""
    cv2 = _cv2()
    if cv2 is None:
        return png_bytes(arr)
    img = arr[..., ::-1] if rgb and arr.ndim == 3 else arr
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError("could not encode PNG")
    return bytes(buf.tobytes())


def encode_jpeg(rgb: npt.NDArray[np.uint8], quality: int = 90) -> bytes:
    cv2 = _need_cv2("JPEG encoding")
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("could not encode JPEG")
    return bytes(buf.tobytes())


def npy_bytes(arr: npt.NDArray[Any]) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def depth_to_bytes(depth: npt.NDArray[Any]) -> bytes:
    """Encoded depth that keeps its units: uint16 -> 16-bit PNG (mm), float -> float32 TIFF (m), or
    ``.npy`` without OpenCV."""
    if depth.dtype == np.uint16:
        return encode_png(depth, rgb=False)
    d = np.ascontiguousarray(depth, dtype=np.float32)
    cv2 = _cv2()
    if cv2 is None:
        return npy_bytes(d)
    ok, buf = cv2.imencode(".tiff", d)
    if not ok:
        raise ValueError("could not encode TIFF")
    return bytes(buf.tobytes())


def decode(data: bytes, what: str) -> npt.NDArray[Any]:
    """Pixels of ``.npy`` bytes (always) or PNG/JPEG/TIFF bytes (with OpenCV), colour in OpenCV's BGR."""
    if data[:6] == b"\x93NUMPY":
        return np.asarray(np.load(io.BytesIO(data), allow_pickle=False))
    cv2 = _need_cv2(f"decoding the {what} image")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{what}: bytes are not a decodable image")
    return np.asarray(img)
