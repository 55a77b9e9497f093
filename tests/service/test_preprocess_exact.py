"""The faster preprocessing gives the network exactly the input it gave before, on every real Cornell frame.

The references below are the implementations these replaced (``cv2.resize`` nearest of a copied crop, two
partitions for two percentiles, ``np.take`` normalisation, the uint8 area resize, the height channel with its
gathers and its fit on a grid built per frame, depth converted out of place) or numpy itself (``np.percentile``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from service import depth as dp
from service import imdecode
from service import preprocess as pp


def ref_depth_to_u8(depth: np.ndarray, percentiles: tuple[float, float]) -> np.ndarray:
    valid = depth > 0
    if not valid.any():
        return np.zeros(depth.shape, dtype=np.uint8)
    sub = depth[::2, ::2]
    sub_vals = sub[sub > 0]
    sample = sub_vals if sub_vals.size else depth[valid]
    lo, hi = np.percentile(sample, percentiles)
    span = max(float(hi - lo), 1e-6)
    out = (255.0 - (np.clip(depth, lo, hi) - lo) * (254.0 / span)).astype(np.uint8)
    out[~valid] = 0
    return out


def ref_height_above_table(depth: np.ndarray) -> np.ndarray | None:
    step, keep_fraction, refits = 6, 0.7, 3
    h, w = depth.shape
    sub = depth[::step, ::step]
    m = sub > 0
    if int(m.sum()) < 6:
        return None
    vs, us = np.nonzero(m)
    scale = 1.0 / max(h, w)
    at = pp._quadric_terms(us * (step * scale), vs * (step * scale))
    a = at.T
    z = sub[m].astype(np.float64)
    keep = np.ones(z.size, dtype=bool)
    kth = int(keep_fraction * (z.size - 1))
    coef = np.zeros(6)
    for first in (3,) * refits + (0,) * refits:
        wt = at[first:] * keep
        coef[:first] = 0.0
        try:
            coef[first:] = np.linalg.solve(wt @ a[:, first:], wt @ z)
        except np.linalg.LinAlgError:
            coef[first:] = np.linalg.lstsq(a[keep][:, first:], z[keep], rcond=None)[0]
        r = np.abs(z - coef @ at)
        keep = r <= np.partition(r, kth)[kth]
    u = np.arange(w, dtype=np.float64) * scale
    v = np.arange(h, dtype=np.float64) * scale
    col_term = (coef[0] * u * u + coef[3] * u + coef[5]).astype(np.float32)
    row_term = (coef[1] * v * v + coef[4] * v).astype(np.float32)
    surface = np.outer((coef[2] * v).astype(np.float32), u.astype(np.float32))
    surface += row_term[:, None]
    surface += col_term[None, :]
    surface -= depth
    return surface


def ref_height_to_u8(depth: np.ndarray, top_percentile: float = 99.5) -> np.ndarray:
    height = ref_height_above_table(depth)
    if height is None:
        return ref_depth_to_u8(depth, (1.0, 99.0))
    valid = depth > 0
    heights = height[valid]
    noise = 1.4826 * float(np.median(np.abs(heights[::4])))

    def top_of(vals: np.ndarray) -> float:
        sample = vals[::4] if vals.size >= 256 else vals
        return max(float(np.percentile(sample, top_percentile)), 6.0 * noise, 1e-6)

    height[~valid] = 0.0
    height[pp._scenery(height > 0.2 * top_of(heights))] = 0.0
    height = np.asarray(cv2.medianBlur(height, 5), dtype=np.float32)
    height[height < pp._NOISE_FLOOR * noise] = 0.0
    top = top_of(height[valid])
    out = (1.0 + np.clip(height, 0.0, top) * (254.0 / top)).astype(np.uint8)
    out[~valid] = 0
    return out


def ref_metres(depth: dp.StoredDepth, values: np.ndarray | None = None) -> np.ndarray:
    v = depth.values if values is None else values
    with np.errstate(over="ignore", invalid="ignore"):
        d = v.astype(np.float32) * np.float32(depth.scale)
    return np.where((d > 0) & (d < np.inf), d, np.float32(0.0)).astype(np.float32, copy=False)


def ref_crop_rgb(rgb: np.ndarray, box: pp.CropBox, spec: pp.PreprocessSpec) -> np.ndarray:
    sl = (slice(box.y0, box.y0 + box.side), slice(box.x0, box.x0 + box.side))
    return np.asarray(cv2.resize(rgb[sl], (spec.input_size,) * 2, interpolation=cv2.INTER_AREA))


def ref_crop_depth_u8(depth: Any, box: pp.CropBox, spec: pp.PreprocessSpec) -> np.ndarray:
    sl = (slice(box.y0, box.y0 + box.side), slice(box.x0, box.x0 + box.side))
    raw = depth.values if isinstance(depth, dp.StoredDepth) else depth
    picked = cv2.resize(np.ascontiguousarray(raw[sl]), (spec.input_size,) * 2, interpolation=cv2.INTER_NEAREST)
    depth_c = ref_metres(depth, picked) if isinstance(depth, dp.StoredDepth) else np.asarray(picked, dtype=np.float32)
    return ref_height_to_u8(depth_c) if spec.depth_mode == "table" else ref_depth_to_u8(depth_c, spec.depth_percentiles)


def ref_normalize(images: np.ndarray, spec: pp.PreprocessSpec) -> np.ndarray:
    lut = pp._lut(spec)
    out = np.empty((*images.shape[:-3], spec.channels, *images.shape[-3:-1]), dtype=np.float32)
    for c in range(spec.channels):
        np.take(lut[c], images[..., c], out=out[..., c, :, :])
    return out


def ref_preprocess(rgb: np.ndarray, depth: Any, spec: pp.PreprocessSpec) -> np.ndarray:
    box = pp.center_crop_box(rgb.shape[0], rgb.shape[1], spec)
    u8 = pp.combine_channels(ref_crop_rgb(rgb, box, spec), ref_crop_depth_u8(depth, box, spec), spec)
    return ref_normalize(u8, spec)


SPECS = {
    "rgd imagenet range": pp.PreprocessSpec(),
    "rgd tflite table": pp.PreprocessSpec.for_layout("rgd", "tflite", depth_mode="table"),
    "rgbd imagenet range": pp.PreprocessSpec.for_layout("rgbd"),
    "rgd 5/6 crop 160": pp.PreprocessSpec(input_size=160, crop_fraction=5 / 6),
    "rgbd table 320 (no resize)": pp.PreprocessSpec.for_layout("rgbd", depth_mode="table", input_size=320),
}


def test_preprocess_is_bit_for_bit_what_it_was_on_every_cornell_frame(cornell_root: Path) -> None:
    frames = sorted((cornell_root / "01").glob("*r.png"))
    assert len(frames) > 60
    for f in frames:
        rgb = imdecode.decode_rgb(f.read_bytes())
        stored = dp.decode_stored_depth(f.with_name(f.name.replace("r.png", "d.tiff")).read_bytes())
        mm = dp.stored_depth(np.round(stored.metres() * 1000).astype(np.uint16))
        for name, spec in SPECS.items():
            for depth in (stored, stored.metres(), mm):
                x, _ = pp.preprocess(rgb, depth, spec)
                want = ref_preprocess(rgb, depth, spec)
                assert x.dtype == want.dtype and np.array_equal(x, want), (f.name, name)
                # and what training sees, through crop_resize
                box = pp.center_crop_box(rgb.shape[0], rgb.shape[1], spec)
                assert np.array_equal(pp.normalize(pp.crop_resize(rgb, depth, box, spec), spec), want), (f.name, name)
        # A crop with holes: the height channel's other branch (gathers, the fit on the valid grid points only)
        holed = stored.metres()
        holed[::7, ::5] = 0.0
        holed[200:260, 300:330] = 0.0
        for spec in (SPECS["rgd tflite table"], SPECS["rgbd table 320 (no resize)"]):
            x, _ = pp.preprocess(rgb, holed, spec)
            assert np.array_equal(x, ref_preprocess(rgb, holed, spec)), (f.name, "holed")


@settings(max_examples=80, deadline=None)
@given(
    side=st.integers(1, 200),
    out=st.integers(1, 120),
    seed=st.integers(0, 2**16),
)
def test_crop_rgb_is_the_uint8_area_resize_for_every_scale(side: int, out: int, seed: int) -> None:
    # shrinks by non-integer factors (the float32 path), by integer factors, enlargements, no resize
    rgb = np.random.default_rng(seed).integers(0, 256, (side + 3, side + 5, 3), dtype=np.uint8)
    box = pp.CropBox(x0=2, y0=1, side=side, out_size=out)
    spec = pp.PreprocessSpec(input_size=out)
    got = pp.crop_rgb(rgb, box, spec)
    assert got.dtype == np.uint8 and np.array_equal(got, ref_crop_rgb(rgb, box, spec))


@settings(max_examples=60, deadline=None)
@given(
    v=st.one_of(
        hnp.arrays(np.uint16, (5, 7)),
        hnp.arrays(np.float32, (5, 7), elements=st.floats(width=32, allow_nan=True, allow_infinity=True)),
        hnp.arrays(np.float64, (5, 7), elements=st.floats(allow_nan=True, allow_infinity=True)),
    ),
    scale=st.sampled_from([None, 1.0, 0.001, 0.25, 1e30]),
)
def test_metres_are_the_out_of_place_conversion(v: np.ndarray, scale: float | None) -> None:
    d = dp.stored_depth(v, depth_scale=scale)
    before = v.copy()
    got = d.metres()
    assert got.dtype == np.float32 and np.array_equal(got, ref_metres(d))
    assert np.array_equal(d.metres(v[1:3]), ref_metres(d, v[1:3]))
    assert np.array_equal(v, before, equal_nan=v.dtype != np.uint16)  # the stored pixels are left as they were


@settings(max_examples=60, deadline=None)
@given(
    x=hnp.arrays(np.float32, st.integers(1, 300), elements=st.floats(0.0, 5.0, width=32)),
    q=st.tuples(st.floats(0.0, 100.0), st.floats(0.0, 100.0)),
)
def test_percentiles_are_numpys_bit_for_bit(x: np.ndarray, q: tuple[float, float]) -> None:
    wide = pp._percentiles(x, q, wide=True)
    assert [np.float64(v) for v in wide] == [np.float64(v) for v in np.percentile(x, q)]
    one = pp._percentile(x, q[0])
    assert np.asarray(one).dtype == np.percentile(x, q[0]).dtype and one == np.percentile(x, q[0])


def test_normalize_of_a_frame_and_of_a_batch_are_the_lookup_table() -> None:
    rng = np.random.default_rng(4)
    for spec in SPECS.values():
        frame = rng.integers(0, 256, (spec.input_size, spec.input_size, spec.channels), dtype=np.uint8)
        assert np.array_equal(pp.normalize(frame, spec), ref_normalize(frame, spec))
        batch = np.stack([frame, frame[::-1]])
        assert np.array_equal(pp.normalize(batch, spec), ref_normalize(batch, spec))
