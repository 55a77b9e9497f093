"""RGB-D decoding and preprocessing on real files and hand-made images."""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from service import geometry as g
from service import preprocess as pp

SPEC = pp.PreprocessSpec()


def png_bytes(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def test_decode_real_cornell_pair(cornell_root: Path) -> None:
    rgb_bytes = (cornell_root / "01" / "pcd0100r.png").read_bytes()
    depth_bytes = (cornell_root / "01" / "pcd0100d.tiff").read_bytes()
    rgb = pp.decode_rgb(rgb_bytes)
    depth = pp.decode_depth(depth_bytes)
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    assert np.array_equal(rgb, cv2.imread(str(cornell_root / "01" / "pcd0100r.png"))[..., ::-1])
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    assert 0.5 < float(np.median(depth)) < 2.5  # metres
    x, box = pp.preprocess(rgb, depth, SPEC)
    assert x.shape == (3, 224, 224) and x.dtype == np.float32
    assert box == pp.CropBox(x0=160, y0=80, side=320, out_size=224)


def test_depth_formats_agree() -> None:
    rng = np.random.default_rng(1)
    mm = rng.integers(500, 2000, size=(40, 50)).astype(np.uint16)
    mm[3, 4] = 0
    metres = mm.astype(np.float32) / 1000
    from_png = pp.decode_depth(png_bytes(mm))
    ok, tiff = cv2.imencode(".tiff", metres)
    assert ok
    from_tiff = pp.decode_depth(tiff.tobytes())
    buf = io.BytesIO()
    np.save(buf, mm)
    from_npy = pp.decode_depth(buf.getvalue())
    for d in (from_png, from_tiff, from_npy):
        assert d.dtype == np.float32
        assert np.allclose(d, metres, atol=1e-6)
        assert d[3, 4] == 0.0
    # depth_scale: metres per stored unit.
    assert np.allclose(pp.decode_depth(png_bytes(mm), depth_scale=0.0001), metres / 10, atol=1e-6)


def test_invalid_depth_becomes_zero() -> None:
    d = np.array([[1.0, np.nan, np.inf], [-np.inf, -0.5, 0.0]], dtype=np.float32)
    out = pp.clean_depth(d)
    assert np.array_equal(out, np.array([[1.0, 0, 0], [0, 0, 0]], dtype=np.float32))
    assert np.isnan(d[0, 1])  # input untouched


def test_depth_to_u8_near_is_bright_and_holes_stay_zero() -> None:
    d = np.tile(np.linspace(0.5, 1.5, 100, dtype=np.float32), (10, 1))
    d[:, 50] = 0.0
    u = pp.depth_to_u8(d, (0.0, 100.0))
    assert u[0, 0] == 255 and u[0, 99] == 1
    assert np.all(u[:, 50] == 0)
    assert np.all(u[:, 51:] >= 1)
    assert pp.depth_to_u8(np.zeros((4, 4), np.float32)).max() == 0


def test_rgd_puts_depth_in_blue_and_rgbd_adds_a_channel() -> None:
    rgb = np.full((48, 64, 3), (10, 20, 30), np.uint8)
    depth = np.ones((48, 64), np.float32)
    box = pp.center_crop_box(48, 64, SPEC)
    rgd = pp.crop_resize(rgb, depth, box, SPEC)
    assert rgd.shape == (224, 224, 3)
    assert np.all(rgd[..., 0] == 10) and np.all(rgd[..., 1] == 20) and np.all(rgd[..., 2] >= 1)
    spec4 = pp.PreprocessSpec.for_layout("rgbd")
    rgbd = pp.crop_resize(rgb, depth, box, spec4)
    assert rgbd.shape == (224, 224, 4) and np.all(rgbd[..., 2] == 30)
    x = pp.normalize(rgbd, spec4)
    assert x.shape == (4, 224, 224)
    assert x[0, 0, 0] == pytest.approx((10 / 255 - spec4.mean[0]) / spec4.std[0], abs=1e-6)


def test_normalize_batch_layout() -> None:
    imgs = np.random.default_rng(0).integers(0, 256, (2, 8, 8, 3), dtype=np.uint8)
    x = pp.normalize(imgs, SPEC)
    assert x.shape == (2, 3, 8, 8)
    assert x[1, 2, 3, 4] == pytest.approx((imgs[1, 3, 4, 2] / 255 - SPEC.mean[2]) / SPEC.std[2], abs=1e-6)


@pytest.mark.parametrize(("h", "w", "side"), [(480, 640, 320), (1024, 1024, 683), (720, 1280, 480), (7, 5, 3)])
def test_center_crop_for_any_size(h: int, w: int, side: int) -> None:
    box = pp.center_crop_box(h, w, SPEC)
    assert box.side == side
    assert box.x0 >= 0 and box.x0 + box.side <= w and box.y0 >= 0 and box.y0 + box.side <= h
    assert abs((box.x0 + box.side / 2) - w / 2) <= 0.5 and abs((box.y0 + box.side / 2) - h / 2) <= 0.5


@given(
    st.integers(10, 2000),
    st.integers(10, 2000),
    st.tuples(*[st.floats(-100, 100, allow_nan=False)] * 2),
)
def test_crop_box_maps_are_inverse(h: int, w: int, xy: tuple[float, float]) -> None:
    box = pp.center_crop_box(h, w, SPEC)
    p = np.array([xy[0], xy[1], 0.3, 12.0, 30.0])
    assert np.allclose(box.to_network(box.to_image(p)), p)
    assert np.allclose(box.to_image(box.to_network(p)), p)


@pytest.mark.parametrize(("h", "w"), [(480, 640), (720, 1280), (1024, 1024), (300, 200)])
def test_inverse_mapping_matches_the_pixels(h: int, w: int) -> None:
    # A bright blob at a known place in the sent image must show up where
    # CropBox.to_network says, and map back exactly.
    box = pp.center_crop_box(h, w, SPEC)
    cx, cy = box.x0 + box.side * 0.37, box.y0 + box.side * 0.61
    rgb = np.zeros((h, w, 3), np.uint8)
    r = max(2, box.side // 40)
    cv2.circle(rgb, (round(cx), round(cy)), r, (255, 255, 255), -1)
    cx, cy = round(cx), round(cy)  # the drawn blob's true centre
    depth = np.ones((h, w), np.float32)
    net = pp.crop_resize(rgb, depth, box, SPEC)[..., 0].astype(np.float64)
    ys, xs = np.mgrid[0 : net.shape[0], 0 : net.shape[1]]
    u, v = (net * xs).sum() / net.sum(), (net * ys).sum() / net.sum()
    expected = box.to_network([cx, cy, 0.0, 1.0, 1.0])
    assert u == pytest.approx(expected[g.X], abs=0.15)
    assert v == pytest.approx(expected[g.Y], abs=0.15)
    back = box.to_image([u, v, 0.0, 1.0, 1.0])
    assert back[g.X] == pytest.approx(cx, abs=0.15 * box.scale)


def _png_header(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk


def test_decompression_bomb_refused_from_header() -> None:
    bomb = _png_header(100_000, 100_000) + b"\x00" * 64
    with pytest.raises(pp.ImageTooLargeError, match="100000x100000"):
        pp.decode_rgb(bomb)
    with pytest.raises(pp.ImageTooLargeError):
        pp.decode_depth(bomb)
    assert pp.declared_size(bomb) == (100_000, 100_000)


def test_declared_size_of_real_formats(tmp_path: Path) -> None:
    img = np.zeros((37, 53, 3), np.uint8)
    for ext in (".png", ".jpg", ".tiff"):
        ok, buf = cv2.imencode(ext, img)
        assert ok
        assert pp.declared_size(buf.tobytes()) == (53, 37), ext


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"", "empty"),
        (b"not an image at all", "not a decodable"),
        (b"\x89PNG\r\n\x1a\n" + b"\x00" * 30, "not a decodable"),
    ],
)
def test_bad_rgb_bytes(data: bytes, match: str) -> None:
    with pytest.raises(pp.ImageDecodeError, match=match):
        pp.decode_rgb(data)


