"""The load test's payloads: the frames (real or synthetic) and the wire-level ``sequence`` patch."""

from __future__ import annotations

import functools

from grasp_client.frames import Frame, dataset_frames, synthetic_frame
from grasp_client.loadtest.config import LoadConfig


@functools.lru_cache(maxsize=4)
def _synthetic_frames(seed: int, n: int) -> tuple[Frame, ...]:
    # Kept (with their encoded bytes) across the runs of a sweep: making and encoding them takes a while.
    return tuple(synthetic_frame(seed + i) for i in range(n))


def load_frames(cfg: LoadConfig) -> tuple[list[Frame], str]:
    if cfg.data is not None:
        frames = dataset_frames(cfg.data, cfg.max_payloads)
        what = f"{len(frames)} real frames from {cfg.data}"
    else:
        frames = list(_synthetic_frames(cfg.seed, min(cfg.max_payloads, 8)))
        what = f"{len(frames)} synthetic 640x480 frames"
    if cfg.transport == "http":
        what += ", multipart " if cfg.http_body == "multipart" else ", JSON base64 "
        what += "PNG RGB + TIFF/PNG depth" if cfg.data is not None else "PNG RGB + 16-bit PNG depth"
    else:
        what += ", raw pixels" if cfg.encoding == "raw" else ", encoded PNG + TIFF/PNG"
    return frames, what


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def with_sequence(serialized: bytes, sequence: int) -> bytes:
    """A serialized ``DetectRequest`` with its ``sequence`` (field 7, varint) set.

    Protobuf parsers keep the last value of a repeated singular field, so
    appending the field sets it without re-serializing megabytes of pixels per frame."""
    return serialized + b"\x38" + _varint(sequence)
