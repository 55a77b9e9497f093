"""A gRPC raw frame reaches the network input with one copy of each image: the read of its protobuf bytes
field (which the protobuf API always copies). Every later step works on views of those bytes."""

from __future__ import annotations

import tracemalloc
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from grasp_client import Frame
from grasp_client.grpc_transport import build_request
from grasp_client.http_transport import DetectOptions
from service import preprocess as pp
from service.grpc_server import image_from_proto
from service.grpc_stream import parse_request
from service.inputs import decode_stored


def _owner(a: Any) -> Any:
    """The object at the end of ``a``'s chain of bases (what its memory belongs to)."""
    while isinstance(a, np.ndarray) and a.base is not None:
        a = a.base
    return a


def test_raw_frame_to_network_input_copies_each_image_once(cornell_root: Path) -> None:
    stem = cornell_root / "01" / "pcd0100"
    rgb = np.ascontiguousarray(cv2.imread(f"{stem}r.png")[..., ::-1])
    mm = np.round(cv2.imread(f"{stem}d.tiff", cv2.IMREAD_UNCHANGED) * 1000).astype(np.uint16)
    wire = build_request(Frame(rgb, mm), DetectOptions(), encoding="raw").SerializeToString()
    spec = pp.PreprocessSpec()

    def wire_to_input() -> tuple[np.ndarray, np.ndarray, Any, np.ndarray]:
        req = parse_request(wire)
        rgb_in = image_from_proto(req.rgb, "rgb", 1 << 24)
        depth_in = image_from_proto(req.depth, "depth", 1 << 24)
        rgb_a, depth_s = decode_stored(rgb_in, depth_in)
        return rgb_in, depth_in, (rgb_a, depth_s), pp.preprocess(rgb_a, depth_s, spec)[0]

    wire_to_input()  # warm: look-up tables and caches are not the frame's
    tracemalloc.start()
    try:
        rgb_in, depth_in, (rgb_a, depth_s), x = wire_to_input()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # The arrays are views of one bytes object each, the field's value: that is the one copy.
    for arr, want in ((rgb_in, rgb), (depth_in, mm)):
        owner = _owner(arr)
        assert isinstance(owner, bytes) and len(owner) == want.nbytes and np.array_equal(arr, want)
    # Validation keeps them as they are: no copy.
    assert np.shares_memory(rgb_a, rgb_in) and np.shares_memory(depth_s.values, depth_in)
    assert np.array_equal(x, pp.preprocess(rgb, mm.astype(np.float32) * np.float32(0.001), spec)[0])
    # Beyond the two field reads, the network input and the float32 colour crop that crop_rgb resizes (its
    # fastest exact path, freed before the depth is read), less than one more depth image's worth of memory
    # was ever held at once: a second copy of either image would not fit.
    box = pp.center_crop_box(rgb.shape[0], rgb.shape[1], spec)
    crop_f32 = box.side * box.side * 3 * 4
    assert peak < rgb.nbytes + mm.nbytes + x.nbytes + crop_f32 + mm.nbytes, peak
