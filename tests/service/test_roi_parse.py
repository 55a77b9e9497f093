"""``roi`` parsing, placement at the default crop's scale, the region's network input and its read-out (pure)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.card import CardError, ModelCard, load_card
from service.errors import BadInput
from service.grpc_gen.grasp.v1 import grasp_pb2 as pb
from service.preprocess import PreprocessSpec, center_crop_box
from service.region import (
    REGION_STRIDE,
    Roi,
    check_roi_allowed,
    parse_roi_json,
    parse_roi_text,
    region_box,
    region_input,
    region_scale,
    roi_from_proto,
)
from service.region_readout import decode_region_maps, grasp_categories, pooled_categories
from testsupport.tiny_model import LABELS, make_region_model

SPEC = PreprocessSpec()
BIG = 4096 * 4096


# --------------------------------------------------------------------------- parsing


@given(st.integers(0, 10_000), st.integers(0, 10_000), st.integers(1, 10_000), st.integers(1, 10_000))
def test_text_json_and_proto_agree(x: int, y: int, w: int, h: int) -> None:
    want = Roi(False, x, y, w, h)
    assert parse_roi_text(f"{x},{y},{w},{h}") == want
    assert parse_roi_text(f" {x} , {y},{w} ,{h} ") == want
    assert parse_roi_json({"x": x, "y": y, "width": w, "height": h}) == want
    assert roi_from_proto(pb.Roi(x=x, y=y, width=w, height=h), True) == want
    assert parse_roi_text(want.text()) == want


def test_full_and_absent() -> None:
    assert parse_roi_text("full") == parse_roi_text(" FULL ") == Roi.whole()
    assert parse_roi_json("full") == Roi.whole()
    assert parse_roi_json(None) is None
    assert roi_from_proto(pb.Roi(full=True), True) == Roi.whole()
    assert roi_from_proto(pb.Roi(), False) is None


@pytest.mark.parametrize(
    ("value", "words"),
    [
        ("", "four integers"),
        ("whole", "four integers"),
        ("1,2,3", "four integers"),
        ("1,2,3,4,5", "four integers"),
        ("1,2,3.5,4", "four integers"),
        ("-1,0,10,10", "outside the image"),
        ("0,0,0,10", "empty"),
        ("0,0,10,-3", "empty"),
    ],
)
def test_bad_text_says_why(value: str, words: str) -> None:
    with pytest.raises(BadInput, match=words):
        parse_roi_text(value)


@pytest.mark.parametrize(
    ("value", "words"),
    [
        ("half", '"full"'),
        (7, "int"),
        ([0, 0, 5, 5], "list"),
        ({"x": 0, "y": 0, "width": 5}, "missing height"),
        ({"x": 0, "y": 0, "width": 5, "height": 5, "z": 1}, "unknown z"),
        ({"x": 0, "y": 0, "width": 5.0, "height": 5}, "integers"),
        ({"x": True, "y": 0, "width": 5, "height": 5}, "integers"),
        ({"x": 0, "y": 0, "width": 0, "height": 5}, "empty"),
    ],
)
def test_bad_json_says_why(value: object, words: str) -> None:
    with pytest.raises(BadInput, match=words):
        parse_roi_json(value)


def test_empty_proto_rectangle_is_refused() -> None:
    with pytest.raises(BadInput, match="empty"):
        roi_from_proto(pb.Roi(), True)


def test_a_model_without_regions_refuses_roi_by_name() -> None:
    check_roi_allowed(None, "m", "1", False)
    check_roi_allowed(Roi.whole(), "m", "1", True)
    with pytest.raises(BadInput, match=r"model m 1 .*regions"):
        check_roi_allowed(Roi.whole(), "m", "1", False)


# --------------------------------------------------------------------------- placement and input


def test_scale_is_the_default_crops() -> None:
    assert region_scale(480, 640, SPEC) == 224 / 320 == 224 / center_crop_box(480, 640, SPEC).side
    box = region_box(Roi.whole(), 480, 640, SPEC, BIG)
    assert (box.out_w, box.out_h, box.pad_w, box.pad_h) == (448, 336, 448, 352)


@settings(max_examples=60, deadline=None)
@given(
    st.integers(16, 900),
    st.integers(16, 900),
    st.floats(0, 1),
    st.floats(0, 1),
    st.floats(0.01, 1),
    st.floats(0.01, 1),
)
def test_region_box_and_mapping_back(h: int, w: int, fx: float, fy: float, fw: float, fh: float) -> None:
    rw, rh = max(1, int(fw * w)), max(1, int(fh * h))
    x0, y0 = int(fx * (w - rw)), int(fy * (h - rh))
    box = region_box(Roi(False, x0, y0, rw, rh), h, w, SPEC, BIG)
    s = region_scale(h, w, SPEC)
    # the same scale as the default crop, up to rounding to whole pixels; padded to the stride
    assert abs(box.out_w - rw * s) <= 0.5 + 1e-9 and abs(box.out_h - rh * s) <= 0.5 + 1e-9
    assert box.pad_w % REGION_STRIDE == 0 and box.pad_h % REGION_STRIDE == 0
    assert 0 <= box.pad_w - box.out_w < REGION_STRIDE and 0 <= box.pad_h - box.out_h < REGION_STRIDE
    # the network's first and last pixel centres land inside the region, at its cv2.resize positions
    p = np.array([[0.0, 0.0, 0.3, 10.0, 20.0], [box.out_w - 1.0, box.out_h - 1.0, -0.2, 4.0, 8.0]])
    before = p.copy()
    img = box.to_image(p)
    np.testing.assert_array_equal(p, before)  # the input is not changed
    assert x0 - 0.5 <= img[0, 0] <= img[1, 0] <= x0 + rw - 0.5
    assert y0 - 0.5 <= img[0, 1] <= img[1, 1] <= y0 + rh - 0.5
    np.testing.assert_allclose(img[:, 2], p[:, 2])
    np.testing.assert_allclose(img[:, 3:] / p[:, 3:], box.scale)


@pytest.mark.parametrize(
    ("roi", "words"),
    [
        (Roi(False, 600, 0, 50, 10), "outside the image"),
        (Roi(False, 0, 470, 10, 11), "outside the image"),
        (Roi(False, 640, 480, 1, 1), "outside the image"),
    ],
)
def test_regions_outside_the_image_are_refused(roi: Roi, words: str) -> None:
    with pytest.raises(BadInput, match=words):
        region_box(roi, 480, 640, SPEC, BIG)


def test_too_many_pixels_at_that_scale_is_refused() -> None:
    # 448 x 352 network pixels for a whole 640 x 480 frame
    region_box(Roi.whole(), 480, 640, SPEC, 448 * 352)
    with pytest.raises(BadInput, match=r"too large.*max_image_pixels"):
        region_box(Roi.whole(), 480, 640, SPEC, 448 * 352 - 1)
    # a thin strip of a small image is seen magnified: its pixel count is counted at the network's scale
    with pytest.raises(BadInput, match="too large"):
        region_box(Roi(False, 0, 0, 1000, 30), 30, 1000, SPEC, 1000 * 30 * 4)


def test_region_input_matches_the_default_crop_inside_it() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 1.0, (480, 640)).astype(np.float32)
    crop = center_crop_box(480, 640, SPEC)
    box = region_box(Roi(False, crop.x0, crop.y0, crop.side, crop.side), 480, 640, SPEC, BIG)
    x, _ = region_input(rgb, depth, box, SPEC)
    assert x.shape == (3, 224, 224)  # 224 is already a multiple of 32
    from service.preprocess import preprocess

    want, _ = preprocess(rgb, depth, SPEC)
    np.testing.assert_array_equal(x, want)  # the default crop, asked for as a rectangle, is the default input
    full, _ = region_input(rgb, depth, region_box(Roi.whole(), 480, 640, SPEC, BIG), SPEC)
    assert full.shape == (3, 352, 448)
    assert not full[:, 336:].any()  # the padding is the channel means (0 after normalisation)


# --------------------------------------------------------------------------- read-out


def test_region_maps_decode_like_the_square_decoder() -> None:
    from service.readout import decode_dense

    rng = np.random.default_rng(1)
    maps = rng.uniform(0, 1, (5, 56, 56))
    want = decode_dense(maps, 224, 10, nms_radius=2, min_quality=0.0, subpixel=True)
    got = decode_region_maps(maps, 4.0, 224, 10, nms_radius=2, min_quality=0.0, subpixel=True)
    np.testing.assert_allclose(got[0], want[0])
    np.testing.assert_allclose(got[1], want[1])
    wide = decode_region_maps(
        rng.uniform(0, 1, (5, 30, 90)), 4.0, 224, None, nms_radius=2, min_quality=0.0, subpixel=True
    )
    assert len(wide[0]) > 10 and (wide[0][:, 0] > 4 * 56).any()  # peaks past a square map's side


def test_grasp_category_centre_and_rectangle() -> None:
    logits = np.zeros((3, 20, 40))
    logits[0, :, :20] = 5.0  # left half: label 0
    logits[1, :, 20:] = 5.0  # right half: label 1
    grasps = np.array([[4 * 10, 4 * 10, 0.0, 8.0, 8.0], [4 * 30, 4 * 10, 0.0, 8.0, 8.0]])
    cats = grasp_categories(logits, grasps, 4.0, LABELS, "centre")
    assert [c[0] for c in cats] == [LABELS[0], LABELS[1]] and all(c[1] > 0.9 for c in cats)
    # a rectangle straddling the border pools both halves: weaker than either centre
    straddle = np.array([[4 * 20 - 2, 4 * 10, 0.0, 8.0, 60.0]])
    ((label, score),) = grasp_categories(logits, straddle, 4.0, LABELS, "rectangle")
    ((_, centre_score),) = grasp_categories(logits, straddle, 4.0, LABELS, "centre")
    assert label in LABELS[:2] and score < 0.75 < centre_score
    with pytest.raises(ValueError, match="centre, rectangle"):
        grasp_categories(logits, grasps, 4.0, LABELS, "corner")


def test_pooled_categories_follow_quality() -> None:
    logits = np.zeros((3, 10, 10))
    logits[2, :, :5] = 6.0
    logits[0, :, 5:] = 6.0
    q = np.zeros((10, 10))
    q[:, 7] = 1.0  # only the right half holds grasps
    cats = pooled_categories(logits, q, LABELS)
    assert cats[0][0] == LABELS[0] and abs(sum(c[1] for c in cats) - 1) < 1e-9


# --------------------------------------------------------------------------- the card


def test_card_options_and_checks(tmp_path: Path) -> None:
    card = load_card(make_region_model(tmp_path, readout="rectangle"))
    assert card.regions and card.dense is not None and card.dense.category_readout == "rectangle"
    assert "category_readout" not in card.decode_options()  # not an argument of the grasp decoder
    raw = card.model_dump()
    plain = {**raw, "categories": [], "onnx": {**raw["onnx"], "class_map_output": None}}
    with pytest.raises(CardError, match="regions"):
        ModelCard.model_validate({**plain, "head": "multigrasp", "grid": 7, "dense": None}).check()
    with pytest.raises(CardError, match="class_map_output needs a dense head"):
        ModelCard.model_validate({**raw, "head": "multigrasp", "grid": 7, "dense": None, "regions": False}).check()
    with pytest.raises(CardError, match="categories"):
        ModelCard.model_validate({**raw, "categories": []}).check()


def test_a_region_suppresses_peaks_by_its_own_radius(tmp_path: Path) -> None:
    from service.card import DenseDecoding
    from service.region import RegionBox
    from service.region_readout import read_out

    card = load_card(make_region_model(tmp_path))
    maps = np.zeros((5, 12, 24))
    maps[1], maps[3], maps[4] = 1.0, 0.1, 0.1  # cos 2theta 1, height and width 0.1 of the input
    maps[0, 5, 5], maps[0, 5, 8] = 0.9, 0.8  # two peaks 3 map pixels apart
    box = RegionBox(0, 0, 96, 48, 96, 48, 96, 48)  # 1:1, map stride 4
    assert card.dense is None or card.dense.region_nms_radius == 4
    assert len(read_out({"grasp": maps}, box, card, top_k=5).params) == 1  # the default radius, 4: one grasp
    narrow = card.model_copy(update={"dense": DenseDecoding(region_nms_radius=2)})
    assert len(read_out({"grasp": maps}, box, narrow, top_k=5).params) == 2
    assert "region_nms_radius" not in card.decode_options()  # the default crop's decoder keeps nms_radius