def test_wrong_kinds_of_images_are_refused() -> None:
    with pytest.raises(pp.ImageDecodeError, match="8-bit"):
        pp.decode_rgb(png_bytes(np.zeros((4, 4, 3), np.uint16)))
    with pytest.raises(pp.ImageDecodeError, match="3 channels"):
        pp.decode_rgb(png_bytes(np.zeros((4, 4, 4), np.uint8)))
    with pytest.raises(pp.ImageDecodeError, match="one channel"):
        pp.decode_depth(png_bytes(np.zeros((4, 4, 3), np.uint16)))
    with pytest.raises(pp.ImageDecodeError, match="uint16"):
        pp.as_depth(np.zeros((4, 4), np.int32))
    with pytest.raises(pp.ImageDecodeError, match="zero-sized"):
        pp.as_rgb(np.zeros((0, 4, 3), np.uint8))
    with pytest.raises(pp.ImageDecodeError, match="positive"):
        pp.as_depth(np.ones((4, 4), np.uint16), depth_scale=-1.0)
    with pytest.raises(pp.ImageDecodeError, match="objects"):
        buf = io.BytesIO()
        np.save(buf, np.array([[None]], dtype=object), allow_pickle=True)
        pp.decode_depth(buf.getvalue())
    with pytest.raises(pp.ImageDecodeError, match=r"rgb is 4x4 but depth is 5x4"):
        pp.crop_resize(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 5), np.float32), pp.CropBox(0, 0, 4, 8), SPEC)


def test_grey_png_becomes_three_channels() -> None:
    grey = np.arange(16, dtype=np.uint8).reshape(4, 4)
    rgb = pp.decode_rgb(png_bytes(grey))
    assert rgb.shape == (4, 4, 3) and np.array_equal(rgb[..., 1], grey)


def test_spec_round_trips_through_dict_and_validates() -> None:
    spec = pp.PreprocessSpec.for_layout("rgbd", input_size=96)
    assert pp.PreprocessSpec.from_dict(spec.to_dict()) == spec
    with pytest.raises(ValueError, match="layout must be one of"):
        pp.PreprocessSpec(layout="bgr")
    with pytest.raises(ValueError, match="needs 4"):
        pp.PreprocessSpec(layout="rgbd")
