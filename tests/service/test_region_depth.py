"""The depth plane of a region (tiles of the default crop's size) and the read-out's preference for what stands
above the table."""

from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from service.card import load_card
from service.inputs import decode_images
from service.preprocess import PreprocessSpec, height_to_u8
from service.region import (
    Roi,
    _nearest_centre_spans,
    _tile_origins,
    region_box,
    region_input,
    table_heights_u8,
)
from service.region_readout import rank_raised_first, supported_cells
from service.settings import BUNDLED_MODELS
from training.data.records import read_cornell_rectangles

SPEC = PreprocessSpec(depth_mode="table")


def _table(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A tilted table at about 0.7 m with sensor noise and one 3 cm box on it."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w]
    depth = 0.7 + 0.0004 * v + 0.0001 * u + rng.normal(0, 0.001, (h, w))
    depth[h // 3 : h // 3 + 20, w // 2 : w // 2 + 30] -= 0.03
    return depth.astype(np.float32)


@given(st.integers(1, 2000), st.integers(1, 300))
def test_tiles_cover_the_region_and_each_pixel_has_one_tile(n: int, tile: int) -> None:
    t = min(tile, n)
    origins = _tile_origins(n, t)
    assert origins[0] == 0 and origins[-1] + t == n
    assert all(b - a <= t for a, b in itertools.pairwise(origins))  # no gap between tiles
    spans = _nearest_centre_spans(origins, t, n)
    assert spans[0][0] == 0 and spans[-1][1] == n
    assert all(a[1] == b[0] for a, b in itertools.pairwise(spans))  # side by side, no overlap
    for o, (a, b) in zip(origins, spans, strict=True):
        assert o <= a <= b <= o + t  # a pixel is taken from a tile that holds it


@pytest.mark.parametrize("shape", [(224, 224), (100, 224), (224, 60), (37, 41)])
def test_a_region_no_larger_than_the_default_crop_is_encoded_as_the_default_crop(shape: tuple[int, int]) -> None:
    depth = _table(*shape)
    np.testing.assert_array_equal(table_heights_u8(depth.copy(), 224), height_to_u8(depth.copy()))


def test_a_wide_region_is_encoded_tile_by_tile() -> None:
    depth = _table(336, 896)
    got = table_heights_u8(depth.copy(), 224)
    # the tile at x 224..448 of the first row of tiles, as the default crop would see it
    want = height_to_u8(np.ascontiguousarray(depth[0:224, 224:448]))
    np.testing.assert_array_equal(got[0:168, 224:448], want[0:168])
    assert (got[115:129, 451:475] > 1).all()  # the box (its inside: the 5 x 5 median blurs its rim) stands out


def test_the_objects_of_whole_cornell_frames_stand_out_of_the_depth_plane(cornell_root: Path) -> None:
    # Before the tiles (one table fitted over the whole frame, floor and scenery included), the labelled grasps
    # of 44 of these 68 frames had nothing raised near them: the noise estimate rose above the objects' height.
    card = load_card(BUNDLED_MODELS / "default.json")
    spec = card.spec()
    assert spec.depth_mode == "table"
    none_near = 0
    frames = sorted(cornell_root.glob("*/pcd*r.png"))
    assert len(frames) >= 60
    for png in frames:
        rgb, depth = decode_images(png.read_bytes(), png.with_name(png.name.replace("r.png", "d.tiff")).read_bytes())
        box = region_box(Roi.whole(), rgb.shape[0], rgb.shape[1], spec, 1 << 30)
        _, box = region_input(rgb, depth, box, spec)
        assert box.raised is not None and box.raised.shape == (box.out_h, box.out_w)
        corners, _ = read_cornell_rectangles(png.with_name(png.name.replace("r.png", "cpos.txt")))
        centres = np.asarray(corners).mean(axis=1)
        u = np.clip(np.round((centres[:, 0] + 0.5) / box.sx - 0.5).astype(int), 0, box.out_w - 1)
        v = np.clip(np.round((centres[:, 1] + 0.5) / box.sy - 0.5).astype(int), 0, box.out_h - 1)
        near = cv2.dilate(box.raised.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
        none_near += not near[v, u].any()
    assert none_near <= 8, f"{none_near} of {len(frames)} frames with nothing raised near their grasps"


def test_without_depth_nothing_is_raised() -> None:
    rgb = np.full((480, 640, 3), 128, np.uint8)
    box = region_box(Roi.whole(), 480, 640, SPEC, 1 << 30)
    _, box = region_input(rgb, np.zeros((480, 640), np.float32), box, SPEC)
    assert box.raised is not None and not box.raised.any()
    _, box = region_input(rgb, _table(480, 640), box, PreprocessSpec(depth_mode="range"))
    assert box.raised is None  # a range encoding has no table to stand on


def test_supported_cells_are_the_raised_cells_and_their_neighbours() -> None:
    raised = np.zeros((40, 64), bool)
    raised[17, 33] = True  # cell (2, 4) at stride 8
    cells = supported_cells(raised, 8, (5, 8))
    assert cells.shape == (5, 8)
    assert np.argwhere(cells).tolist() == [[r, c] for r in (1, 2, 3) for c in (3, 4, 5)]


def test_grasps_near_something_raised_rank_first_and_nothing_raised_changes_nothing() -> None:
    maps = np.zeros((5, 6, 10))
    maps[0, 1, 1] = 0.9  # the model's best: on the floor
    maps[0, 4, 8] = 0.4  # beside the object
    raised = np.zeros((48, 80), bool)
    raised[36:40, 64:70] = True  # the object, in cell (4, 8) at stride 8
    before = maps.copy()
    gated = rank_raised_first(maps, raised, 8)
    np.testing.assert_array_equal(maps, before)  # the caller's maps are not changed
    assert gated[0, 1, 1] == 0.0 and gated[0, 4, 8] == 0.4
    np.testing.assert_array_equal(gated[1:], maps[1:])
    np.testing.assert_array_equal(rank_raised_first(maps, np.zeros_like(raised), 8), maps)
